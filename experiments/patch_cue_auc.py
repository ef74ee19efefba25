"""Does comparing small image patches, not single pixels, sharpen the per-voxel photo-consistency cue?

    python experiments/patch_cue_auc.py [data=data/synthetic] [scenes=8] [frames=20] [min_views=4]
        [kinds=[colour,patch3,ncc3,ncc5,grad]] [out=experiments/results]

The protocol of ``experiments/cue_auc.py`` (one seeded training crop of 64x64x32 voxels of 8 cm per
room, every 7th of the first 56 rooms, 20 frames of 160x120), with other per-pixel features
back-projected by the ``mean`` accumulator's variance option; the cue is the per-voxel variance
summed over the channels. Feature kinds, on the normalised image:

* ``colour``: the 3 channels (the recipe's ``backbone=colour``);
* ``patchK``: the K x K neighbourhood of each pixel stacked as channels (3 K^2; edge-replicated);
* ``nccK``: the same patch with its mean removed per colour channel and scaled to unit norm (plus a
  small constant against flat patches), so that the variance over views is the patch-wise
  normalised cross-correlation cost of plane-sweep stereo;
* ``grad``: the colour with its horizontal and vertical differences (9 channels).

Reported: the AUC that a free-space voxel (GT tsdf <= -0.99) has a higher cue than a surface voxel
(|tsdf| < 0.34), over voxels seen by at least ``min_views`` frames, mean over the crops. Writes
``<out>/patch_cue_auc.{json,md}``.
"""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "experiments"))

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402

from atlas.accumulators.ray_cue import RayCueAccumulator  # noqa: E402
from atlas.backbones.light import Colour  # noqa: E402
from atlas.runtime.cli import tool_args  # noqa: E402
from atlas.data.scenes import SceneDataset  # noqa: E402
from atlas.runtime.io import write_json_atomic, write_text_atomic  # noqa: E402
from diagnose_learning import _auc  # noqa: E402


def pixel_features(img: torch.Tensor, kind: str) -> torch.Tensor:
    """``img (T, 3, H, W)`` normalised colour -> ``(T, C, H, W)`` features of ``kind`` (see the module doc)."""
    T, _, H, W = img.shape
    if kind == "colour":
        return img
    if kind == "grad":
        gx = F.pad(img[..., :, 1:] - img[..., :, :-1], (0, 1, 0, 0))
        gy = F.pad(img[..., 1:, :] - img[..., :-1, :], (0, 0, 0, 1))
        return torch.cat([img, gx, gy], 1)
    if kind[:-1] in ("patch", "ncc"):
        k = int(kind[-1])
        p = F.unfold(F.pad(img, (k // 2,) * 4, mode="replicate"), k).view(T, 3, k * k, H, W)
        if kind.startswith("ncc"):
            p = p - p.mean(2, keepdim=True)
            p = p / (p.square().sum((1, 2), keepdim=True).sqrt() + 0.05 * k)
        return p.reshape(T, 3 * k * k, H, W)
    raise ValueError(f"unknown feature kind {kind!r}")


def main(argv=None) -> None:
    args = tool_args(argv, {"data": "data/synthetic", "scenes": 8, "frames": 20, "min_views": 4,
                           "kinds": ["colour", "patch3", "ncc3", "ncc5", "grad"], "out": "experiments/results"}, __doc__)
    vs = 0.08
    names = [f"synth_{k:04d}" for k in range(0, 56, 7)][: int(args["scenes"])]
    colour = Colour()  # the recipe's 2D features: the normalised image at full resolution
    res = {k: [] for k in args["kinds"]}
    for i, scene in enumerate(names):
        ds = SceneDataset(args["data"], scenes=[scene], split="train", num_frames=int(args["frames"]),
                          image_size=[160, 120], voxel_size_m=vs, grid_dims=[64, 64, 32], gt_voxel_sizes_m=[vs])
        torch.manual_seed(i)
        s = ds[0]
        gt = s["tsdf_08"][0]
        with torch.no_grad():
            img = colour(s["images"])
        for kind in args["kinds"]:
            f = pixel_features(img, kind)
            C = f.shape[1]
            acc = RayCueAccumulator(mean=True, variance=True, ray=False)
            acc.reset(s["grid"])
            with torch.no_grad():
                acc.add(f, s["intrinsics"], s["cam_to_world"])
            vol, w = acc.result()
            cue, seen = vol[C:].sum(0), w[0] >= int(args["min_views"])
            surface, free = cue[(gt.abs() < 0.34) & seen], cue[(gt <= -0.99) & seen]
            if surface.numel() > 10 and free.numel() > 10:
                res[kind].append(_auc(free, surface))
        print(scene, {k: round(float(np.mean(v)), 3) for k, v in res.items() if v}, flush=True)
    rows = [{"kind": k, "channels": int(pixel_features(torch.zeros(1, 3, 8, 8), k).shape[1]),
             "auc": float(np.mean(v)), "crops": len(v)} for k, v in res.items() if v]
    out = Path(args["out"])
    write_json_atomic(out / "patch_cue_auc.json", {"rows": rows, "args": dict(args)})
    lines = ["| features | channels | AUC (free above surface) | crops |", "|---|---|---|---|"]
    lines += [f"| {r['kind']} | {r['channels']} | {r['auc']:.3f} | {r['crops']} |" for r in rows]
    write_text_atomic(out / "patch_cue_auc.md", "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
