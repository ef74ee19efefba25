"""benchmarks/real_scenes.py without the reconstructions: its table (mean ± std over checkpoints), names, caches."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "benchmarks"))

import real_scenes as rs  # noqa: E402


def _scores(f):
    return {"F": f, "Prec": f, "Recall": f, "L1": 1 - f}


def _two_scenes():
    # scene a: model F 0.2 / 0.4 / 0.3 over three checkpoints, scene b: 0.4 / 0.6 / 0.8
    return {
        "a": {"cue": _scores(0.5), "mvs": _scores(0.6), "gt_fusion": _scores(0.9),
              "model": {"s0": _scores(0.2), "s1": _scores(0.4), "s2": _scores(0.3)}},
        "b": {"cue": _scores(0.7), "mvs": _scores(0.2), "gt_fusion": _scores(0.96),
              "model": {"s0": _scores(0.4), "s1": _scores(0.6), "s2": _scores(0.8)}},
    }


def test_table_is_the_mean_and_sample_std_over_checkpoints():
    s = rs.summarise(_two_scenes())
    assert s["methods"] == ["model", "cue", "mvs", "gt_fusion"] and s["ckpts"] == ["s0", "s1", "s2"]
    a, b = s["rows"]["a"]["model"], s["rows"]["b"]["model"]
    assert a["mean"] == pytest.approx(0.3) and a["std"] == pytest.approx(0.1) and a["n"] == 3  # sample std (ddof 1)
    assert b["mean"] == pytest.approx(0.6) and b["std"] == pytest.approx(0.2)
    # mean row: each checkpoint's mean over the scenes (0.3, 0.5, 0.55), then their mean and std
    m = s["mean"]["model"]
    assert m["per_ckpt"] == pytest.approx({"s0": 0.3, "s1": 0.5, "s2": 0.55})
    assert m["mean"] == pytest.approx(0.45) and m["std"] == pytest.approx(0.0175 ** 0.5)  # 0.1323
    assert s["mean"]["cue"]["mean"] == pytest.approx(0.6) and s["mean"]["mvs"]["mean"] == pytest.approx(0.4)
    assert s["mean"]["gt_fusion"]["mean"] == pytest.approx(0.93)
    lines = rs.markdown_table(s)
    assert lines[0] == "| scene | model (mean ± std, 3 ckpts) | cue alone | plane-sweep MVS | true-depth fusion |"
    assert "| `a` | 0.300 ± 0.100 | 0.500 | 0.600 | 0.900 |" in lines
    assert "| `b` | 0.600 ± 0.200 | 0.700 | 0.200 | 0.960 |" in lines
    assert lines[-1] == "| **mean** (2 scenes) | 0.450 ± 0.132 | 0.600 | 0.400 | 0.930 |"
    per = rs.per_ckpt_table(_two_scenes(), s)
    assert per[-1] == "| **mean** | 0.300 | 0.500 | 0.550 |"


def test_one_checkpoint_has_no_spread_and_an_incomplete_scene_is_left_out_of_the_mean():
    scenes = _two_scenes()
    for rec in scenes.values():
        rec["model"] = {"synthetic": rec["model"]["s1"]}
    del scenes["b"]["mvs"]
    s = rs.summarise(scenes)
    assert s["mean_over"] == ["a"]
    lines = rs.markdown_table(s)
    assert lines[0] == "| scene | model | cue alone | plane-sweep MVS | true-depth fusion |"
    assert "| `b` | 0.600 | 0.700 | — | 0.960 |" in lines
    assert lines[-1] == "| **mean** (1 scenes) | 0.400 | 0.500 | 0.600 | 0.900 |"
    assert rs.summarise({"a": {"cue": _scores(0.5), "model": {}}})["methods"] == ["cue"]


def test_names_and_lists():
    assert rs.as_list("[a.ckpt, b.ckpt]") == ["a.ckpt", "b.ckpt"] == rs.as_list("a.ckpt,b.ckpt")
    assert rs.as_list(["x"]) == ["x"] and rs.as_list(None) == []
    assert rs.derive_name(["weights/synthetic.ckpt"]) == "synthetic"
    runs = [f"outputs/seed{i}/checkpoints/last.ckpt" for i in range(3)]
    assert rs.unique_labels(runs) == ["seed0", "seed1", "seed2"] and rs.derive_name(runs) == "seed0_x3"
    assert rs.unique_labels(["a/x.ckpt", "b/x.ckpt"]) == ["x_0", "x_1"]


def test_source_key_follows_the_content(tmp_path):
    a = tmp_path / "a" / "scene"
    (a / "pose").mkdir(parents=True)
    (a / "pose" / "0.txt").write_text("1 0 0 0\n")
    k = rs.source_key(a)
    assert k == rs.source_key(a) and len(k) == 12
    assert rs.source_key(a, {"voxel_sizes_m": [0.08]}) != k
    (a / "pose" / "0.txt").write_text("2 0 0 0\n")
    assert rs.source_key(a) != k


def test_results_are_cached_by_their_parameters(tmp_path, monkeypatch):
    calls = []

    def fake_score(folder, data, scene, method, threads, pictures):
        return {"scores": _scores(0.5), "score_s": 0.1, "evaluate_command": "python evaluate.py"}

    def build(folder):
        calls.append(folder)
        return {"frames": 3}

    monkeypatch.setattr(rs, "score", fake_score)
    prep = {"key": "abc", "data": str(tmp_path)}
    args = ("cue", {"num_frames": "all"}, "room", prep, tmp_path, build, "1", False, False)
    first = rs.method_result(*args, log=lambda _: None)
    again = rs.method_result(*args, log=lambda _: None)
    assert len(calls) == 1 and not first["cached"] and again["cached"] and again["scores"]["F"] == 0.5
    assert json.loads((Path(first["folder"]) / "result.json").read_text())["frames"] == 3
    rs.method_result("cue", {"num_frames": 20}, "room", prep, tmp_path, build, "1", False, False, log=lambda _: None)
    rs.method_result(*args[:-1], True, log=lambda _: None)  # force=true
    assert len(calls) == 3


def test_picture_and_arguments(tmp_path):
    from PIL import Image

    png = tmp_path / "p.png"
    Image.new("RGB", (48, 36), (200, 10, 10)).save(png)
    out = tmp_path / "grid.png"
    rs.compose_picture(out, "room", [(png, "ground truth")] + [(None, f"m{i}") for i in range(7)], "room")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(SystemExit, match="unknown baseline"):
        rs.main([f"real_root={tmp_path}", "baselines=[cue,colmap]"])
    with pytest.raises(SystemExit, match="outside"):
        rs.main([f"real_root={tmp_path}", f"scratch={ROOT / 'tmp_real'}"])


def test_timing_table():
    t = {"build_s": 1.25, "score_s": 2.0}
    report = {"scenes": {"a": {"cue": t, "model": {"s0": {"build_s": 9.0, "score_s": 6.5}}}},
              "prepare": {"a": {"times_s": {"total": 6.04}}}}
    assert rs.timing_table(report) == ["| scene | prepare | model | cue alone |", "|---|---|---|---|",
                                       "| `a` | 6.0 | 9.0 + 6.5 | 1.2 + 2.0 |"]


@pytest.mark.parametrize("backbone", [None, {"name": "census"}], ids=["colour", "census"])
def test_the_cue_alone_reconstructs_a_scene(tiny_scenes, backbone):
    """The weight-free cue of ``real_scenes.py`` (``ray_cost_probe.cue_prediction``): the variance of the features
    as the ray march's cost, fused and meshed where observed, for both cue columns of the table."""
    import numpy as np

    from ray_cost_probe import cue_prediction

    pred, n = cue_prediction(tiny_scenes / "synth_0000", 8, (96, 72), depth_scale=4, min_views=2,
                             voxel_size_m=0.16, backbone=backbone)
    assert n == 8 and len(pred.faces) > 10 and np.isfinite(pred.vertices).all()
    tsdf = np.asarray(pred.tsdf)
    assert np.isfinite(tsdf).all() and (tsdf < 0).any() and (tsdf > 0).any()


def test_the_model_is_reconstructed_with_the_meshing_options_it_is_keyed_by(tmp_path, monkeypatch):
    commands = []

    def fake_run(cmd, log):
        commands.append(cmd)
        (tmp_path / "room.json").write_text(json.dumps({"num_frames": 5, "timings_s": {}, "grid": {"dims": [1, 1, 1]}}))
        return 0.1

    monkeypatch.setattr(rs, "_run", fake_run)
    build = rs.build_model("m.ckpt", str(tmp_path / "room"), "32", None, "1", 1, True, 4)
    assert build(tmp_path)["frames"] == 5
    cmd = commands[0]
    assert "mesh_near_prior_vox=1" in cmd and "mask_colourless=true" in cmd and "mesh_prior_min_frames=4" in cmd
    rs.build_model("m.ckpt", str(tmp_path / "room"), "32", 20, "1", None, False, 2)(tmp_path)
    assert {"mesh_near_prior_vox=null", "mask_colourless=false", "mesh_prior_min_frames=2", "num_frames=20"} <= set(commands[1])
