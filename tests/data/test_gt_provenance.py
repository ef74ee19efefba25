"""Issue "Real captures" 1: ground truth records what it was fused from; stale ground truth is never used silently."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pytest

from atlas.runtime.io import DataError, load_npz, save_npz_atomic

SMALL = {"num_frames": 12, "width": 64, "height": 48}


def _scene(root: Path, seed: int = 4, name: str = "room") -> Path:
    from atlas.data.synthetic import generate_scene

    return generate_scene(root, seed, name=name, gt_voxel_sizes_m=[0.16], **SMALL)


def _rotation(axis, deg: float) -> np.ndarray:
    a = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    t = np.radians(deg)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(t) * K + (1 - np.cos(t)) * K @ K


def _transform_world(scene: Path, G: np.ndarray) -> None:
    for p in (scene / "pose").glob("*.txt"):
        M = G @ np.loadtxt(p)
        p.write_text("".join(" ".join(repr(float(v)) for v in row) + "\n" for row in M))


def _tilted_world() -> np.ndarray:
    G = np.eye(4)
    G[:3, :3] = _rotation([1.0, 2.0, 3.0], 115.0)
    G[:3, 3] = [0.3, -1.2, 2.0]
    return G


def _gt_file(scene: Path) -> Path:
    return scene / "gt" / "tsdf_16.npz"


def test_gt_records_the_hash_of_its_poses_and_intrinsics(tmp_path):
    from atlas.data.prepare import gt_source_hash

    scene = _scene(tmp_path)
    h = gt_source_hash(scene)
    assert len(h) == 64 and str(load_npz(_gt_file(scene))["source_hash"]) == h
    assert json.loads((scene / "scene.json").read_text())["gt_source_hash"] == h
    # the same numbers written differently hash the same; a changed depth intrinsic does not
    for p in (scene / "pose").glob("*.txt"):
        np.savetxt(p, np.loadtxt(p), fmt="%.15e")
    assert gt_source_hash(scene) == h
    k = scene / "intrinsic" / "intrinsic_depth.txt"
    K = np.loadtxt(k)
    K[0, 0] *= 1.01
    np.savetxt(k, K)
    assert gt_source_hash(scene) != h


def test_loading_ground_truth_of_changed_poses_names_the_scene_and_the_rebuild(tmp_path):
    from atlas.data.prepare import load_scene_gt

    scene = _scene(tmp_path)
    load_scene_gt(scene, 0.16)
    _transform_world(scene, _tilted_world())
    with pytest.raises(DataError) as err:
        load_scene_gt(scene, 0.16)
    msg = str(err.value)
    assert str(scene) in msg and "stale ground truth tsdf_16.npz" in msg
    assert f"python -m atlas.data.prepare {scene} overwrite=true" in msg


def test_loading_ground_truth_from_a_scene_folder_hashes_its_poses_as_read(tmp_path):
    """``load_scene_gt(SceneFolder)`` (the dataset's path, which reads each room's poses once) gives what the
    path gives, and a folder read after the poses changed is stale too."""
    from atlas.data.prepare import load_scene_gt
    from atlas.data.scene import SceneFolder

    scene = _scene(tmp_path)
    by_path = load_scene_gt(scene, 0.16)
    by_folder = load_scene_gt(SceneFolder(scene), 0.16)
    assert by_folder[0] == by_path[0]
    np.testing.assert_array_equal(by_folder[1], by_path[1])
    folder = SceneFolder(scene)
    load_scene_gt(folder, 0.16)  # its hash is kept for the folder object
    _transform_world(scene, _tilted_world())
    with pytest.raises(DataError, match="stale ground truth tsdf_16.npz"):
        load_scene_gt(SceneFolder(scene), 0.16)
    # the folder read before the change still holds the poses the GT was fused from: current for it, as uncached
    np.testing.assert_array_equal(load_scene_gt(folder, 0.16)[1], by_path[1])


def test_a_scene_folders_source_hash_is_computed_once_per_stride(tmp_path, monkeypatch):
    """The GT files of several voxel sizes check one hash: a SceneFolder's is computed once per frame stride (its
    poses are read once, when it is made) and equals gt_source_hash of the folder on disk."""
    import atlas.data.prepare as prep
    from atlas.data.scene import SceneFolder

    scene = _scene(tmp_path)
    folder = SceneFolder(scene)
    calls = []
    real = prep.gt_source_hash
    monkeypatch.setattr(prep, "gt_source_hash", lambda s, stride=1: calls.append(stride) or real(s, stride))
    for _ in range(3):
        assert prep._scene_source_hash(folder, 1) == real(scene, 1)
        assert prep._scene_source_hash(folder, 2) == real(scene, 2)
    assert calls == [1, 2]
    assert prep._scene_source_hash(SceneFolder(scene), 1) == real(scene, 1) and calls == [1, 2, 1]


def test_loading_ground_truth_reads_only_the_arrays_it_uses(tmp_path):
    """load_scene_gt skips the file's other arrays (fusion settings, version) but still reads the grid under the
    names files written before used, and a file without the TSDF is still refused by name."""
    from atlas.data.prepare import load_scene_gt

    scene = _scene(tmp_path)
    grid, tsdf, labels = load_scene_gt(scene, 0.16)
    data = dict(load_npz(_gt_file(scene)))
    assert {"trunc_vox", "version"} <= set(data)  # there to be skipped
    old = {k: v for k, v in data.items() if k not in ("origin_m", "voxel_size_m")}
    old.update(origin=data["origin_m"], voxel_size=data["voxel_size_m"])
    save_npz_atomic(_gt_file(scene), old)
    again = load_scene_gt(scene, 0.16)
    assert again[0] == grid
    np.testing.assert_array_equal(again[1], tsdf)
    np.testing.assert_array_equal(again[2], labels)
    save_npz_atomic(_gt_file(scene), {k: v for k, v in data.items() if k != "tsdf"})
    with pytest.raises(DataError, match="missing array 'tsdf'"):
        load_scene_gt(scene, 0.16)


def test_prepare_fuses_stale_ground_truth_again(tmp_path):
    from atlas.data.prepare import gt_source_hash, load_scene_gt, prepare_scene_gt

    scene = _scene(tmp_path)
    old_grid = json.loads((scene / "scene.json").read_text())["gt_grid"]
    assert prepare_scene_gt(scene, [0.16])["computed"] == []  # current: skipped
    _transform_world(scene, _tilted_world())
    assert prepare_scene_gt(scene, [0.16])["computed"] == [0.16]
    grid, tsdf, _ = load_scene_gt(scene, 0.16)
    index = json.loads((scene / "scene.json").read_text())
    assert index["gt_grid"] == grid.to_dict() != old_grid
    assert index["gt_source_hash"] == gt_source_hash(scene) == str(load_npz(_gt_file(scene))["source_hash"])
    assert (tsdf < 0).any()


def test_ground_truth_without_a_hash_loads_as_before(tmp_path):
    from atlas.data.prepare import load_scene_gt, prepare_scene_gt

    scene = _scene(tmp_path)
    arrays = load_npz(_gt_file(scene))
    del arrays["source_hash"]
    save_npz_atomic(_gt_file(scene), arrays)  # what the code before the hash wrote
    before = load_scene_gt(scene, 0.16)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert prepare_scene_gt(scene, [0.16])["computed"] == []
        assert "gt_source_hash" not in json.loads((scene / "scene.json").read_text())
        _transform_world(scene, _tilted_world())
        grid, tsdf, labels = load_scene_gt(scene, 0.16)
    assert grid == before[0]
    np.testing.assert_array_equal(tsdf, before[1])
    np.testing.assert_array_equal(labels, before[2])
    assert set(load_npz(_gt_file(scene))) == set(arrays)


@pytest.mark.parametrize("with_hash", [True, False])
def test_fix_gravity_removes_the_old_ground_truth_and_says_how_to_rebuild_it(tmp_path, capsys, with_hash):
    from atlas.data.check import main
    from atlas.data.prepare import load_scene_gt, prepare_scene_gt
    from atlas.evaluation.run import evaluate_predictions
    from atlas.runtime.io import write_ply

    data = tmp_path / "data"
    scene = _scene(data)
    for mesh in scene.glob("*.ply"):
        mesh.unlink()  # a capture without a GT mesh
    _transform_world(scene, _tilted_world())
    prepare_scene_gt(scene, [0.16], overwrite=True)  # ground truth of the rotated world
    if not with_hash:
        arrays = load_npz(_gt_file(scene))
        del arrays["source_hash"]
        save_npz_atomic(_gt_file(scene), arrays)
    old_grid, _, _ = load_scene_gt(scene, 0.16)
    assert main([f"scene={scene}", "fix=gravity"]) == 0
    out = capsys.readouterr().out
    assert "applied fixes: gravity" in out and "removed the ground truth (tsdf_16.npz)" in out
    assert f"python -m atlas.data.prepare {scene} overwrite=true" in out
    assert not _gt_file(scene).exists()
    index = json.loads((scene / "scene.json").read_text())
    assert "gt_grid" not in index and index["gt_voxel_sizes_m"] == []
    assert "removed the ground truth" in json.loads((scene / "check.json").read_text())["notes"][0]
    with pytest.raises(DataError, match="ground truth not prepared"):
        load_scene_gt(scene, 0.16)
    write_ply(tmp_path / "pred" / "room.ply", np.eye(3), np.array([[0, 1, 2]]))
    with pytest.raises(DataError, match="no prepared ground truth"):
        evaluate_predictions(str(tmp_path / "pred"), str(data), ["room"], str(tmp_path / "eval"), depth_metrics=False,
                             log=lambda m: None)
    # rebuilt as the note says: in the levelled world now
    assert prepare_scene_gt(scene, [0.16])["computed"] == [0.16]
    grid, _, _ = load_scene_gt(scene, 0.16)
    assert grid != old_grid


def test_fix_notes_a_gt_mesh_left_in_the_old_frame(tmp_path):
    from atlas.data.check import fix_scene

    scene = _scene(tmp_path)
    _transform_world(scene, _tilted_world())
    rep = fix_scene(scene, ["gravity"])
    assert rep.applied == ["gravity"]
    assert any("removed the ground truth" in n for n in rep.notes)
    assert any("_vh_clean_2.labels.ply is still in the frame of the original poses" in n for n in rep.notes)
    world = np.asarray(rep.estimates["world_transform"])
    up = world[:3, :3] @ _tilted_world()[:3, :3] @ [0.0, 0.0, 1.0]
    assert np.degrees(np.arccos(np.clip(up[2], -1, 1))) < 2.0
