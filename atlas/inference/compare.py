"""Trained model vs the same model untrained vs TSDF fusion of the true depth, on held-out scenes.

    python -m atlas.inference.compare ckpt=PATH data=DATA_ROOT scenes=[synth_0056,...] out=DIR

For every scene: reconstruct with the checkpoint (mesh + volumes written to
``out``), reconstruct with an untrained model of the same config (same seed),
fuse the true depth on the same grid, evaluate all three with the "atlas"
protocol (:mod:`atlas.evaluation.scene_eval`) and write ``metrics.{json,csv,md}``
and ``preview.png`` (prediction, ground-truth fusion) to ``out``. The ground
truth surface is the true depth back-projected (``gt_surface=depth``, as the
README's results table); ``gt_surface=auto`` uses the GT mesh as ``evaluate.py`` does.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np
import torch

from atlas.runtime.cli import tool_args
from atlas.geometry.fusion import fuse_depth_tsdf
from atlas.geometry.meshing import tsdf_to_mesh
from atlas.model.module import AtlasModel
from atlas.inference.reconstruction import reconstruct_scene, save_reconstruction
from atlas.inference.run import load_model
from atlas.runtime.precision import autocast_dtype
from atlas.evaluation.preview import render_preview, save_png
from atlas.evaluation.report import COLUMNS, write_report
from atlas.evaluation.scene_eval import SceneEvaluator

TRAINED, UNTRAINED, FUSION = "atlas (trained)", "atlas (untrained)", "TSDF fusion of true depth (upper bound)"


def compare(ckpt: str, data: str, scenes: Sequence[str], out: str, num_frames: Optional[int] = None,
            untrained: bool = True, upper_bound: bool = True, precision: str = "auto", seed: int = 0,
            threshold_m: Optional[float] = None, gt_surface: str = "depth",
            log=print) -> Dict[str, Dict[str, Dict[str, float]]]:
    dtype = autocast_dtype(precision)
    model = load_model(ckpt)
    models = {TRAINED: model}
    if untrained:
        torch.manual_seed(seed)
        models[UNTRAINED] = AtlasModel(model.cfg)
    results: Dict[str, Dict[str, Dict[str, float]]] = {name: {} for name in models}
    if upper_bound:
        results[FUSION] = {}
    params = {}
    previews: List[np.ndarray] = []
    for scene in scenes:
        scene_dir = str(Path(data) / scene)
        ev = SceneEvaluator(scene_dir, model.voxel_size_m, threshold_m=threshold_m, gt_surface=gt_surface)
        params = ev.params
        grid = None
        for name, m in models.items():
            t0 = time.perf_counter()
            rec = reconstruct_scene(m, scene_dir, num_frames=num_frames, autocast_dtype=dtype, log=log)
            if name == TRAINED:
                save_reconstruction(rec, out)
                grid = rec.grid
                if not previews:
                    colors = rec.vertex_attributes.get("colors")
                    previews.append(render_preview(rec.vertices, rec.faces, colors, width=480, height=360))
            results[name][scene] = ev.evaluate(rec.volumes["tsdf"], rec.grid, rec.vertices, rec.faces)
            log(f"{scene} {name}: " + ", ".join(f"{k}={results[name][scene][k]:.3f}" for k in COLUMNS)
                + f" ({time.perf_counter() - t0:.1f} s)")
        if upper_bound:
            results[FUSION][scene] = ev.fusion_upper_bound(grid)
            if len(previews) == 1:
                tsdf, weight = fuse_depth_tsdf(ev.depths, ev.K, ev.poses, grid, ev.trunc_vox, ev.max_depth_m)
                v, f = tsdf_to_mesh(tsdf.numpy(), grid, observed=weight.numpy() > 0)
                previews.append(render_preview(v, f, None, width=480, height=360))
            log(f"{scene} {FUSION}: " + ", ".join(f"{k}={results[FUSION][scene][k]:.3f}" for k in COLUMNS))
    if previews:
        save_png(Path(out) / "preview.png", np.concatenate(previews, axis=1))
    params = dict(params, num_frames=num_frames or "all", checkpoint=str(ckpt), scenes=len(scenes))
    paths = write_report(out, results, params)
    log(paths["md"].read_text())
    return results


def main(argv=None) -> None:
    args = tool_args(argv, {"ckpt": ..., "data": ..., "scenes": ..., "out": ..., "num_frames": None,
                           "untrained": True, "upper_bound": True, "precision": "auto", "threshold_m": None,
                           "gt_surface": "depth",
                           "torch_threads": None}, __doc__)
    threads = args.pop("torch_threads")
    if threads:
        torch.set_num_threads(int(threads))
    scenes = args.pop("scenes")
    compare(scenes=[scenes] if isinstance(scenes, str) else list(scenes), **args)
    print(f"atlas: results in {Path(args['out']).resolve()}")


if __name__ == "__main__":
    main()
