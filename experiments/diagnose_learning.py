"""Checks that separate "the pipeline is broken" from "the model has not learned yet".

    python experiments/diagnose_learning.py [data=data/synthetic] [scenes=[synth_0003,synth_0010,synth_0020]] [overfit_steps=150]

1. Alignment: back-projects each sample's *colours* (4x4-pooled images, the
   feature-map geometry of a stride-4 backbone) with the variance accumulator
   and compares the per-voxel colour variance on ground-truth surface voxels
   (|tsdf| < 0.34) with free-space voxels (tsdf = -1), on random training
   crops. If the features and the ground truth are aligned, surfaces are seen
   consistently by all cameras and their variance is much lower (ratio >> 1).
2. Prior: with ``ckpt=PATH``, the TSDF L1 (observed voxels, training crops)
   of that model next to the "seen-region prior" that needs no geometry at all
   (-1 where at least one camera sees the voxel, +1 elsewhere); and its L1 on
   the held-out rooms' validation crops with batchnorm's running statistics
   (as validation and reconstruction use them) and with each crop's own.
3. Capacity: trains the CPU recipe on ONE training sample and reports the
   TSDF L1 on its observed voxels; a working pipeline drives it towards 0.
4. Signal strength: how well the colour variance alone separates surface
   voxels from free space, voxel by voxel, on random training crops of
   several rooms: the AUC (probability that a random free-space voxel has a
   higher variance than a random surface voxel; 0.5 = no signal, 1 = perfect)
   over every voxel some frame sees, and over voxels seen by >= 4 frames, at
   the recipe's frame count and at the paper's 50.
5. The 3D side on its own: the recipe's 3D CNN and TSDF head, trained on
   random training crops of every training room with the GT TSDF plus noise
   (sigma 0.3) as the input volume instead of back-projected features. If
   this learns in a few hundred steps while the full model does not, what
   is missing is in the features, not in the decoder, heads or losses.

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

from atlas.runtime.cli import tool_args  # noqa: E402


def main(argv=None) -> None:
    args = tool_args(argv, {"data": "data/synthetic", "scenes": ["synth_0003", "synth_0010", "synth_0020"],
                           "crops": 3, "overfit_steps": 150, "seed": 0, "ckpt": None,
                           "auc_scenes": 8, "gt_input_steps": 150}, __doc__)
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from atlas.accumulators.ray_cue import RayCueAccumulator
    from atlas.data.scenes import SceneDataset, collate_samples
    from atlas.geometry.projection import scale_intrinsics
    from atlas.model.module import AtlasModel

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
            acc = RayCueAccumulator(mean=True, variance=True, ray=False)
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
        # the held-out rooms' validation crops, with batchnorm's running statistics (as validation and
        # reconstruction use them) and with each crop's own batch statistics
        val_scenes = [n for n in SceneDataset.list_scenes(Path(args["data"])) if n not in _training_scenes(args["data"], cfg)]
        if val_scenes:
            vds = SceneDataset(args["data"], scenes=val_scenes, split="val", num_frames=int(cfg.num_frames),
                               image_size=list(cfg.image_size), voxel_size_m=vs, grid_dims=list(cfg.grid_dims),
                               gt_voxel_sizes_m=trained.gt_voxel_sizes_m)
            l1 = {"running": [], "batch": []}
            for stats in l1:
                trained.eval()
                if stats == "batch":
                    for mod in trained.modules():
                        if isinstance(mod, torch.nn.modules.batchnorm._BatchNorm):
                            mod.train()
                            mod.momentum = 0.0  # use the crop's statistics, leave the stored ones unchanged
                for i in range(len(val_scenes)):
                    b = collate_samples([vds[i]])
                    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
                        outputs, _ = trained(b)
                    gt = b[key]
                    l1[stats].append((outputs[key].float() - gt).abs()[gt < 1].mean().item())
            print(f"2. TSDF L1 on the {len(val_scenes)} held-out rooms' validation crops: model "
                  f"{np.mean(l1['running']):.3f} (batchnorm running statistics), {np.mean(l1['batch']):.3f} "
                  "(each crop's own statistics)")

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

    # 4. per-voxel signal of the colour variance
    train_scenes = _training_scenes(args["data"], cfg)
    auc_scenes = train_scenes[:: max(1, len(train_scenes) // int(args["auc_scenes"]))][: int(args["auc_scenes"])]
    for frames in sorted({int(cfg.num_frames), 50}):
        aucs = {1: [], 4: []}
        for i, scene in enumerate(auc_scenes):
            ds = SceneDataset(args["data"], scenes=[scene], split="train", num_frames=frames,
                              image_size=list(cfg.image_size), voxel_size_m=vs, grid_dims=list(cfg.grid_dims),
                              gt_voxel_sizes_m=[vs])
            torch.manual_seed(int(args["seed"]) + i)
            s = ds[0]
            acc = RayCueAccumulator(mean=True, variance=True, ray=False)
            acc.reset(s["grid"])
            with torch.no_grad():
                acc.add(F.avg_pool2d(s["images"], 4), scale_intrinsics(s["intrinsics"], 0.25, 0.25), s["cam_to_world"])
            vol, weight = acc.result()
            var, gt = vol[3:].sum(0), s[key][0]
            for min_views in aucs:
                seen = weight[0] >= min_views
                surface, free = var[(gt.abs() < 0.34) & seen], var[(gt <= -0.99) & seen]
                if surface.numel() > 10 and free.numel() > 10:
                    aucs[min_views].append(_auc(free, surface))
        print(f"4. colour-variance AUC (free space above surface), {frames} frames, {len(auc_scenes)} training crops: "
              f"voxels seen by >= 1 frame {np.mean(aucs[1]):.3f}, by >= 4 frames {np.mean(aucs[4]):.3f}")

    # 5. the 3D CNN + heads alone, from a noisy GT input
    torch.manual_seed(int(args["seed"]))
    model = AtlasModel(OmegaConf.to_container(cfg, resolve=True)).train()
    ds = SceneDataset(args["data"], scenes=train_scenes, split="train", num_frames=2, image_size=list(cfg.image_size),
                      voxel_size_m=vs, grid_dims=list(cfg.grid_dims), gt_voxel_sizes_m=model.gt_voxel_sizes_m,
                      samples_per_epoch=10**6)
    opt = torch.optim.Adam(list(model.decoder.parameters()) + list(model.heads.parameters()), lr=float(cfg.optim.lr))
    in_channels = int(model.accumulator.out_channels(model.backbone.out_channels))
    gen = torch.Generator().manual_seed(int(args["seed"]))
    window, t0 = [], time.perf_counter()
    steps = int(args["gt_input_steps"])
    for step in range(steps):
        b = collate_samples([ds[step]])
        gt = b[key]
        volume = (gt + 0.3 * torch.randn(gt.shape, generator=gen)).expand(-1, in_channels, -1, -1, -1)
        opt.zero_grad(set_to_none=True)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            prior = volume[:, -2:] if model.accumulator.provides_prior else None  # a prior-reading head gets the noisy GT too
            outputs, context = model.decode(volume.contiguous(), list(b["grids"]), prior=prior)
            loss = torch.stack([v.float() for v in model.losses(outputs, b, context).values()]).sum()
        loss.backward()
        opt.step()
        window.append((outputs[key].detach().float() - gt).abs()[gt < 1].mean().item())
        if (step + 1) % 50 == 0 or step + 1 == steps:
            print(f"5. 3D CNN from noisy GT, step {step + 1}: TSDF L1 of the last {len(window)} crops "
                  f"{np.mean(window):.3f} ({time.perf_counter() - t0:.0f} s)")
            window = []


def _training_scenes(data: str, cfg) -> list:
    """The synthetic rooms the recipe trains on (all but the last ``val_scenes``)."""
    from atlas.data.scenes import SceneDataset

    names = SceneDataset.list_scenes(Path(data))
    n_val = int(cfg.data.dataset.get("val_scenes", 0) or 0)
    return names[: len(names) - n_val] if n_val < len(names) else names


def _auc(higher: torch.Tensor, lower: torch.Tensor) -> float:
    """P(a random element of ``higher`` > a random element of ``lower``), ties counted half (Mann-Whitney)."""
    values = torch.cat([higher.flatten(), lower.flatten()]).double()
    ranks = torch.empty_like(values)
    order = values.argsort()
    ranks[order] = torch.arange(1, len(values) + 1, dtype=torch.float64)
    # average the ranks of ties
    uniq, inverse = torch.unique(values, return_inverse=True)
    sums = torch.zeros(len(uniq), dtype=torch.float64).index_add_(0, inverse, ranks)
    counts = torch.zeros(len(uniq), dtype=torch.float64).index_add_(0, inverse, torch.ones_like(ranks))
    ranks = (sums / counts)[inverse]
    n1, n2 = higher.numel(), lower.numel()
    return float((ranks[:n1].sum() - n1 * (n1 + 1) / 2) / (n1 * n2))


if __name__ == "__main__":
    main()
