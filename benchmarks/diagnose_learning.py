"""Checks that separate "the pipeline is broken" from "the model has not learned yet".

    python benchmarks/diagnose_learning.py [data=data/synthetic] [scenes=[synth_0003,synth_0010,synth_0020]] [overfit_steps=150]

1. Alignment: back-projects each sample's *colours* (4x4-pooled images, the
   feature-map geometry of a stride-4 backbone) with the variance accumulator
   and compares the per-voxel colour variance on ground-truth surface voxels
   (|tsdf| < 0.34) with free-space voxels (tsdf = -1), on random training
   crops. If the features and the ground truth are aligned, surfaces are seen
   consistently by all cameras and their variance is much lower (ratio >> 1).
2. Prior: with ``ckpt=PATH``, the TSDF L1 (observed voxels, training crops)
   of that model next to the "seen-region prior" that needs no geometry at all
   (-1 where at least one camera sees the voxel, +1 elsewhere).
3. Capacity: trains the CPU recipe on ONE training sample and reports the
   TSDF L1 on its observed voxels; a working pipeline drives it towards 0.

Needs the synthetic rooms (``make demo`` or ``python -m atlas.data.synthetic``).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402

from atlas.cli import parse_kv  # noqa: E402


def main(argv=None) -> None:
    args = parse_kv(argv, {"data": "data/synthetic", "scenes": ["synth_0003", "synth_0010", "synth_0020"],
                           "crops": 3, "overfit_steps": 150, "seed": 0, "ckpt": None}, __doc__)
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from atlas.accumulators.mean import MeanAccumulator
    from atlas.data.scenes import SceneDataset, collate_samples
    from atlas.geometry.projection import scale_intrinsics
    from atlas.model import AtlasModel

    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("train", overrides=["out_dir=/tmp/atlas_diagnose"])
    torch.manual_seed(int(args["seed"]))
    np.random.seed(int(args["seed"]))
    model = AtlasModel(OmegaConf.to_container(cfg, resolve=True))
    vs = float(cfg.voxel_size_m)

    def dataset(scene):
        return SceneDataset(args["data"], scenes=[scene], split="train", num_frames=int(cfg.num_frames),
                            image_size=list(cfg.image_size), voxel_size_m=vs, grid_dims=list(cfg.grid_dims),
                            gt_voxel_sizes_m=model.gt_voxel_sizes_m)

    key = f"tsdf_{int(round(vs * 100)):02d}"
    ratios = []
    for scene in args["scenes"]:
        ds = dataset(scene)
        for _ in range(int(args["crops"])):
            s = ds[0]
            feats = F.avg_pool2d(s["images"], 4)
            acc = MeanAccumulator(with_variance=True)
            acc.reset(s["grid"])
            with torch.no_grad():
                acc.add(feats, scale_intrinsics(s["intrinsics"], 0.25, 0.25), s["cam_to_world"])
            vol, weight = acc.result()
            var, gt, seen = vol[3:].sum(0), s[key][0], weight[0] >= 3
            surface, free = var[(gt.abs() < 0.34) & seen], var[(gt <= -0.99) & seen]
            if len(surface) and len(free):
                ratios.append(float(free.mean() / surface.mean()))
    print(f"1. colour variance, free space / surface, on {len(ratios)} training crops: "
          f"median {np.median(ratios):.2f}, range {min(ratios):.2f}-{max(ratios):.2f}")

    if args["ckpt"]:
        trained = AtlasModel.load_from_checkpoint(args["ckpt"], map_location="cpu", weights_only=True).eval()
        model_l1, prior_l1 = [], []
        for scene in args["scenes"]:
            ds = dataset(scene)
            for _ in range(int(args["crops"])):
                b = collate_samples([ds[0]])
                with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
                    outputs, context = trained(b)
                gt, seen = b[key], context["weight"] > 0
                observed = gt < 1
                prior = torch.where(seen, -torch.ones_like(gt), torch.ones_like(gt))
                model_l1.append((outputs[key].float() - gt).abs()[observed].mean().item())
                prior_l1.append((prior - gt).abs()[observed].mean().item())
        print(f"2. TSDF L1 on {len(model_l1)} training crops: model {np.mean(model_l1):.3f}, "
              f"seen-region prior {np.mean(prior_l1):.3f}")

    batch = collate_samples([dataset(args["scenes"][0])[0]])
    opt = torch.optim.Adam(model.parameters(), lr=float(cfg.optim.lr))
    model.train()
    t0 = time.perf_counter()
    for step in range(int(args["overfit_steps"]) + 1):
        opt.zero_grad(set_to_none=True)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            outputs, context = model(batch)
            loss = torch.stack([v.float() for v in model.losses(outputs, batch, context).values()]).sum()
        if step % 50 == 0:
            gt = batch[key]
            l1 = (outputs[key].detach() - gt).abs()[gt < 1].mean().item()
            print(f"3. one-sample fit, step {step}: loss {loss.item():.3f}, TSDF L1 {l1:.3f} ({time.perf_counter() - t0:.0f} s)")
        if step < int(args["overfit_steps"]):
            loss.backward()
            opt.step()


if __name__ == "__main__":
    main()
