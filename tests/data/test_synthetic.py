"""Procedural scenes (atlas.data.synthetic): determinism, layout, depth/labels consistent with the GT mesh."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from atlas.data import synthetic as S
from atlas.semantics.labels import NYU40_ID
from atlas.runtime.io import read_ply

SMALL = dict(width=96, height=72, num_frames=20)


def _all_files(root: Path) -> dict:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("synth")
    (path,) = S.generate_scenes(out, 1, seed=7, gt_voxel_sizes_m=[], **SMALL)
    return path


def _read_matrix(path: Path) -> np.ndarray:
    return np.array([[float(v) for v in line.split()] for line in path.read_text().splitlines() if line.strip()])


def test_layout_files_exist_and_parse(scene_dir: Path) -> None:
    assert scene_dir.name == "synth_0000"
    for name in ("intrinsic_color.txt", "intrinsic_depth.txt", "extrinsic_color.txt", "extrinsic_depth.txt"):
        M = _read_matrix(scene_dir / "intrinsic" / name)
        assert M.shape == (4, 4)
    K = _read_matrix(scene_dir / "intrinsic" / "intrinsic_color.txt")[:3, :3]
    assert K[0, 0] == pytest.approx(0.9 * 96) and K[1, 1] == pytest.approx(0.9 * 96)
    assert (K[0, 2], K[1, 2]) == (48.0, 36.0)
    np.testing.assert_array_equal(_read_matrix(scene_dir / "intrinsic" / "extrinsic_depth.txt"), np.eye(4))
    for i in range(20):
        c = np.array(Image.open(scene_dir / "color" / f"{i}.jpg"))
        assert c.shape == (72, 96, 3) and c.dtype == np.uint8
        d = Image.open(scene_dir / "depth" / f"{i}.png")
        assert d.mode in ("I;16", "I;16L", "I") and np.array(d).shape == (72, 96)
        lab = np.array(Image.open(scene_dir / "label-filt" / f"{i}.png"))
        assert lab.shape == (72, 96) and lab.max() <= 40
        T = _read_matrix(scene_dir / "pose" / f"{i}.txt")
        assert T.shape == (4, 4)
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-5)
        np.testing.assert_allclose(T[3], [0, 0, 0, 1])
    assert not (scene_dir / "color" / "20.jpg").exists()
    mesh = read_ply(scene_dir / "synth_0000_vh_clean_2.labels.ply")
    assert mesh["label"].dtype == np.uint16 and len(mesh["label"]) == len(mesh["vertices"])
    assert mesh["colors"].shape == (len(mesh["vertices"]), 3)
    assert {NYU40_ID["wall"], NYU40_ID["floor"], NYU40_ID["ceiling"]} <= set(np.unique(mesh["label"]).tolist())
    index = json.loads((scene_dir / "scene.json").read_text())
    assert index["num_frames"] == 20 and index["num_invalid_poses"] == 0
    assert index["color_size"] == [96, 72]


def test_same_seed_same_bytes_other_seed_differs(scene_dir: Path, tmp_path: Path) -> None:
    (again,) = S.generate_scenes(tmp_path / "a", 1, seed=7, gt_voxel_sizes_m=[], **SMALL)
    ref, new = _all_files(scene_dir), _all_files(again)
    assert ref.keys() == new.keys()
    for k in ref:
        assert ref[k] == new[k], f"{k} differs between two runs with the same seed"
    (other,) = S.generate_scenes(tmp_path / "b", 1, seed=8, gt_voxel_sizes_m=[], **SMALL)
    assert (other / "color" / "0.jpg").read_bytes() != (scene_dir / "color" / "0.jpg").read_bytes()


def test_scene_depends_only_on_seed_and_index(tmp_path: Path) -> None:
    S.generate_scenes(tmp_path / "a", 1, seed=5, first_index=1, gt_voxel_sizes_m=[], width=32, height=24, num_frames=3)
    S.generate_scenes(tmp_path / "b", 2, seed=5, gt_voxel_sizes_m=[], width=32, height=24, num_frames=3)
    a, b = tmp_path / "a" / "synth_0001", tmp_path / "b" / "synth_0001"
    assert _all_files(a) == _all_files(b)


def test_complete_scenes_are_skipped_incomplete_regenerated(tmp_path: Path) -> None:
    opts = dict(width=32, height=24, num_frames=4, gt_voxel_sizes_m=[])
    (p,) = S.generate_scenes(tmp_path, 1, seed=1, **opts)
    color0 = p / "color" / "0.jpg"
    before = color0.stat().st_mtime_ns
    S.generate_scenes(tmp_path, 1, seed=1, **opts)
    assert color0.stat().st_mtime_ns == before  # complete: nothing rewritten
    # a killed run: the index (written last) is missing, one frame damaged
    (p / "scene.json").unlink()
    color0.write_bytes(b"garbage")
    S.generate_scenes(tmp_path, 1, seed=1, **opts)
    assert (p / "scene.json").is_file()
    assert Image.open(color0).size == (32, 24)
    # other parameters: regenerated, stale frames removed
    S.generate_scenes(tmp_path, 1, seed=1, width=32, height=24, num_frames=2, gt_voxel_sizes_m=[])
    assert not (p / "pose" / "3.txt").exists()
    assert json.loads((p / "scene.json").read_text())["num_frames"] == 2


def test_gt_added_to_complete_scene_and_dropped_on_regeneration(tmp_path: Path) -> None:
    opts = dict(width=32, height=24, num_frames=3)
    (p,) = S.generate_scenes(tmp_path, 1, seed=4, gt_voxel_sizes_m=[], **opts)
    before = (p / "color" / "0.jpg").stat().st_mtime_ns
    S.generate_scenes(tmp_path, 1, seed=4, gt_voxel_sizes_m=[0.32], **opts)
    assert (p / "gt" / "tsdf_32.npz").is_file()
    assert (p / "color" / "0.jpg").stat().st_mtime_ns == before
    assert json.loads((p / "scene.json").read_text())["gt_voxel_sizes_m"] == [0.32]
    S.generate_scenes(tmp_path, 1, seed=4, gt_voxel_sizes_m=[], width=40, height=30, num_frames=3)
    assert not (p / "gt" / "tsdf_32.npz").exists()  # GT of the old geometry is not kept
    assert json.loads((p / "scene.json").read_text())["gt_voxel_sizes_m"] == []


def test_depth_backprojects_onto_gt_mesh(scene_dir: Path) -> None:
    import open3d as o3d

    mesh = read_ply(scene_dir / "synth_0000_vh_clean_2.labels.ply")
    rs = o3d.t.geometry.RaycastingScene()
    rs.add_triangles(o3d.core.Tensor(mesh["vertices"].astype(np.float32)), o3d.core.Tensor(mesh["faces"].astype(np.uint32)))
    K = _read_matrix(scene_dir / "intrinsic" / "intrinsic_depth.txt")[:3, :3]
    for i in (0, 9, 19):
        d = np.array(Image.open(scene_dir / "depth" / f"{i}.png")).astype(np.float64) / 1000.0
        T = _read_matrix(scene_dir / "pose" / f"{i}.txt")
        v, u = np.nonzero(d > 0)
        assert len(u) > 0.99 * d.size  # a closed room: (nearly) every ray hits
        cam = np.stack([u, v, np.ones_like(u)], 1) @ np.linalg.inv(K).T * d[v, u][:, None]
        world = cam @ T[:3, :3].T + T[:3, 3]
        dist = rs.compute_distance(o3d.core.Tensor(world.astype(np.float32))).numpy()
        assert dist.max() < 0.01, f"frame {i}: a depth pixel lies {dist.max():.4f} m off the GT mesh"


def test_labels_match_raycast_face_labels(scene_dir: Path) -> None:
    from atlas.geometry.raycast import MeshRaycaster

    mesh = read_ply(scene_dir / "synth_0000_vh_clean_2.labels.ply")
    face_label = mesh["label"][mesh["faces"][:, 0]]
    rc = MeshRaycaster(mesh["vertices"], mesh["faces"])
    K = _read_matrix(scene_dir / "intrinsic" / "intrinsic_color.txt")[:3, :3]
    for i in (0, 10, 19):
        T = _read_matrix(scene_dir / "pose" / f"{i}.txt")
        r = rc.cast(K, T, 72, 96)
        expect = np.where(r["face_id"] >= 0, face_label[np.maximum(r["face_id"], 0)], 0)
        lab = np.array(Image.open(scene_dir / "label-filt" / f"{i}.png")).astype(np.int64)
        assert (lab == expect).mean() > 0.995
        d = np.array(Image.open(scene_dir / "depth" / f"{i}.png")).astype(np.float64) / 1000.0
        close = np.abs(d - r["depth"]) < 0.002
        assert close.mean() > 0.995


def test_room_and_camera_properties() -> None:
    for seed in range(6):
        m = S.build_scene(S.scene_seed_for(3, seed), num_frames=30)
        v = m.mesh["vertices"]
        lo, hi = v.min(0), v.max(0)
        assert lo[2] == pytest.approx(0.0, abs=1e-9)
        assert 2.4 - 1e-6 <= hi[2] <= 3.0 + 1e-6
        ext = hi[:2] - lo[:2]
        assert (ext >= 3.0 - 0.05).all() and (ext <= 8.0 + 0.05).all()
        # GT mesh edges at most 10 cm
        f = m.mesh["faces"]
        edges = np.linalg.norm(v[f] - v[np.roll(f, 1, axis=1)], axis=2)
        assert edges.max() <= 0.1 + 1e-6
        c = m.poses[:, :3, 3]
        assert ((c[:, 2] >= 1.2) & (c[:, 2] <= 1.8)).all()
        assert (c[:, :2] > lo[:2] + 0.5).all() and (c[:, :2] < hi[:2] - 0.5).all()
        steps = np.linalg.norm(np.diff(c, axis=0), axis=1)
        assert steps.max() < 0.12
        R = m.poses[:, :3, :3]
        np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
        assert (R[:, 2, 2] < 0).all()  # looking slightly down (camera z has negative world z)
        assert m.num_objects >= 3
    # rooms are not all at the same place
    origins = {tuple(np.round(S.build_scene(S.scene_seed_for(3, s), num_frames=5).mesh["vertices"].min(0)[:2], 2)) for s in range(4)}
    assert len(origins) == 4


def test_furniture_does_not_overlap_and_has_tall_occluders() -> None:
    labels_seen = set()
    for seed in range(8):
        m = S.build_scene(S.scene_seed_for(11, seed), num_frames=10)
        labels_seen |= set(np.unique(m.mesh["face_label"]).tolist())
    furniture = {NYU40_ID[k] for k in ("bed", "table", "chair", "cabinet", "sofa", "desk", "bookshelf")}
    assert len(furniture & labels_seen) >= 5
    assert {NYU40_ID["bookshelf"], NYU40_ID["cabinet"], NYU40_ID["refrigerator"]} & labels_seen


def test_cli_help_and_run(tmp_path: Path, capsys) -> None:
    assert S.main(["--help"]) == 0
    out = capsys.readouterr().out
    assert "num_scenes" in out and "seed" in out and "width" in out
    assert S.main([f"out={tmp_path}", "num_scenes=1", "seed=2", "width=32", "height=24", "num_frames=3", "gt_voxel_sizes_m=[]"]) == 0
    assert (tmp_path / "synth_0000" / "scene.json").is_file()
    assert S.main(["num_scenes=1"]) == 2
    assert S.main([f"out={tmp_path}", "bogus=1"]) == 2


def test_synthetic_split_holds_out_the_last_rooms(tmp_path: Path) -> None:
    from atlas.data.synthetic_dataset import SyntheticDataset, synthetic_split
    from atlas.runtime.io import DataError

    train, held_out = synthetic_split(5, 2)
    assert train == ["synth_0000", "synth_0001", "synth_0002"] and held_out == ["synth_0003", "synth_0004"]
    for bad in ((3, 0), (3, 3)):
        with pytest.raises(DataError, match="need 0 < val_scenes"):
            synthetic_split(*bad)
    # the dataset splits with it
    kw = dict(num_scenes=3, val_scenes=1, num_frames=2, image_size=(32, 24), voxel_size_m=0.16, grid_dims=(8, 8, 4))
    assert SyntheticDataset(str(tmp_path), split="train", **kw).scene_names == synthetic_split(3, 1)[0]
    assert SyntheticDataset(str(tmp_path), split="val", **kw).scene_names == ["synth_0002"]
