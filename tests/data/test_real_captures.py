"""Issue "Real captures": depth frames of another size, one-line CLI errors, the checker on the wrong folder,
warnings for silent problems, the intrinsics rule of image resizing, pictures without a GT mesh."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from atlas.runtime.io import DataError

ROOT = Path(__file__).resolve().parents[2]
SMALL = {"num_frames": 12, "width": 64, "height": 48}


def _scene(root: Path, seed: int = 3, name: str | None = None, gt=None) -> Path:
    from atlas.data.synthetic import generate_scene

    return generate_scene(root, seed, name=name, gt_voxel_sizes_m=gt, **SMALL)


def _shrink_depth(scene: Path, frame: int = 5) -> Path:
    """Replace depth frame ``frame`` by a half-size copy (a wrong-size depth PNG); returns its path."""
    p = scene / "depth" / f"{frame}.png"
    d = np.asarray(Image.open(p))
    Image.fromarray(np.ascontiguousarray(d[::2, ::2])).save(p)
    return p


@pytest.fixture(scope="module")
def scene_src(tmp_path_factory) -> Path:
    return _scene(tmp_path_factory.mktemp("src"))


@pytest.fixture
def scene(scene_src, tmp_path) -> Path:
    dst = tmp_path / scene_src.name
    shutil.copytree(scene_src, dst)
    return dst


# -- 2. a depth PNG of the wrong size ------------------------------------------
def test_depth_frame_of_another_size_names_the_file_in_gt_preparation(scene):
    from atlas.data.prepare import prepare_scene_gt

    bad = _shrink_depth(scene)
    with pytest.raises(DataError) as err:
        prepare_scene_gt(scene, [0.32], overwrite=True)
    msg = str(err.value)
    assert str(bad) in msg and "32x24" in msg and "64x48" in msg


def test_depth_frame_of_another_size_names_the_file_in_evaluation(scene):
    from atlas.data.scene import SceneFolder
    from atlas.evaluation.scene_eval import load_depth_frames

    bad = _shrink_depth(scene)
    with pytest.raises(DataError) as err:
        load_depth_frames(SceneFolder(scene))
    assert str(bad) in str(err.value) and "32x24" in str(err.value) and "64x48" in str(err.value)


def _raw_export(scene: Path, raw_root: Path, name: str) -> Path:
    """A raw ScanNet scene in the exported layout, made from a synthetic scene."""
    raw = raw_root / "scans" / name
    shutil.copytree(scene, raw, ignore=shutil.ignore_patterns("gt", "scene.json", "label-filt", "*.ply"))
    return raw


def test_multi_scene_preparation_goes_on_after_a_wrong_size_depth_frame(scene_src, tmp_path):
    from atlas.data.scannet import prepare_scannet

    raw_root = tmp_path / "raw"
    _raw_export(scene_src, raw_root, "scene0000_00")
    bad_scene = _raw_export(scene_src, raw_root, "scene0001_00")
    bad = _shrink_depth(bad_scene, 7)
    logs: list[str] = []
    summary = prepare_scannet(raw_root, tmp_path / "out", image_size=(64, 48), voxel_sizes_m=[0.32], num_workers=1,
                              progress=False, log=logs.append)
    assert summary["prepared"] == 1 and (tmp_path / "out" / "scene0000_00" / "scene.json").is_file()
    assert not (tmp_path / "out" / "scene0001_00").exists()
    assert len(summary["errors"]) == 1
    assert str(bad) in summary["errors"][0] and "32x24" in summary["errors"][0] and "64x48" in summary["errors"][0]
    assert any(line.startswith("error: ") and str(bad) in line for line in logs)


def test_checker_reports_depth_frames_of_another_size(scene):
    from atlas.data.check import check_scene

    bad = _shrink_depth(scene)
    rep = check_scene(scene)
    found = [f for f in rep.findings if f.code == "depth_size"]
    assert found and found[0].severity == "error" and not rep.ok
    assert str(bad) in found[0].message and "32x24" in found[0].message and "64x48" in found[0].message


def test_checker_reports_depth_intrinsics_of_another_size(scene):
    from atlas.data.check import check_scene

    k = scene / "intrinsic" / "intrinsic_depth.txt"
    M = np.loadtxt(k)
    M[0, 2] *= 4
    M[1, 2] *= 4
    np.savetxt(k, M)
    rep = check_scene(scene)
    assert any(f.code == "depth_size" and "intrinsic_depth.txt" in f.message for f in rep.errors)


def test_checker_accepts_consistent_depth_sizes(scene):
    from atlas.data.check import check_scene

    assert "depth_size" not in check_scene(scene).codes()


# -- 5. reconstruct.py / evaluate.py answer bad input with one line -------------
@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    import torch

    from atlas.model.module import AtlasModel
    from atlas.training.run import model_config
    from conftest import compose_train, tiny_overrides

    cfg = compose_train(tiny_overrides(Path("/nonexistent"), tmp_path_factory.mktemp("cfg")))
    model = AtlasModel(model_config(cfg))
    path = tmp_path_factory.mktemp("ckpt") / "tiny.ckpt"
    torch.save({"state_dict": model.state_dict(), "hyper_parameters": dict(model.hparams)}, path)
    return path


def _run(args, tmp_path, full_error: bool = False) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}
    env["OMP_NUM_THREADS"] = "1"
    if full_error:
        env["HYDRA_FULL_ERROR"] = "1"
    return subprocess.run([sys.executable, *[str(a) for a in args]], cwd=tmp_path, env=env, capture_output=True,
                          text=True, timeout=300)


def _one_error_line(proc: subprocess.CompletedProcess, *needles: str) -> str:
    assert proc.returncode == 1, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr
    assert "Traceback" not in proc.stderr and "Error executing job" not in proc.stderr
    for n in needles:
        assert n in lines[0]
    return lines[0]


def test_reconstruct_missing_scene_folder_is_one_error_line(checkpoint, tmp_path):
    missing = tmp_path / "no_such_scene"
    args = [ROOT / "reconstruct.py", f"ckpt={checkpoint}", f"scene={missing}", f"out={tmp_path / 'out'}"]
    _one_error_line(_run(args, tmp_path), str(missing), "does not exist")
    full = _run(args, tmp_path, full_error=True)
    assert full.returncode != 0 and "Traceback" in full.stderr and str(missing) in full.stderr


def test_evaluate_missing_scene_folder_is_one_error_line(tmp_path):
    from atlas.runtime.io import write_ply

    pred = tmp_path / "pred"
    write_ply(pred / "scene0000_00.ply", np.eye(3), np.array([[0, 1, 2]]))
    data = tmp_path / "data"
    data.mkdir()
    args = [ROOT / "evaluate.py", f"pred={pred}", f"data={data}"]
    _one_error_line(_run(args, tmp_path), str(data / "scene0000_00"), "does not exist")
    full = _run(args, tmp_path, full_error=True)
    assert full.returncode != 0 and "Traceback" in full.stderr


# -- 6. the checker pointed at the wrong folder ---------------------------------
def _check_cli(capsys, folder: Path) -> tuple[int, str]:
    from atlas.data.check import main

    rc = main([f"scene={folder}"])
    return rc, capsys.readouterr().err


def _raw_scannet(root: Path, names=("scene0000_00", "scene0001_00")) -> Path:
    for n in names:
        (root / "scans" / n).mkdir(parents=True)
        (root / "scans" / n / f"{n}.sens").write_bytes(b"")
    return root


def test_checker_on_a_raw_scannet_scans_folder_says_to_prepare_it(tmp_path, capsys):
    raw = _raw_scannet(tmp_path / "raw")
    for folder in (raw / "scans", raw):
        rc, err = _check_cli(capsys, folder)
        assert rc != 0 and err.startswith("error: ")
        assert "raw ScanNet" in err and "prepare_data.py dataset=scannet" in err and "scene0000_00" in err
        assert "pose folder does not exist" not in err
    rc, err = _check_cli(capsys, raw / "scans" / "scene0001_00")
    assert "raw ScanNet scene" in err and "scenes=[scene0001_00]" in err


def test_checker_on_a_dataset_root_names_a_scene_to_check(tmp_path, capsys):
    for n in ("scene0000_00", "scene0001_00", "scene0002_00"):
        (tmp_path / "prepared" / n / "pose").mkdir(parents=True)
    rc, err = _check_cli(capsys, tmp_path / "prepared")
    assert rc != 0 and err.startswith("error: ")
    assert "dataset folder holding 3 scene folder(s)" in err and f"scene={tmp_path / 'prepared' / 'scene0000_00'}" in err


def test_checker_on_an_unknown_folder_still_says_the_pose_folder_is_missing(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    rc, err = _check_cli(capsys, tmp_path / "empty")
    assert rc != 0 and "pose folder does not exist" in err


# -- 7. silent problems of a preparation are printed ----------------------------
def test_preparation_warns_about_skipped_poses_missing_splits_and_label_table(scene_src, tmp_path, capsys):
    from atlas.data.scannet import prepare_scannet

    raw_root = tmp_path / "raw"
    raw = _raw_export(scene_src, raw_root, "scene0000_00")  # no GT mesh, no split files, no label table
    (raw / "pose" / "4.txt").write_text(("-inf " * 4 + "\n") * 4)
    summary = prepare_scannet(raw_root, tmp_path / "out", image_size=(64, 48), voxel_sizes_m=[0.32], num_workers=1,
                              progress=False)
    err = capsys.readouterr().err
    warnings = [ln for ln in err.splitlines() if ln.startswith("warning: ")]
    assert summary["prepared"] == 1 and summary["splits"] == {}
    assert any("scene0000_00: 1 frame(s) skipped" in w and "inf/NaN" in w for w in warnings), err
    assert any("scannetv2_train.txt" in w and "scannetv2_val.txt" in w and "split" in w for w in warnings), err
    assert any("scannetv2-labels.combined.tsv" in w and "scene0000_00" in w for w in warnings), err
    assert summary["warnings"] == [w[len("warning: "):] for w in warnings]


def test_preparation_with_splits_and_labels_prints_no_warning(scene_src, tmp_path, capsys):
    from atlas.data.scannet import prepare_scannet

    raw_root = tmp_path / "raw"
    raw = _raw_export(scene_src, raw_root, "scene0000_00")
    shutil.copyfile(next(scene_src.glob("*_vh_clean_2.labels.ply")), raw / "scene0000_00_vh_clean_2.labels.ply")
    for split in ("train", "val", "test"):
        (raw_root / f"scannetv2_{split}.txt").write_text("scene0000_00\n" if split == "train" else "")
    summary = prepare_scannet(raw_root, tmp_path / "out", image_size=(64, 48), voxel_sizes_m=[0.32], num_workers=1,
                              progress=False)
    assert summary["prepared"] == 1 and summary["warnings"] == []
    assert "warning:" not in capsys.readouterr().err


# -- 9. one rule for the intrinsics of a resized image ---------------------------
def test_resize_intrinsics_keeps_the_principal_point_of_a_centred_camera():
    from atlas.geometry.projection import resize_intrinsics

    K = np.array([[1170.0, 0.0, 648.0], [0.0, 1170.0, 484.0], [0.0, 0.0, 1.0]])
    K2 = resize_intrinsics(K, (1296, 968), (640, 480))
    assert K2[0, 2] == pytest.approx(320.0, abs=1e-9) and K2[1, 2] == pytest.approx(240.0, abs=1e-9)
    assert K2[0, 0] == pytest.approx(1170.0 * 640 / 1296) and K2[1, 1] == pytest.approx(1170.0 * 480 / 968)
    assert K[0, 2] == 648.0  # the input is not modified
    with pytest.raises(ValueError):
        resize_intrinsics(K, (0, 968), (640, 480))


def test_resize_intrinsics_is_the_rule_of_feature_strides():
    import torch

    from atlas.geometry.projection import resize_intrinsics, scale_intrinsics

    K = np.array([[500.0, 0.5, 320.0], [0.0, 510.0, 240.0], [0.0, 0.0, 1.0]])
    by_stride = scale_intrinsics(torch.tensor(K), 0.25, 0.25).numpy()
    np.testing.assert_allclose(resize_intrinsics(K, (640, 480), (160, 120)), by_stride, rtol=0, atol=1e-12)
    # a resize followed by a stride equals one scaling (the rule composes)
    twice = scale_intrinsics(torch.tensor(resize_intrinsics(K, (640, 480), (320, 240))), 0.25, 0.25).numpy()
    np.testing.assert_allclose(twice, resize_intrinsics(K, (640, 480), (80, 60)), rtol=0, atol=1e-12)


def test_every_image_resize_uses_the_one_rule(scene_src, tmp_path):
    from atlas.data.scannet import prepare_scannet_scene
    from atlas.data.scene import SceneFolder
    from atlas.data.scenes import resize_image
    from atlas.geometry.projection import resize_intrinsics

    src = SceneFolder(scene_src)
    raw = _raw_export(scene_src, tmp_path / "raw", "scene0000_00")
    prepare_scannet_scene(raw, tmp_path / "out", image_size=(40, 30), voxel_sizes_m=[0.32])
    got = SceneFolder(tmp_path / "out" / "scene0000_00").intrinsics_color
    want = resize_intrinsics(src.intrinsics_color, src.color_size, (40, 30))
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)
    _img, K_train = resize_image(src.read_color(src.frame_ids[0]), src.intrinsics_color, (40, 30))
    np.testing.assert_allclose(K_train, want, rtol=0, atol=1e-12)


# -- 4. the GT picture of a scene without a GT mesh -----------------------------
def test_gt_picture_of_a_scene_without_mesh_shows_the_depth_fused_surface(tmp_path):
    from atlas.data.prepare import load_scene_gt
    from atlas.evaluation.run import evaluate_predictions
    from atlas.geometry.meshing import tsdf_to_mesh
    from atlas.runtime.io import write_ply

    data = tmp_path / "data"
    scene = _scene(data, seed=5, name="room", gt=[0.16])
    for mesh in scene.glob("*.ply"):
        mesh.unlink()
    grid, tsdf, _ = load_scene_gt(scene, 0.16)
    v, f = tsdf_to_mesh(tsdf, grid, observed=tsdf < 1)
    write_ply(tmp_path / "pred" / "room.ply", v, f)
    out = tmp_path / "eval"
    evaluate_predictions(str(tmp_path / "pred"), str(data), ["room"], str(out), depth_metrics=False, log=lambda m: None)
    img = np.asarray(Image.open(out / "pictures" / "room_gt.png").convert("RGB"))
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 20  # not blank
    report = (out / "report.md").read_text()
    assert "depth-fused TSDF surface (the scene has no GT mesh)" in report
