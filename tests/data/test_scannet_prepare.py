"""Raw ScanNet -> prepared scenes: .sens and exported layout agree, labels, strides, resuming, bad input."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from atlas.data.scannet import (
    aggregation_vertex_labels,
    prepare_scannet,
    prepare_scannet_scene,
    read_label_tsv,
)
from atlas.data.sens import SensFile, export_sens, write_sens, write_sens_from_folder
from atlas.runtime.io import DataError, load_npz, read_ply

SIZES = [0.16, 0.32]
IMAGE = (64, 48)


def _raw_scene(src: Path, root: Path, name: str, form: str, nan_frame: int = 4, labels: str = "ply") -> Path:
    """A raw ScanNet-style scene made from a synthetic one, as a .sens or as its export (frame ``nan_frame`` lost)."""
    work = root / f".work_{name}"
    shutil.copytree(src, work, ignore=shutil.ignore_patterns("gt", "scene.json", "label-filt", "*.ply"))
    (work / "pose" / f"{nan_frame}.txt").write_text(("-inf " * 4 + "\n") * 4)
    raw = root / name
    raw.mkdir(parents=True)
    write_sens_from_folder(work, raw / f"{name}.sens")
    if form == "export":
        export_sens(raw / f"{name}.sens", raw)
        (raw / f"{name}.sens").unlink()
    shutil.rmtree(work)
    mesh_src = next(src.glob("*_vh_clean_2.labels.ply"))
    if labels == "ply":
        shutil.copyfile(mesh_src, raw / f"{name}_vh_clean_2.labels.ply")
    elif labels == "aggregation":
        mesh = read_ply(mesh_src)
        from atlas.runtime.io import write_ply

        write_ply(raw / f"{name}_vh_clean_2.ply", mesh["vertices"], mesh["faces"], mesh.get("colors"))
        lab = mesh["label"].astype(int)
        (raw / f"{name}_vh_clean_2.0.010000.segs.json").write_text(json.dumps({"segIndices": (lab * 10 + 3).tolist()}))
        groups = [{"objectId": k, "label": f"category {v}", "segments": [int(v) * 10 + 3]} for k, v in enumerate(np.unique(lab)) if v > 0]
        (raw / f"{name}.aggregation.json").write_text(json.dumps({"segGroups": groups}))
        rows = ["id\traw_category\tcategory\tcount\tnyu40id"] + [f"{v}\tcategory {v}\tc\t1\t{v}" for v in np.unique(lab) if v > 0]
        (root / "scannetv2-labels.combined.tsv").write_text("\n".join(rows) + "\n")
    return raw


def _files(scene: Path):
    return sorted(str(p.relative_to(scene)) for p in scene.rglob("*") if p.is_file())


@pytest.fixture(scope="module")
def prepared_pair(tiny_scenes, tmp_path_factory):
    root = tmp_path_factory.mktemp("scannet")
    src = tiny_scenes / "synth_0000"
    sens_raw = _raw_scene(src, root / "raw_sens", "scene0000_00", "sens")
    exp_raw = _raw_scene(src, root / "raw_export", "scene0000_00", "export")
    a = prepare_scannet_scene(sens_raw, root / "out_sens", image_size=IMAGE, voxel_sizes_m=SIZES)
    b = prepare_scannet_scene(exp_raw, root / "out_export", image_size=IMAGE, voxel_sizes_m=SIZES)
    return root, src, a, b


def test_sens_and_exported_layout_give_the_same_prepared_scene(prepared_pair):
    root, _src, a, b = prepared_pair
    assert a["status"] == b["status"] == "done" and a["frames"] == b["frames"] == 23
    sa, sb = root / "out_sens" / "scene0000_00", root / "out_export" / "scene0000_00"
    assert _files(sa) == _files(sb)
    for rel in _files(sa):
        if rel.endswith((".jpg", ".png", ".txt", ".ply")):
            assert (sa / rel).read_bytes() == (sb / rel).read_bytes(), rel
    for s in SIZES:
        ga, gb = load_npz(sa / "gt" / f"tsdf_{round(s * 100):02d}.npz"), load_npz(sb / "gt" / f"tsdf_{round(s * 100):02d}.npz")
        assert set(ga) == set(gb) and "labels" in ga
        for k in ga:
            np.testing.assert_array_equal(ga[k], gb[k], err_msg=k)
        assert (ga["labels"] > 0).sum() > 50
    ia, ib = (json.loads((d / "scene.json").read_text()) for d in (sa, sb))
    for k in ("frame_ids", "num_frames", "num_invalid_poses", "color_size", "intrinsics_color", "gt_grid"):
        assert ia[k] == ib[k], k


def test_prepared_scene_is_resized_indexed_and_counts_lost_frames(prepared_pair):
    from atlas.data.scene import SceneFolder

    root, src, _, _ = prepared_pair
    scene = SceneFolder(root / "out_sens" / "scene0000_00")
    index = json.loads((scene.path / "scene.json").read_text())
    assert 4 not in scene.frame_ids and len(scene.frame_ids) == 23
    assert index["num_invalid_poses"] == 1 and index["scannet_prepare"]["skipped_invalid_pose"] == 1
    assert index["color_size"] == list(IMAGE) and index["scannet_prepare"]["original_color_size"] == [96, 72]
    assert index["gt_voxel_sizes_m"] == SIZES
    K0 = SceneFolder(src).intrinsics_color
    K = scene.intrinsics_color
    np.testing.assert_allclose(K[0], K0[0] * IMAGE[0] / 96, rtol=1e-6)
    np.testing.assert_allclose(K[1], K0[1] * IMAGE[1] / 72, rtol=1e-6)
    for i in (0, 7, 23):
        np.testing.assert_allclose(scene.read_pose(i), SceneFolder(src).read_pose(i), atol=1e-6)
        assert scene.read_color(i).shape == (IMAGE[1], IMAGE[0], 3)
        np.testing.assert_allclose(scene.read_depth(i), SceneFolder(src).read_depth(i), atol=1e-6)


def test_labels_from_segments_and_aggregation_match_the_labelled_mesh(prepared_pair, tmp_path):
    root, src, _, _ = prepared_pair
    raw = _raw_scene(src, tmp_path / "raw", "scene0000_00", "sens", labels="aggregation")
    r = prepare_scannet_scene(raw, tmp_path / "out", label_tsv=tmp_path / "raw" / "scannetv2-labels.combined.tsv",
                              image_size=IMAGE, voxel_sizes_m=SIZES)
    assert "aggregation" in json.loads((tmp_path / "out" / "scene0000_00" / "scene.json").read_text())["scannet_prepare"]["labels"]
    assert r["status"] == "done"
    for s in SIZES:
        key = f"tsdf_{round(s * 100):02d}.npz"
        a = load_npz(tmp_path / "out" / "scene0000_00" / "gt" / key)
        b = load_npz(root / "out_sens" / "scene0000_00" / "gt" / key)
        np.testing.assert_array_equal(a["labels"], b["labels"])


def test_aggregation_labels_by_hand(tmp_path):
    (tmp_path / "s.json").write_text(json.dumps({"segIndices": [5, 5, 9, 2, 9, 7]}))
    (tmp_path / "a.json").write_text(json.dumps({"segGroups": [
        {"label": "chair", "segments": [9]}, {"label": "wall", "segments": [5, 2]}, {"label": "no such thing", "segments": [7]}]}))
    (tmp_path / "m.tsv").write_text("id\traw_category\tcategory\tcount\tnyu40id\n1\twall\twall\t9\t1\n2\tchair\tchair\t4\t5\n")
    lut = read_label_tsv(tmp_path / "m.tsv")
    assert lut == {"wall": 1, "chair": 5}
    np.testing.assert_array_equal(aggregation_vertex_labels(tmp_path / "s.json", tmp_path / "a.json", lut), [1, 1, 5, 1, 5, 0])


def test_frame_stride_keeps_multiples_of_k(prepared_pair, tmp_path):
    root, _src, _, _ = prepared_pair
    raw = root / "raw_sens" / "scene0000_00"
    r = prepare_scannet_scene(raw, tmp_path / "out", frame_stride=3, image_size=IMAGE, voxel_sizes_m=[0.32])
    index = json.loads((tmp_path / "out" / "scene0000_00" / "scene.json").read_text())
    assert index["frame_ids"] == list(range(0, 24, 3)) and r["frames"] == 8 and index["num_invalid_poses"] == 0


def test_rerun_skips_and_an_interrupted_scene_leaves_nothing(prepared_pair, tmp_path, monkeypatch):
    root, _src, _, _ = prepared_pair
    raw = root / "raw_sens" / "scene0000_00"
    out = tmp_path / "out"
    import atlas.data.prepare as prep

    real = prep.prepare_scene_gt

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(prep, "prepare_scene_gt", interrupted)
    with pytest.raises(KeyboardInterrupt):
        prepare_scannet_scene(raw, out, image_size=IMAGE, voxel_sizes_m=[0.32])
    assert list(out.iterdir()) == []  # no scene folder, no staging left
    monkeypatch.setattr(prep, "prepare_scene_gt", real)
    # a staging folder of a killed run (its process is gone) is removed by the next run
    dead = out / ".partial" / "999999999-scene0000_00" / "scene0000_00" / "color"
    dead.mkdir(parents=True)
    logs = []
    s1 = prepare_scannet(root / "raw_sens", out, image_size=IMAGE, voxel_sizes_m=[0.32], num_workers=1, progress=False, log=logs.append)
    assert s1["prepared"] == 1 and not (out / ".partial").exists() and any("interrupted" in m for m in logs)
    stamp = (out / "scene0000_00" / "scene.json").stat().st_mtime_ns
    s2 = prepare_scannet(root / "raw_sens", out, image_size=IMAGE, voxel_sizes_m=[0.32], num_workers=1, progress=False)
    assert s2["prepared"] == 0 and s2["skipped"] == 1
    assert (out / "scene0000_00" / "scene.json").stat().st_mtime_ns == stamp


def _assert_nothing_written(out: Path):
    assert not out.exists() or [p for p in out.rglob("*") if p.is_file() and p.name != "prepare_summary.json"] == []


def test_bad_input_is_named_and_leaves_nothing(prepared_pair, tmp_path):
    root, _src, _, _ = prepared_pair
    # missing depth for a frame of the exported layout
    raw = tmp_path / "raw1" / "scene0000_00"
    shutil.copytree(root / "raw_export" / "scene0000_00", raw)
    (raw / "depth" / "7.png").unlink()
    with pytest.raises(DataError, match=r"depth/7\.png: depth image missing"):
        prepare_scannet_scene(raw, tmp_path / "out1", image_size=IMAGE, voxel_sizes_m=[0.32])
    _assert_nothing_written(tmp_path / "out1")
    # truncated .sens
    raw = tmp_path / "raw2" / "scene0000_00"
    raw.mkdir(parents=True)
    data = (root / "raw_sens" / "scene0000_00" / "scene0000_00.sens").read_bytes()
    (raw / "scene0000_00.sens").write_bytes(data[: len(data) * 2 // 3])
    with pytest.raises(DataError, match=r"scene0000_00\.sens: truncated file"):
        prepare_scannet_scene(raw, tmp_path / "out2", image_size=IMAGE, voxel_sizes_m=[0.32])
    _assert_nothing_written(tmp_path / "out2")
    # colour frames whose size disagrees with the header's (and so with its intrinsics)
    sens = SensFile(root / "raw_sens" / "scene0000_00" / "scene0000_00.sens")
    h = sens.header
    h.color_width, h.color_height = 80, 60
    raw = tmp_path / "raw3" / "scene0000_00"
    write_sens(raw / "scene0000_00.sens", h, list(sens.frames()))
    with pytest.raises(DataError, match=r"frame 0: colour image is 96x72, the header says 80x60"):
        prepare_scannet_scene(raw, tmp_path / "out3", image_size=IMAGE, voxel_sizes_m=[0.32])
    _assert_nothing_written(tmp_path / "out3")
    # empty scene
    raw = tmp_path / "raw4" / "scene0000_00"
    write_sens(raw / "scene0000_00.sens", h, [])
    with pytest.raises(DataError, match="empty scene"):
        prepare_scannet_scene(raw, tmp_path / "out4", image_size=IMAGE, voxel_sizes_m=[0.32])
    _assert_nothing_written(tmp_path / "out4")
    # a batch run reports the failing scene (naming the file) and carries on
    s = prepare_scannet(tmp_path / "raw2", tmp_path / "out5", image_size=IMAGE, voxel_sizes_m=[0.32], num_workers=1,
                        progress=False, log=lambda m: None)
    assert s["prepared"] == 0 and "truncated" in s["errors"][0] and "scene0000_00.sens" in s["errors"][0]


@pytest.mark.slow
def test_pool_splits_dataset_and_a_killed_run(prepared_pair, tmp_path):
    root, _src, _, _ = prepared_pair
    raw = tmp_path / "raw"
    (raw / "scans").mkdir(parents=True)
    shutil.copytree(root / "raw_sens" / "scene0000_00", raw / "scans" / "scene0000_00")
    shutil.copytree(root / "raw_export" / "scene0000_00", raw / "scans" / "scene0001_00")
    (raw / "scannetv2_train.txt").write_text("scene0000_00\nscene0999_00\n")
    (raw / "scannetv2_val.txt").write_text("scene0001_00\n")
    out = tmp_path / "out"
    # a run killed (SIGKILL) just before its scene is moved into place leaves nothing that looks done
    code = (
        "import os, signal, sys\n"
        "real = os.replace\n"
        "def replace(a, b):\n"
        "    if str(b).endswith('scene0000_00') and '.partial' not in str(b):\n"
        "        os.kill(os.getpid(), signal.SIGKILL)\n"
        "    return real(a, b)\n"
        "os.replace = replace\n"
        "from atlas.data.scannet import prepare_scannet\n"
        f"prepare_scannet({str(raw)!r}, {str(out)!r}, scenes=['scene0000_00'], image_size=[64, 48], voxel_sizes_m=[0.32],"
        " num_workers=1, progress=False)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], check=False, cwd=str(Path(__file__).resolve().parents[2]))
    assert proc.returncode == -9
    assert not (out / "scene0000_00").exists()
    # the command line, with a pool of two processes
    repo = Path(__file__).resolve().parents[2]
    proc = subprocess.run([sys.executable, str(repo / "prepare_data.py"), "dataset=scannet", f"path={raw}", f"out={out}",
                           "image_size=[64,48]", "voxel_sizes_m=[0.32]", "num_workers=2"],
                          cwd=str(repo), capture_output=True, text=True, check=False)
    assert proc.returncode == 0, proc.stderr
    assert "frames/s with 2 worker(s)" in proc.stdout and "removed the unfinished scene" in proc.stderr
    summary = json.loads((out / "prepare_summary.json").read_text())
    assert summary["prepared"] == 2 and summary["errors"] == [] and summary["frames"] == 46 and summary["frames_per_s"] > 0
    assert not (out / ".partial").exists()
    assert (out / "splits" / "train.txt").read_text() == "scene0000_00\n"
    assert (out / "splits" / "val.txt").read_text() == "scene0001_00\n"
    from atlas.data import DATASETS

    ds = DATASETS.build({"name": "scannet", "root": str(out), "num_frames": 4, "image_size": [32, 24], "voxel_size_m": 0.32,
                         "grid_dims": [8, 8, 8], "gt_voxel_sizes_m": [0.32]}, split="train")
    assert ds.scene_names == ["scene0000_00"]
    sample = ds[0]
    assert sample["images"].shape == (4, 3, 24, 32) and sample["tsdf_32"].shape == (1, 8, 8, 8)
    assert DATASETS.build({"name": "scannet", "root": str(out)}, split="val").scene_names == ["scene0001_00"]


def test_a_synthetic_scenes_own_export_and_its_sens_agree(tiny_scenes, tmp_path):
    """The generator's export layout (poses with 6 decimals) against a .sens of it (poses as float32)."""
    src = tiny_scenes / "synth_0002"
    exp = tmp_path / "raw_export" / "scene0002_00"
    shutil.copytree(src, exp, ignore=shutil.ignore_patterns("gt", "scene.json"))
    next(exp.glob("*_vh_clean_2.labels.ply")).rename(exp / "scene0002_00_vh_clean_2.labels.ply")
    sens = tmp_path / "raw_sens" / "scene0002_00"
    write_sens_from_folder(src, sens / "scene0002_00.sens")
    shutil.copyfile(exp / "scene0002_00_vh_clean_2.labels.ply", sens / "scene0002_00_vh_clean_2.labels.ply")
    for raw, out in ((exp, tmp_path / "out_export"), (sens, tmp_path / "out_sens")):
        prepare_scannet_scene(raw, out, image_size=IMAGE, voxel_sizes_m=SIZES)
    a, b = tmp_path / "out_export" / "scene0002_00", tmp_path / "out_sens" / "scene0002_00"
    assert _files(a) == _files(b)
    for rel in _files(a):
        if rel.startswith(("color/", "depth/")):
            assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
        elif rel.startswith("pose/"):
            np.testing.assert_allclose(np.loadtxt(a / rel), np.loadtxt(b / rel), atol=1e-6)  # float32 in the .sens
    for s in SIZES:
        key = f"gt/tsdf_{round(s * 100):02d}.npz"
        ga, gb = load_npz(a / key), load_npz(b / key)
        np.testing.assert_array_equal(ga["origin_m"], gb["origin_m"])
        ta, tb = ga["tsdf"].astype(np.float32), gb["tsdf"].astype(np.float32)
        assert np.mean(np.abs(ta - tb) < 1e-2) > 0.999 and np.mean((ta < 1) == (tb < 1)) > 0.999
        assert np.mean(ga["labels"] == gb["labels"]) > 0.999
