"""Sweep aggregation (the frame-count ablation) and evaluate.py as a Hydra multirun."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from atlas.evaluation.ablation import aggregate, collect_sweep
from atlas.runtime.io import write_json_atomic


def _fake_job(root: Path, frames, f, l1, protocol="atlas"):
    params = {"protocol": protocol, "num_frames": frames}
    write_json_atomic(root / f"num_frames={frames}" / f"metrics_{protocol}.json",
                      {"params": params, "mean": {"atlas": {"fscore": f, "l1": l1, "acc": 0.1}}, "per_scene": {}})


def test_rows_sorted_by_frames_then_all(tmp_path):
    for frames, f, l1 in [("all", 0.6, 0.2), (25, 0.5, 0.3), (100, 0.58, 0.22), (10, 0.3, 0.5)]:
        _fake_job(tmp_path, frames, f, l1)
    _fake_job(tmp_path, 10, 0.35, 0.45, protocol="occlusion_mask")
    rows = collect_sweep(tmp_path, "num_frames", protocol="atlas")
    assert [r["num_frames"] for r in rows] == [10, 25, 100, "all"]
    assert [r["fscore"] for r in rows] == [0.3, 0.5, 0.58, 0.6]
    paths = aggregate(tmp_path, "num_frames")
    md = paths["md"].read_text()
    assert "| num_frames | protocol | L1 | Acc | Comp | Prec | Recall | F |" in md
    assert "| 10 | atlas | 0.500 | 0.100 | n/a | n/a | n/a | 0.300 |" in md
    assert "| 10 | occlusion_mask |" in md
    from PIL import Image

    img = np.asarray(Image.open(paths["png"]))
    assert img.ndim == 3 and (img < 250).any()  # something was drawn
    assert json.loads(paths["json"].read_text())["key"] == "num_frames"
    with pytest.raises(FileNotFoundError, match="train_num_frames"):
        aggregate(tmp_path, "train_num_frames")


@pytest.mark.slow
def test_evaluate_multirun_aggregates_its_jobs(tiny_scenes, tmp_path):
    from atlas.baselines.gt_fusion import fuse_true_depth, save_prediction
    from atlas.evaluation.scene_eval import SceneEvaluator

    pred = tmp_path / "pred"
    ev = SceneEvaluator(str(tiny_scenes / "synth_0002"), 0.16)
    save_prediction(fuse_true_depth(ev, ev.gt_grid), pred, "synth_0002")
    root = Path(__file__).resolve().parents[2]
    cmd = [sys.executable, str(root / "evaluate.py"), "-m", f"pred={pred}", f"data={tiny_scenes}",
           "protocol=atlas,occlusion_mask", "pictures=false", "point_voxel_m=0.05", "depth_metrics=false"]
    run = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr[-2000:]
    sweep = pred / "sweep"
    jobs = sorted(p.name for p in sweep.iterdir() if p.is_dir())  # one folder per job, named by its overrides
    assert len(jobs) == 2 and jobs[0].endswith("protocol=atlas") and jobs[1].endswith("protocol=occlusion_mask")
    assert (sweep / jobs[0] / "metrics.json").is_file() and (sweep / jobs[1] / "metrics_occlusion_mask.json").is_file()
    md = (sweep / "ablation.md").read_text()
    assert "| all | atlas |" in md and "| all | occlusion_mask |" in md
    assert (sweep / "ablation.png").is_file()
