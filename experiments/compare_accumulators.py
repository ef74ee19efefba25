"""``mean`` vs ``ray_placement`` at an equal training budget on occlusion-heavy synthetic rooms.

    python experiments/compare_accumulators.py [steps=350] [threads=1] [parallel=true]
        [variants=mean,ray_placement] [num_scenes=16] [val_scenes=3] [occluders=4]
        [data=data/synthetic_occluded] [out=experiments/results/compare_accumulators]
        [work=outputs/compare_accumulators] [reuse=true]

1. Generates ``num_scenes`` rooms made to stress occlusion: every room
   L-shaped (``l_shape_prob=1``) and ``occluders`` extra free-standing tall
   pieces (room dividers, bookshelves, cabinets, refrigerators) besides the
   usual furniture (:func:`atlas.data.synthetic.layout.build_scene`). The last
   ``val_scenes`` are held out.
2. Trains the CPU recipe (``experiment=synthetic_cpu``, 8 cm voxels) once per
   variant for ``steps`` optimizer steps with the same seed, the same samples
   and ``torch_threads=threads`` (under ``nice``; ``parallel=true`` runs the
   variants side by side, each on its own thread budget).
3. Reconstructs the held-out rooms with every checkpoint and scores them with
   the "atlas" protocol (:mod:`atlas.inference.compare`); TSDF fusion of the
   true depth is scored once as the upper bound.

With ``reuse=true`` a variant whose checkpoint of the same step count
exists under ``work`` (same command, from an earlier run) is not trained again.

Variants: ``mean``, ``ray_placement``, ``ray_placement_depth`` (with the
optional depth loss, GT depth loaded by the dataset). Writes
``<out>/results.{json,md}`` (mean over the held-out rooms, per-room scores,
wall time per variant, the exact commands, placement statistics of the
``ray_placement`` checkpoints); checkpoints, logs and reconstructions go to
``<work>/<variant>/``.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from atlas.runtime.cli import tool_args

VARIANTS = {
    "mean": ["accumulator=mean"],
    "ray_placement": ["accumulator=ray_placement"],
    "ray_placement_depth": ["accumulator=ray_placement", "accumulator.depth_loss=true", "++data.dataset.load_depth=true"],
}
GT_SIZES = [0.08, 0.16, 0.32]  # the CPU recipe's decoded scales


def generate(data: Path, num_scenes: int, occluders: int, seed: int) -> None:
    """Occlusion-heavy rooms: the writer's layout call with ``occluders`` extra tall pieces."""
    from atlas.data.synthetic import generate_scenes

    generate_scenes(data, num_scenes, seed, gt_voxel_sizes_m=GT_SIZES, verbose=True, l_shape_prob=1.0,
                    occluders=int(occluders))


def train_command(variant: str, data: Path, out: Path, steps: int, threads: int, num_scenes: int,
                  val_scenes: int, seed: int, occluders: int = 4) -> list:
    return [
        "nice", "-n", "10", sys.executable, str(ROOT / "train.py"), "experiment=synthetic_cpu",
        f"data.dataset.root={data}", f"data.dataset.num_scenes={num_scenes}", f"data.dataset.val_scenes={val_scenes}",
        f"data.dataset.seed={seed}", f"++data.dataset.generator={{l_shape_prob: 1.0, occluders: {int(occluders)}}}", f"seed={seed}",
        f"trainer.max_steps={steps}", "++trainer.limit_val_batches=0", "trainer.enable_progress_bar=false",
        f"torch_threads={threads}", f"out_dir={out / variant / 'train'}", f"checkpoint_every_n_steps={steps}",
        *VARIANTS[variant],
    ]


def main(argv=None) -> None:
    args = tool_args(argv, {"steps": 350, "threads": 1, "parallel": True, "variants": "mean,ray_placement",
                           "num_scenes": 16, "val_scenes": 3, "occluders": 4, "seed": 0, "reuse": True,
                           "data": "data/synthetic_occluded", "out": "experiments/results/compare_accumulators",
                           "work": "outputs/compare_accumulators"},
                    __doc__)
    variants = args["variants"] if isinstance(args["variants"], (list, tuple)) else str(args["variants"]).split(",")
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        raise SystemExit(f"unknown variants {unknown}; known: {', '.join(VARIANTS)}")
    data, out, work = Path(args["data"]).resolve(), Path(args["out"]).resolve(), Path(args["work"]).resolve()
    steps, threads, seed = int(args["steps"]), int(args["threads"]), int(args["seed"])
    n, nv = int(args["num_scenes"]), int(args["val_scenes"])
    t0 = time.perf_counter()
    generate(data, n, int(args["occluders"]), seed)
    print(f"compare_accumulators: {n} scenes in {data} ({time.perf_counter() - t0:.0f} s)", flush=True)

    commands = {v: train_command(v, data, work, steps, threads, n, nv, seed, int(args["occluders"])) for v in variants}
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    walls, procs = _reusable(work, out, variants, steps) if args["reuse"] else {}, {}
    for v, cmd in commands.items():
        if v in walls:
            print(f"compare_accumulators: {v}: reusing its {steps}-step checkpoint", flush=True)
            continue
        print("compare_accumulators: " + " ".join(cmd[3:]), flush=True)
        (work / v).mkdir(parents=True, exist_ok=True)
        log = open(work / v / "train.log", "w")  # noqa: SIM115  (closed by _wait when the run ends)
        procs[v] = (subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT), log, time.perf_counter())
        if not args["parallel"]:
            _wait(v, procs, walls)
    for v in list(procs):
        _wait(v, procs, walls)

    import torch

    from atlas.inference.compare import FUSION, TRAINED, compare
    from atlas.evaluation.report import markdown_table, mean_scores
    from atlas.runtime.io import write_json_atomic, write_text_atomic

    torch.set_num_threads(max(1, threads))
    scenes = [f"synth_{i:04d}" for i in range(n - nv, n)]
    per_variant, fusion = {}, None
    for i, v in enumerate(variants):
        ckpt = work / v / "train" / "checkpoints" / "last.ckpt"
        res = compare(str(ckpt), str(data), scenes, str(work / v), untrained=False, upper_bound=i == 0,
                      log=lambda *_: None)
        per_variant[v] = res[TRAINED]
        if i == 0:
            fusion = res[FUSION]
    rows = {f"{v} ({steps} steps, {walls[v] / 60:.0f} min)" if walls[v] == walls[v] else f"{v} ({steps} steps)":
            mean_scores(per_variant[v]) for v in variants}
    rows["TSDF fusion of true depth (upper bound)"] = mean_scores(fusion)
    placement = {v: placement_stats(work / v / "train" / "checkpoints" / "last.ckpt", data, scenes)
                 for v in variants if v.startswith("ray_placement")}
    cmdline = "python experiments/compare_accumulators.py " + " ".join(f"{k}={v}" for k, v in sorted(args.items()))
    md = markdown_table(rows, caption=f"Held-out occlusion-heavy rooms {scenes[0]}..{scenes[-1]} "
                                      f"(L-shaped, {args['occluders']} extra tall occluders), 8 cm voxels, "
                                      "mean over the rooms.\n")
    if placement:
        md += ("\nLearned placement on the held-out frames (entropy / log(bins): 1 = uniform; probability within "
               "one bin of the true depth; median |E[z] - z*| / z*):\n\n")
        md += "\n".join(f"    {v}: " + ", ".join(f"{k}={x:.3f}" for k, x in st.items()) for v, st in placement.items())
        md += "\n"
    md += "\nMade by\n\n    " + cmdline + "\n\nTraining commands:\n\n" + "\n".join(
        "    " + " ".join(c[3:]) for c in commands.values()) + "\n"
    write_text_atomic(out / "results.md", md)
    write_json_atomic(out / "results.json", {"command": cmdline, "steps": steps, "threads": threads, "scenes": scenes,
                                             "wall_s": walls, "mean": rows, "per_scene": per_variant,
                                             "fusion_per_scene": fusion, "placement": placement,
                                             "train_commands": {v: c[3:] for v, c in commands.items()}})
    print(md)


def placement_stats(ckpt: Path, data: Path, scenes, num_frames: int = 20) -> dict:
    """How peaked and how right the learned placement is on held-out frames (ray_placement checkpoints).

    Per valid pixel (GT depth inside the bin range): the entropy of the bin
    distribution over ``log(num_bins)`` (1 = uniform, as ``mean``), the
    probability within one bin of the true depth (uniform: about 3 / num_bins),
    and ``|E[z] - z*| / z*``; medians / means over the scenes' frames.
    """
    import numpy as np
    import torch
    import torch.nn.functional as F

    from atlas.accumulators.ray_placement import bin_centres, depth_to_bin_position
    from atlas.data.scene import SceneFolder
    from atlas.data.scenes import load_depths, load_frames, select_frames
    from atlas.model.module import AtlasModel

    model = AtlasModel.load_from_checkpoint(str(ckpt), map_location="cpu", weights_only=True).eval()
    acc = model.accumulator
    n = acc.num_bins
    centres = bin_centres(n, acc.min_depth_m, acc.max_depth_m).float()
    ent, near, rel = [], [], []
    size = tuple(model.cfg.get("image_size") or (160, 120))
    for name in scenes:
        scene = SceneFolder(data / name)
        ids = np.asarray(scene.frame_ids)[select_frames(len(scene.frame_ids), num_frames, None)]
        frames = load_frames(scene, ids, size)
        depth = load_depths(scene, ids, frames["intrinsics"].numpy(), size)
        with torch.no_grad():
            feats, _ = model.extract_features(frames["images"], frames["intrinsics"])
            probs = torch.softmax(acc.depth_logits(feats), dim=1)  # (T, n, h, w)
        d = F.interpolate(depth[:, None], size=probs.shape[-2:], mode="nearest")[:, 0]
        valid = (d >= acc.min_depth_m) & (d <= acc.max_depth_m)
        p = probs.permute(0, 2, 3, 1)[valid]  # (V, n)
        z = d[valid]
        ent.append((-(p * p.clamp(min=1e-12).log()).sum(1) / np.log(n)).mean().item())
        t = depth_to_bin_position(z, n, acc.min_depth_m, acc.max_depth_m)
        k = torch.arange(n, dtype=torch.float32)[None]
        near.append((p * ((k - t[:, None]).abs() <= 1)).sum(1).mean().item())
        rel.append((((p * centres[None]).sum(1) - z).abs() / z).median().item())
    return {"entropy_over_uniform": float(np.mean(ent)), "mass_within_1_bin": float(np.mean(near)),
            "uniform_mass_within_1_bin": 3.0 / n, "expected_depth_abs_rel_median": float(np.mean(rel))}


def _reusable(work: Path, out: Path, variants, steps: int) -> dict:
    """``{variant: training wall seconds}`` of the variants already trained for ``steps`` steps under ``work``."""
    import json

    import torch

    prev = {}
    if (out / "results.json").is_file():
        prev = json.loads((out / "results.json").read_text()).get("wall_s", {})
    done = {}
    for v in variants:
        ckpt = work / v / "train" / "checkpoints" / "last.ckpt"
        if not ckpt.is_file():
            continue
        meta = torch.load(ckpt, map_location="cpu", weights_only=False)
        if int(meta.get("global_step", -1)) == steps:
            wall = work / v / "train_wall_s.txt"
            done[v] = float(wall.read_text()) if wall.is_file() else float(prev.get(v, float("nan")))
    return done


def _wait(v, procs, walls) -> None:
    if v not in procs:
        return
    p, log, start = procs.pop(v)
    rc = p.wait()
    log.close()
    walls[v] = time.perf_counter() - start
    if rc != 0:
        raise SystemExit(f"training {v} failed (exit {rc}); see its train.log")
    from atlas.runtime.io import write_text_atomic

    write_text_atomic(Path(log.name).parent / "train_wall_s.txt", f"{walls[v]:.1f}\n")
    print(f"compare_accumulators: {v} trained in {walls[v] / 60:.1f} min", flush=True)


if __name__ == "__main__":
    main()
