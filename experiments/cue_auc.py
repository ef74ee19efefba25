"""How well the per-voxel colour variance separates free space from surfaces, by image size, frames and supersampling.

    python experiments/cue_auc.py [data=data/synthetic] [scenes=8] [frames=[20]] [sizes=[[160,120],[320,240]]]
        [supersample=[1,2,4]] [min_views=4] [out=experiments/results]

For ``scenes`` training rooms (every 7th of the first 56), one seeded training crop each (the CPU
recipe's 64x64x32 grid of 8 cm): the normalised full-resolution image is back-projected with the
``mean`` accumulator's variance option on the grid ``f`` times finer (``supersample=f``). Per voxel
the variance (summed over RGB) of its ``f**3`` sub-voxels is reduced by ``min`` (the best-placed
sub-voxel) and by ``mean``. Reported: the AUC (Mann-Whitney: the probability that a free-space voxel,
GT tsdf <= -0.99, has a higher variance than a surface voxel, |tsdf| < 0.34) over voxels whose every
sub-voxel is seen by at least ``min_views`` frames. Writes ``<out>/cue_auc.{json,md}``.
"""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "experiments"))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from atlas.accumulators.ray_cue import RayCueAccumulator  # noqa: E402
from atlas.runtime.cli import tool_args  # noqa: E402
from atlas.data.scenes import SceneDataset  # noqa: E402
from atlas.runtime.io import write_json_atomic, write_text_atomic  # noqa: E402
from diagnose_learning import _auc  # noqa: E402


def _finer(grid, factor: int):
    """The grid ``factor`` times finer over the same voxels (``factor**3`` sub-voxels each, centred in them)."""
    from atlas.geometry.grid import VoxelGrid

    v = grid.voxel_size_m
    origin = tuple(float(o) - v / 2 + v / (2 * factor) for o in grid.origin_m)
    return VoxelGrid(origin, v / factor, tuple(int(d) * factor for d in grid.dims))


def main(argv=None) -> None:
    args = tool_args(argv, {"data": "data/synthetic", "scenes": 8, "frames": [20], "sizes": [[160, 120], [320, 240]],
                           "supersample": [1, 2, 4], "min_views": 4, "out": "experiments/results"}, __doc__)
    vs = 0.08
    names = [f"synth_{k:04d}" for k in range(0, 56, 7)][: int(args["scenes"])]
    rows = []
    for frames in args["frames"]:
        for size in args["sizes"]:
            res = {}
            for i, scene in enumerate(names):
                ds = SceneDataset(args["data"], scenes=[scene], split="train", num_frames=int(frames), image_size=size,
                                  voxel_size_m=vs, grid_dims=[64, 64, 32], gt_voxel_sizes_m=[vs])
                torch.manual_seed(i)
                s = ds[0]
                gt = s["tsdf_08"][0]
                X, Y, Z = s["grid"].dims
                mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
                std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
                images = (s["images"] - mean) / std
                for f in args["supersample"]:
                    acc = RayCueAccumulator(mean=True, variance=True, ray=False)
                    acc.reset(_finer(s["grid"], int(f)))
                    with torch.no_grad():
                        acc.add(images, s["intrinsics"], s["cam_to_world"])
                    vol, w = acc.result()
                    var = vol[3:].sum(0).reshape(X, f, Y, f, Z, f).permute(0, 2, 4, 1, 3, 5).reshape(X, Y, Z, -1)
                    ww = w[0].reshape(X, f, Y, f, Z, f).permute(0, 2, 4, 1, 3, 5).reshape(X, Y, Z, -1)
                    seen = ww.min(-1).values >= int(args["min_views"])
                    for agg in ("min", "mean"):
                        a = var.min(-1).values if agg == "min" else var.mean(-1)
                        surface, free = a[(gt.abs() < 0.34) & seen], a[(gt <= -0.99) & seen]
                        if surface.numel() > 10 and free.numel() > 10:
                            res.setdefault((int(f), agg), []).append(_auc(free, surface))
            for (f, agg), v in sorted(res.items()):
                rows.append({"frames": int(frames), "image": f"{size[0]}x{size[1]}", "supersample": f, "reduce": agg,
                             "auc": float(np.mean(v)), "crops": len(v)})
                print(rows[-1], flush=True)
    out = Path(args["out"])
    write_json_atomic(out / "cue_auc.json", {"rows": rows, "args": {k: v for k, v in args.items()}})
    lines = ["| frames | image | supersample | reduce | AUC | crops |", "|---|---|---|---|---|---|"]
    lines += [f"| {r['frames']} | {r['image']} | {r['supersample']} | {r['reduce']} | {r['auc']:.3f} | {r['crops']} |"
              for r in rows]
    write_text_atomic(out / "cue_auc.md", "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
