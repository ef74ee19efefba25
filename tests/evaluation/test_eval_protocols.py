"""The protocols end to end on a tiny room: identical meshes, unseen geometry, bad input, report files."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import trimesh

from atlas.baselines.gt_fusion import fuse_true_depth, save_prediction
from atlas.data.prepare import load_scene_gt
from atlas.evaluation.protocols import PROTOCOLS, parse_protocols
from atlas.evaluation.run import GT_FUSION, evaluate_predictions
from atlas.evaluation.scene_eval import SceneEvaluator, check_mesh
from atlas.geometry.prediction import Prediction
from atlas.runtime.io import DataError, write_ply

SCENE = "synth_0001"
VOXEL = 0.16


@pytest.fixture(scope="module")
def evaluator(tiny_scenes):
    return SceneEvaluator(str(tiny_scenes / SCENE), VOXEL, threshold_m=0.1, point_voxel_m=0.05, gt_surface="mesh")


@pytest.fixture(scope="module")
def gt_prediction(tiny_scenes, evaluator):
    """The GT mesh itself as a prediction (with its labels), and the GT TSDF on the GT grid."""
    grid, tsdf, _ = load_scene_gt(tiny_scenes / SCENE, VOXEL)
    m = evaluator.gt_mesh
    return Prediction(m["vertices"], m["faces"], tsdf=tsdf, grid=grid, labels=m["label"].astype(np.int64))


def test_identical_meshes_under_every_protocol(evaluator, gt_prediction):
    r = evaluator.evaluate_all(gt_prediction, list(PROTOCOLS.values()))
    # the masked sides are the same points: a perfect score
    assert r["occlusion_mask"]["fscore"] == 1.0 and r["occlusion_mask"]["acc"] == 0.0
    # both sides re-fused and re-meshed the same way (up to float summation order in the fusion)
    assert r["atlas_fixed"]["fscore"] > 0.98 and r["atlas_fixed"]["acc"] < 0.01 and r["atlas_fixed"]["comp"] < 0.01
    for name in PROTOCOLS:
        assert r[name]["l1"] < 1e-6
        # (not exactly 1: where two objects touch, coincident vertices carry different labels)
        assert r[name]["miou_nyu40"] > 0.98 and r[name]["miou_scannet20"] > 0.98
        assert r[name]["abs_rel"] < 1e-3 and r[name]["delta1"] > 0.999 and r[name]["depth_comp"] > 0.99
    # "atlas" trims only the prediction: all of it is right, but the unseen GT is missed
    assert r["atlas"]["prec"] > 0.95 and r["atlas"]["recall"] <= r["atlas_fixed"]["recall"]


def test_semantics_is_scored_on_the_gt_vertices_the_frames_saw(evaluator, gt_prediction):
    seen = evaluator.seen_gt_vertices()
    assert 0.05 < seen.mean() < 0.95  # a synthetic room's mesh holds more than its frames show
    gt = gt_prediction.labels
    wrong = np.where(seen, gt, np.where(gt == 1, 2, 1))  # every unseen vertex mislabelled
    pred = Prediction(gt_prediction.vertices, gt_prediction.faces, tsdf=gt_prediction.tsdf, grid=gt_prediction.grid,
                      labels=wrong)
    r = evaluator.evaluate_all(pred, [PROTOCOLS["atlas_fixed"]])["atlas_fixed"]
    assert r["miou_nyu40"] > 0.98 and math.isclose(r["semantic_gt_seen"], float(seen.mean()))
    # and a seen vertex mislabelled counts: the wall's seen vertices called floor
    on_wall = seen & (gt == 1)
    assert on_wall.any()
    pred.labels = np.where(on_wall, 2, gt)
    r = evaluator.evaluate_all(pred, [PROTOCOLS["atlas_fixed"]])["atlas_fixed"]
    assert r["iou_nyu40"]["wall"] == 0.0


def test_geometry_where_no_camera_looked_is_removed(evaluator, gt_prediction):
    box = trimesh.creation.box(extents=(2.0, 2.0, 2.0))
    lo = np.asarray(evaluator.gt_grid.origin_m)
    box.apply_translation(lo - 3.0)  # well outside the observed grid
    v = np.concatenate([gt_prediction.vertices, box.vertices])
    f = np.concatenate([gt_prediction.faces, box.faces + len(gt_prediction.vertices)])
    with_box = Prediction(v, f, tsdf=gt_prediction.tsdf, grid=gt_prediction.grid)
    a = evaluator.evaluate_all(with_box, [PROTOCOLS["atlas"], PROTOCOLS["occlusion_mask"]])
    # a surviving box point would be 2 m or more from the GT (the trimmed room itself is double-walled in places)
    assert a["occlusion_mask"]["prec"] > 0.99 and a["occlusion_mask"]["acc"] < 0.03
    assert a["atlas"]["prec"] > 0.95 and a["atlas"]["acc"] < 0.05
    untrimmed = evaluator.evaluate(gt_prediction.tsdf, gt_prediction.grid, v, f, trim=False)
    assert untrimmed["prec"] < 0.95 and untrimmed["acc"] > 0.05  # without a protocol the box costs precision


def test_missing_and_empty_predictions(evaluator):
    worst = evaluator.worst_case(PROTOCOLS["occlusion_mask"])
    assert worst["acc"] == 1.0 and worst["comp"] == 1.0 and worst["fscore"] == 0.0 and worst["depth_comp"] == 0.0
    obs = evaluator.gt_tsdf < 1
    assert math.isclose(worst["l1"], float((1 + np.abs(evaluator.gt_tsdf[obs])).mean()))
    empty = Prediction(np.zeros((0, 3)), np.zeros((0, 3), np.int64))
    r = evaluator.evaluate_all(empty, list(PROTOCOLS.values()))
    assert math.isinf(r["atlas"]["acc"]) and r["atlas"]["fscore"] == 0.0
    assert r["occlusion_mask"]["acc"] == 1.0 and r["occlusion_mask"]["depth_comp"] == 0.0


def test_mesh_checks():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]], float)
    fan = np.array([[0, 1, 2], [0, 1, 3], [0, 1, 4]])  # edge (0, 1) shared by three faces
    assert any("non-manifold" in n for n in check_mesh(v, fan, "m.ply"))
    assert check_mesh(v, fan[:1], "m.ply") == []
    assert "empty mesh" in check_mesh(v, np.zeros((0, 3)), "m.ply")[0]
    with pytest.raises(DataError, match="m.ply.*outside"):
        check_mesh(v, np.array([[0, 1, 9]]), "m.ply")
    with pytest.raises(DataError, match="not finite"):
        check_mesh(np.full((3, 3), np.nan), np.array([[0, 1, 2]]), "m.ply")


def test_parse_protocols():
    assert [p.name for p in parse_protocols("all")] == list(PROTOCOLS)
    assert [p.name for p in parse_protocols("atlas,occlusion_mask")] == ["atlas", "occlusion_mask"]
    with pytest.raises(ValueError, match="known: atlas"):
        parse_protocols("atlass")


@pytest.fixture(scope="module")
def fused_predictions(tiny_scenes, evaluator, tmp_path_factory):
    """GT-depth fusion of two scenes saved as predictions."""
    out = tmp_path_factory.mktemp("pred")
    for scene in ("synth_0001", "synth_0002"):
        ev = evaluator if scene == SCENE else SceneEvaluator(str(tiny_scenes / scene), VOXEL, point_voxel_m=0.05)
        save_prediction(fuse_true_depth(ev, ev.gt_grid), out, scene)
    return out


@pytest.fixture()
def pred_dir(fused_predictions, tmp_path):
    """A fresh copy of :func:`fused_predictions` (tests may damage it)."""
    import shutil

    return Path(shutil.copytree(fused_predictions, tmp_path / "pred"))


def test_run_writes_every_protocol_and_the_report(tiny_scenes, pred_dir, tmp_path):
    out = tmp_path / "eval"
    res = evaluate_predictions(str(pred_dir), str(tiny_scenes), ["synth_0001", "synth_0002"], str(out),
                               protocol="all", baselines=["gt_fusion"], log=lambda *_: None, threshold_m=0.1,
                               point_voxel_m=0.05)
    assert set(res) == set(PROTOCOLS) and set(res["atlas"]) == {"atlas", GT_FUSION}
    for name in PROTOCOLS:
        data = json.loads((out / f"metrics_{name}.json").read_text())
        assert data["params"]["protocol"] == name and data["params"]["threshold_m"] == 0.1
        assert data["params"]["clamp_m"] == (1.0 if name == "occlusion_mask" else None)
        md = (out / f"metrics_{name}.md").read_text()
        assert "| method | L1 | Acc | Comp | Prec | Recall | F |" in md and f"protocol={name}" in md
        assert "AbsRel | AbsDiff | SqRel | RMSE" in md
        csv = (out / f"metrics_{name}.csv").read_text().splitlines()
        assert csv[0].startswith("method,scene,l1,acc,comp,prec,recall,fscore") and csv[1].endswith(name)
    assert not (out / "metrics.json").exists()  # several protocols: one file set each
    page = (out / "report.md").read_text()
    assert "atlas | occlusion_mask" in page and "![ground truth](pictures/synth_0001_gt.png)" in page
    assert (out / "pictures" / "synth_0002_atlas_error.png").is_file()
    assert (out / "baselines" / "gt_fusion" / "synth_0001.ply").is_file()
    assert not list(out.rglob("*.tmp"))


def test_missing_prediction_is_an_error_or_worst_case(tiny_scenes, pred_dir, tmp_path):
    (pred_dir / "synth_0002.ply").unlink()
    with pytest.raises(DataError, match=r"synth_0002.ply: predicted mesh not found.*protocol atlas"):
        evaluate_predictions(str(pred_dir), str(tiny_scenes), ["synth_0001", "synth_0002"], str(tmp_path / "a"),
                             protocol="atlas", pictures=False, log=lambda *_: None, point_voxel_m=0.05)
    res = evaluate_predictions(str(pred_dir), str(tiny_scenes), ["synth_0001", "synth_0002"], str(tmp_path / "b"),
                               protocol="occlusion_mask", pictures=False, log=lambda *_: None, point_voxel_m=0.05)
    s = res["occlusion_mask"]["atlas"]["synth_0002"]
    assert s["fscore"] == 0.0 and s["acc"] == 1.0
    data = json.loads((tmp_path / "b" / "metrics.json").read_text())
    assert any("worst-case" in n for n in data["params"]["notes"])


def test_mismatched_grid_and_bad_files(tiny_scenes, pred_dir, tmp_path):
    from atlas.runtime.io import load_npz, save_npz_atomic

    arrays = load_npz(pred_dir / "synth_0001.npz")
    save_npz_atomic(pred_dir / "synth_0001.npz", dict(arrays, voxel_size=np.asarray(0.05), voxel_size_m=np.asarray(0.05)))
    with pytest.raises(DataError, match=r"tsdf_05.npz.*0.05 m.*prepared at: 0.16, 0.32, 0.64"):
        evaluate_predictions(str(pred_dir), str(tiny_scenes), ["synth_0001"], str(tmp_path / "a"), pictures=False,
                             point_voxel_m=0.05,
                             log=lambda *_: None)
    save_npz_atomic(pred_dir / "synth_0001.npz", dict(arrays, dims=np.asarray([1, 2, 3])))
    with pytest.raises(DataError, match="synth_0001.npz: tsdf shape"):
        evaluate_predictions(str(pred_dir), str(tiny_scenes), ["synth_0001"], str(tmp_path / "b"), pictures=False,
                             point_voxel_m=0.05,
                             log=lambda *_: None)
    write_ply(pred_dir / "synth_0002.ply", np.zeros((3, 3)), np.array([[0, 1, 5]]))
    with pytest.raises(DataError, match="synth_0002.ply: faces index"):
        evaluate_predictions(str(pred_dir), str(tiny_scenes), ["synth_0002"], str(tmp_path / "c"), pictures=False,
                             point_voxel_m=0.05,
                             log=lambda *_: None)


def test_run_evaluate_runs_the_cli_and_reads_its_metrics(tiny_scenes, pred_dir, tmp_path):
    """``atlas.evaluation.invoke``: the scripts' one way to score with evaluate.py (a process of its own)."""
    import subprocess

    from atlas.evaluation.invoke import display_command, read_metrics, run_evaluate, scenes_override

    log = tmp_path / "eval.log"
    with open(log, "w") as fh:
        cmd, metrics = run_evaluate([f"pred={pred_dir}", f"data={tiny_scenes}", scenes_override(["synth_0001"]),
                                     "pictures=false", "depth_metrics=false", "threshold_m=0.1",
                                     f"hydra.run.dir={tmp_path / 'run'}"], tmp_path / "run", stdout=fh)
    assert cmd[-1] == "protocol=atlas_fixed" and display_command(cmd).startswith("python evaluate.py pred=")
    assert set(metrics["per_scene"]["atlas"]) == {"synth_0001"}
    assert metrics["mean"]["atlas"]["fscore"] > 0.9  # true-depth fusion scored against its own scene
    assert metrics == read_metrics(tmp_path / "run")
    with pytest.raises(DataError, match="metrics_occlusion_mask.json: no metrics"):
        read_metrics(tmp_path / "run", "occlusion_mask")
    (tmp_path / "metrics_atlas_fixed.json").write_text("{not json")
    with pytest.raises(DataError, match="not valid JSON"):
        read_metrics(tmp_path)
    with open(log, "a") as fh, pytest.raises(subprocess.CalledProcessError):
        run_evaluate([f"pred={tmp_path / 'missing'}", f"data={tiny_scenes}"], tmp_path, stdout=fh)


def test_label_pictures_grey_out_what_no_frame_saw(tiny_scenes, evaluator, gt_prediction, tmp_path, monkeypatch):
    """The GT label picture shows what the semantic scores count: unseen vertices drawn as label 0 (grey)."""
    import atlas.evaluation.run as run

    pred = tmp_path / "pred"
    save_prediction(gt_prediction, pred, SCENE)
    seen_args = {}
    real_render = run.render_scene_pictures

    def spy(*args, **kwargs):
        seen_args.update(kwargs)
        return real_render(*args, **kwargs)

    monkeypatch.setattr(run, "render_scene_pictures", spy)
    evaluate_predictions(str(pred), str(tiny_scenes), [SCENE], str(tmp_path / "eval"), protocol="atlas_fixed",
                         log=lambda *_: None, threshold_m=0.1, point_voxel_m=0.05)
    seen = evaluator.seen_gt_vertices()
    gt = evaluator.gt_mesh["label"]
    np.testing.assert_array_equal(seen_args["gt_labels"], np.where(seen, gt, 0))
    assert (tmp_path / "eval" / "pictures" / f"{SCENE}_gt_labels.png").is_file()
    assert (tmp_path / "eval" / "pictures" / f"{SCENE}_atlas_labels.png").is_file()
