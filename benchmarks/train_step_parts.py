"""Where one training step's time goes, part by part, for the CPU recipe and its variants.

    python benchmarks/train_step_parts.py [variants=[recipe,img320_var,frames50,light_fpn,plain_layout]] [reps=8]
        [threads=2] [out=benchmarks/results]

One generated room, the recipe's real sample, bf16 autocast as in training. The step is run in
stages cut at the part boundaries (each stage's input detached, its gradient handed back by
hand), which computes the same forward and backward as the whole step and times each part:

data (one sample from the dataset), 2D CNN forward / backward, back-projection forward /
backward (the autograd path; nothing to do when the 2D features have no weights; the forward
includes the accumulator's ``result()``, so with ``accumulator=ray_cue`` the per-ray march too), 3D CNN
forward / backward, heads + loss forward / backward, optimiser (Adam). Median over ``reps``
steps after one warm-up. Variants: any of ``trees.RECIPE_VARIANTS`` (the overrides of
``experiment=synthetic_cpu``). Writes ``train_step_parts.json`` and ``train_step_parts.md``.
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path
from typing import Dict, List

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from atlas.runtime.cli import tool_args  # noqa: E402
from benchmarks.common import scratch_dir  # noqa: E402
from benchmarks.trees import variant_overrides  # noqa: E402
from atlas.runtime.io import write_json_atomic, write_text_atomic  # noqa: E402

PARTS = ["data", "2d_fwd", "backproject_fwd", "3d_fwd", "heads_loss_fwd", "heads_loss_bwd", "3d_bwd",
         "backproject_bwd", "2d_bwd", "optimiser"]


def _staged_step(model, batch, opt) -> Dict[str, float]:
    """One training step in stages; returns seconds per part (without ``data``)."""
    t: Dict[str, float] = {}

    def clock(name, fn):
        s = time.perf_counter()
        r = fn()
        t[name] = t.get(name, 0.0) + time.perf_counter() - s
        return r

    opt.zero_grad(set_to_none=True)
    grid = batch["grids"][0]
    images, K, poses = batch["images"][0], batch["intrinsics"][0], batch["cam_to_world"][0]
    with torch.autocast("cpu", dtype=torch.bfloat16):
        feats, Kf = clock("2d_fwd", lambda: model.extract_features(images, K))
        feats_in = feats.detach().requires_grad_(feats.requires_grad)

        def bp():
            model.accumulator.reset(grid, device=images.device)
            model.accumulator.add(feats_in, Kf, poses)
            return model.accumulator.result()
        result = clock("backproject_fwd", bp)
        vol, w = result.features, result.weight
        vol_in = vol[None].detach().requires_grad_(feats.requires_grad)
        prior = None if result.prior is None else result.prior[None].detach()
        decoded = clock("3d_fwd", lambda: model.decoder(vol_in))
        dec_in = [d.detach().requires_grad_(True) for d in decoded]

        def heads():
            context = model.head_context(vol_in, [grid], w[None], prior)  # the model's own (pyramids, observed, prior)
            outputs = {}
            for head in model.heads.values():
                outputs.update(head(dec_in, context))
            losses = model.losses(outputs, batch, context)
            return torch.stack([v.float() for v in losses.values()]).sum()
        loss = clock("heads_loss_fwd", heads)
    clock("heads_loss_bwd", lambda: loss.backward())
    clock("3d_bwd", lambda: torch.autograd.backward(decoded, [d.grad for d in dec_in]))
    if feats.requires_grad:
        clock("backproject_bwd", lambda: vol.backward(vol_in.grad[0]))
        clock("2d_bwd", lambda: feats.backward(feats_in.grad))
    else:
        t["backproject_bwd"] = 0.0
        t["2d_bwd"] = 0.0
    clock("optimiser", lambda: opt.step())
    return t


def main(argv=None) -> None:
    args = tool_args(argv, {"variants": ["recipe", "img320_var", "frames50", "light_fpn", "plain_layout"], "reps": 8,
                            "threads": 2, "out": "benchmarks/results"}, __doc__)
    variants = variant_overrides(args["variants"])
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from atlas.data.scenes import collate_samples
    from atlas.data.synthetic import generate_scenes
    from atlas.model.module import AtlasModel
    from atlas.training.run import build_datamodule

    torch.set_num_threads(int(args["threads"]))
    tmp = scratch_dir("atlas_parts_")
    report: Dict[str, Dict] = {}
    generated = False
    for name, overrides in variants.items():
        with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
            cfg = compose("train", overrides=["experiment=synthetic_cpu", f"paths.data_dir={tmp}",
                                              "data.dataset.num_scenes=2", "data.dataset.val_scenes=1",
                                              f"out_dir={tmp}"] + overrides)
        torch.manual_seed(0)
        model = AtlasModel(OmegaConf.to_container(cfg, resolve=True))
        if not generated:
            generate_scenes(tmp / "synthetic", 2, seed=int(cfg.data.dataset.seed), gt_voxel_sizes_m=model.gt_voxel_sizes_m)
            generated = True
        dm = build_datamodule(cfg, model)
        dm.setup()
        model.train()
        opt = torch.optim.Adam(model.parameters(), lr=1e-3)
        per: Dict[str, List[float]] = {p: [] for p in PARTS}
        for rep in range(int(args["reps"]) + 1):
            s = time.perf_counter()
            batch = collate_samples([dm.train_set[rep % len(dm.train_set)]])
            load = time.perf_counter() - s
            t = _staged_step(model, batch, opt)
            if rep == 0:
                continue  # warm-up
            per["data"].append(load)
            for p, v in t.items():
                per[p].append(v)
        med = {p: statistics.median(v) for p, v in per.items()}
        med["total"] = sum(med.values())
        report[name] = med
        print(name, {k: round(v, 4) for k, v in med.items()}, flush=True)
    out = ROOT / args["out"]
    write_json_atomic(out / "train_step_parts.json", {"threads": int(args["threads"]), "reps": int(args["reps"]),
                                                      "seconds": report, "torch": torch.__version__})
    md = [f"One training step by part, seconds (median of {args['reps']} steps, {args['threads']} threads, bf16; "
          "`experiment=synthetic_cpu` plus each variant's overrides):", "",
          "| part | " + " | ".join(report) + " |", "|---|" + "---|" * len(report)]
    for p in PARTS + ["total"]:
        md.append(f"| {p} | " + " | ".join(f"{report[v][p]:.3f}" for v in report) + " |")
    write_text_atomic(out / "train_step_parts.md", "\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    main()
