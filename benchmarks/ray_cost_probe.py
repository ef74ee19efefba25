"""How good is the colour-variance cue when it is compared along each ray instead of voxel by voxel?

No learning: for each room, the colour variance over the frames (the CPU
recipe's features and accumulator), the argmin along every frame's rays
(:func:`atlas.geometry.ray_cost.ray_argmin_depth`), fused into a TSDF and
meshed where observed. The predictions are written as ``<out>/<scene>.{npz,ply}``
and scored with ``evaluate.py pred=<out> ... protocol=atlas_fixed``; the mean
and per-room metrics go to ``benchmarks/results/ray_cost_probe/<name>.json``.

    python benchmarks/ray_cost_probe.py name=heldout_all num_frames=all       # the 4 held-out rooms, every frame
    python benchmarks/ray_cost_probe.py name=heldout_20 num_frames=20         # 20 evenly spaced frames
    python benchmarks/ray_cost_probe.py name=unseen_all data=data/unseen_seed scenes=[synth_0000,...]
        [image_size=[160,120]] [depth_scale=4] [step_vox=0.5] [min_views=3] [out=outputs/ray_cost_probe/NAME]
        [backbone={name:census}]   # the features whose variance is the cost (default: colour)
        [mask_colourless=true]     # leave out the pixels dark in every frame (atlas.data.pixel_mask), as reconstruction does

``depth_scale=4`` marches 40 x 30 rays per 160 x 120 frame, as ``accumulator=ray_cue``
(``ray_width=40``) does.
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from atlas.accumulators.ray_cue import RayCueAccumulator, resize_valid_mask  # noqa: E402
from atlas.backbones import BACKBONES  # noqa: E402
from atlas.backbones.light import Colour  # noqa: E402
from atlas.baselines.gt_fusion import save_prediction  # noqa: E402
from atlas.evaluation.invoke import run_evaluate, scenes_override  # noqa: E402
from atlas.runtime.cli import tool_args  # noqa: E402
from atlas.data.prepare import load_scene_gt  # noqa: E402
from atlas.data.pixel_mask import colourless_from_max  # noqa: E402
from atlas.data.scene import SceneFolder  # noqa: E402
from atlas.data.scenes import load_frames, select_frames  # noqa: E402
from atlas.geometry.prediction import Prediction  # noqa: E402
from atlas.geometry.meshing import tsdf_to_mesh  # noqa: E402
from atlas.geometry.projection import scale_intrinsics  # noqa: E402
from atlas.geometry.ray_cost import ray_cost_tsdf  # noqa: E402
from atlas.runtime.io import write_json_atomic  # noqa: E402


def cue_prediction(scene_dir, num_frames=None, image_size=(160, 120), depth_scale=4, min_views=3, step_vox=0.5,
                   voxel_size_m=0.08, backbone=None, mask_colourless=True, perturb_poses=None):
    """The ray cue of a prepared scene on its GT grid, fused and meshed where observed: ``(Prediction, frames used)``.

    ``num_frames``: None = every frame, else that many evenly spaced frames. ``mask_colourless``: leave out
    the pixels dark in every frame (:mod:`atlas.data.pixel_mask`), as reconstruction does. ``perturb_poses``:
    a function of the frame ids and their ``cam_to_world (T, 4, 4)`` giving the poses to use instead
    (``benchmarks/pose_noise_cue.py``; the ground truth keeps the files' poses).
    """
    scene_dir = Path(scene_dir)
    grid, _, _ = load_scene_gt(scene_dir, float(voxel_size_m))
    scene = SceneFolder(str(scene_dir))
    ids = np.asarray(scene.frame_ids)[select_frames(len(scene.frame_ids), num_frames, None)]
    fr = load_frames(scene, ids, list(image_size))
    if perturb_poses is not None:
        fr["cam_to_world"] = perturb_poses(ids, fr["cam_to_world"])
    features = BACKBONES.build(dict(backbone)) if backbone else Colour()
    acc = RayCueAccumulator(mean=False, variance=True, ray=False)  # the variance alone: the cost
    acc.reset(grid)
    colourless = colourless_from_max(fr["images"].amax(dim=(0, 1)), len(ids)) if mask_colourless else None
    valid = None if colourless is None or not bool(colourless.any()) else ~colourless
    with torch.no_grad():
        acc.add(features(fr["images"]), fr["intrinsics"], fr["cam_to_world"], valid=valid)
        vol, count = acc.result()
        cost = vol.sum(0)
        f = 1.0 / float(depth_scale)
        W, H = image_size
        K = scale_intrinsics(fr["intrinsics"], f, f)
        hw = (int(round(H * f)), int(round(W * f)))
        tsdf, weight = ray_cost_tsdf(cost, count[0], grid, K, fr["cam_to_world"], hw, min_views=float(min_views),
                                     step_m=float(step_vox) * grid.voxel_size_m,
                                     valid=None if valid is None else resize_valid_mask(valid, len(ids), hw, valid.device))
    tsdf, weight = tsdf.numpy(), weight.numpy()
    v, fc = tsdf_to_mesh(tsdf, grid, observed=weight > 0)
    return Prediction(v, fc, tsdf=tsdf, grid=grid, source="ray-argmin of colour variance"), len(ids)


def main(argv=None) -> None:
    args = tool_args(argv, {"name": ..., "data": "data/synthetic", "scenes": None, "out": None, "num_frames": "20",
                           "image_size": [160, 120], "depth_scale": 4, "min_views": 3, "step_vox": 0.5, "voxel_size_m": 0.08,
                           "backbone": None, "mask_colourless": True}, __doc__)
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from learning_curve import held_out_scenes

    scenes = args["scenes"] or held_out_scenes()
    scenes = [scenes] if isinstance(scenes, str) else list(scenes)
    out = Path(args["out"] or ROOT / "outputs" / "ray_cost_probe" / str(args["name"])).resolve()
    nf = None if str(args["num_frames"]) in ("all", "None") else int(args["num_frames"])
    for s in scenes:
        t0 = time.perf_counter()
        pred, n = cue_prediction(Path(args["data"]) / s, nf, args["image_size"], args["depth_scale"],
                                 args["min_views"], args["step_vox"], args["voxel_size_m"], args["backbone"],
                                 args["mask_colourless"])
        save_prediction(pred, out, s)
        print(f"{s}: {n} frames, {len(pred.faces)} faces, {time.perf_counter() - t0:.1f} s", flush=True)
    _, rec = run_evaluate([f"pred={out}", f"data={args['data']}", scenes_override(scenes), "pictures=false"],
                          out, cwd=ROOT, stdout=subprocess.DEVNULL)
    keep = ("fscore", "prec", "recall", "l1", "acc", "comp")
    mean = {k: rec["mean"]["atlas"][k] for k in keep}
    result = {"name": args["name"], "data": str(args["data"]), "scenes": scenes, "num_frames": args["num_frames"],
              "image_size": list(args["image_size"]), "depth_scale": args["depth_scale"], "step_vox": args["step_vox"],
              "min_views": args["min_views"], "backbone": args["backbone"] or {"name": "colour"},
              "mask_colourless": args["mask_colourless"],
              "protocol": "atlas_fixed", "mean": mean,
              "per_scene": {s: {k: v[k] for k in keep} for s, v in rec["per_scene"]["atlas"].items()}}
    dst = ROOT / "benchmarks" / "results" / "ray_cost_probe" / f"{args['name']}.json"
    write_json_atomic(dst, result)
    print(f"{args['name']}: F {mean['fscore']:.3f}, precision {mean['prec']:.3f}, recall {mean['recall']:.3f}, "
          f"L1 {mean['l1']:.3f} -> {dst}")


if __name__ == "__main__":
    main()
