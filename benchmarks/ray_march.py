"""The ray march of ``accumulator=ray_cue``: the compiled kernel against the PyTorch path, on the recipe's samples.

    python benchmarks/ray_march.py [samples=20] [steps=20] [threads=2] [data=null] [out=benchmarks/results]

On ``experiment=synthetic_cpu`` training samples (from ``data``, else two rooms generated in a temporary folder):

1. **Time**: :func:`atlas.geometry.ray_cost.ray_argmin_depth` and the fusion of its depths
   (:func:`atlas.geometry.fusion.fuse_depth_tsdf`) per sample, each path (median over the samples); the
   fused volumes of the two fusion paths must be equal. Also the fusion at the size GT preparation runs:
   150 frames of 320x240 (flat depth 2.5 m, cameras turning inside a room) into 100 x 100 x 40 voxels of 4 cm.
2. **Agreement**: rays given a depth by one path only; the largest depth difference of the rays both give
   one, and how many differ by more than 1 mm (an argmin that flips between two near-equal minima).
3. **Training drift**: ``steps`` seeded Adam steps of the recipe, fp32 and bf16; the largest relative
   difference of the losses between two runs. The pairs: native vs PyTorch march; for scale, the PyTorch
   path at 1 vs 2 threads and with 1e-5 m of noise on its depths; and the recipe's ``decoder.channels_last=true``
   against ``false``.

Writes ``ray_march.json`` and ``ray_march.md`` to ``out``.
"""

from __future__ import annotations

import functools
import statistics
import sys
import time
from pathlib import Path
from typing import Dict, List

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from atlas.runtime.cli import tool_args  # noqa: E402
from benchmarks.common import scratch_dir  # noqa: E402
from atlas.runtime.io import write_json_atomic, write_text_atomic  # noqa: E402


#: overrides of the dataset (two generated rooms when no ``data`` is given)
DATA_OVERRIDES: List[str] = []


def _recipe(data_root: Path, extra=()):
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from atlas.model.module import AtlasModel
    from atlas.training.run import build_datamodule

    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("train", overrides=["experiment=synthetic_cpu", f"paths.data_dir={data_root}",
                                          f"out_dir={scratch_dir('atlas_march_')}", *DATA_OVERRIDES, *extra])
    torch.manual_seed(0)
    model = AtlasModel(OmegaConf.to_container(cfg, resolve=True))
    dm = build_datamodule(cfg, model)
    dm.setup()
    return model, dm


def _losses(data_root: Path, steps: int, bf16: bool, march, extra=(), threads: int = 2) -> np.ndarray:
    import atlas.geometry.ray_cost as rc
    from atlas.data.scenes import collate_samples
    from atlas.plugins.testing import train_losses

    before, original = torch.get_num_threads(), rc.ray_argmin_depth
    torch.set_num_threads(threads)
    rc.ray_argmin_depth = march
    try:
        model, dm = _recipe(data_root, extra)
        model.train()
        opt = torch.optim.Adam(model.parameters(), lr=1e-3)
        return np.array(train_losses(model, lambda i: collate_samples([dm.train_set[i % len(dm.train_set)]]), opt,
                                     steps, bf16=bf16))
    finally:
        rc.ray_argmin_depth = original
        torch.set_num_threads(before)


def _fusion_150_frames() -> Dict[str, float]:
    """Seconds of :func:`fuse_depth_tsdf` on 150 frames of 320x240 into 100 x 100 x 40 voxels, each path (best of 2)."""
    from atlas.geometry.fusion import fuse_depth_tsdf
    from atlas.geometry.grid import VoxelGrid

    H, W = 240, 320
    K = torch.tensor([[288.0, 0, 159.5], [0, 288.0, 119.5], [0, 0, 1]], dtype=torch.float64).expand(150, 3, 3)
    poses = []
    for i in range(150):  # at (2, 2, 1.5) m, turning, looking slightly down (OpenCV axes: x right, y down, z forward)
        yaw = 2 * np.pi * i / 150
        fwd = np.array([np.cos(yaw), np.sin(yaw), -0.3])
        fwd /= np.linalg.norm(fwd)
        right = np.cross(fwd, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        P = np.eye(4)
        P[:3, 0], P[:3, 1], P[:3, 2], P[:3, 3] = right, np.cross(fwd, right), fwd, [2.0, 2.0, 1.5]
        poses.append(P)
    P = torch.tensor(np.stack(poses))
    D = torch.full((150, H, W), 2.5)
    grid = VoxelGrid((0.02, 0.02, 0.02), 0.04, (100, 100, 40))
    out = {}
    for name, use in (("fusion_150_frames_pytorch", False), ("fusion_150_frames_native", True)):
        best = float("inf")
        for _ in range(2):
            s = time.perf_counter()
            fuse_depth_tsdf(D, K, P, grid, use_native=use)
            best = min(best, time.perf_counter() - s)
        out[name] = best
    return out


def main(argv=None) -> None:
    args = tool_args(argv, {"samples": 20, "steps": 20, "threads": 2, "data": None, "out": "benchmarks/results"},
                     __doc__)
    import atlas.geometry.ray_cost as rc
    from atlas.data.scenes import collate_samples
    from atlas.data.synthetic import generate_scenes
    from atlas.geometry import native

    if native.kernel() is None:
        raise SystemExit("ray_march: the compiled kernel is not available (no C compiler, or ATLAS_NATIVE=0)")
    torch.set_num_threads(int(args["threads"]))
    if args["data"]:
        data_root = Path(args["data"]).resolve()
    else:
        data_root = scratch_dir("atlas_march_data_")
        DATA_OVERRIDES[:] = ["data.dataset.num_scenes=2", "data.dataset.val_scenes=1"]
        model, _ = _recipe(data_root)  # for the ground-truth sizes; the dataset is made below
        generate_scenes(data_root / "synthetic", 2, seed=0, gt_voxel_sizes_m=model.gt_voxel_sizes_m)

    # 1 + 2: time and agreement on the recipe's samples (the accumulator's own call, captured)
    original = rc.ray_argmin_depth
    calls: List[tuple] = []

    def capture(*a, **k):
        calls.append((a, k))
        return original(*a, **k)

    model, dm = _recipe(data_root)
    rc.ray_argmin_depth = capture
    try:
        with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
            for i in range(int(args["samples"])):
                model(collate_samples([dm.train_set[i % len(dm.train_set)]]))
    finally:
        rc.ray_argmin_depth = original
    from atlas.geometry.fusion import fuse_depth_tsdf

    seconds: Dict[str, List[float]] = {"pytorch": [], "native": [], "fusion_pytorch": [], "fusion_native": []}
    fusion_equal = True
    rays = only_one = flips = 0
    max_diff = 0.0
    for a, k in calls:
        got = {}
        for name, use in (("pytorch", False), ("native", True)):
            original(*a, **k, use_native=use)  # warm
            s = time.perf_counter()
            got[name] = original(*a, **k, use_native=use)
            seconds[name].append(time.perf_counter() - s)
        d1, d2 = got["pytorch"][0], got["native"][0]
        fused = {}
        for name, use in (("fusion_pytorch", False), ("fusion_native", True)):
            fuse_depth_tsdf(d1, a[3], a[4], a[2], use_native=use)  # warm
            s = time.perf_counter()
            fused[name] = fuse_depth_tsdf(d1, a[3], a[4], a[2], use_native=use)
            seconds[name].append(time.perf_counter() - s)
        fusion_equal &= all(torch.equal(x, y) for x, y in zip(fused["fusion_pytorch"], fused["fusion_native"]))
        v1, v2 = d1 > 0, d2 > 0
        both = v1 & v2
        diff = (d1 - d2).abs()[both]
        rays += int(v1.sum())
        only_one += int((v1 ^ v2).sum())
        flips += int((diff > 1e-3).sum())
        if diff.numel():
            max_diff = max(max_diff, float(diff[diff <= 1e-3].max()) if bool((diff <= 1e-3).any()) else 0.0)
    timing = {name: statistics.median(v) for name, v in seconds.items()}
    timing.update(_fusion_150_frames())
    print("march s/sample:", {k: round(v, 4) for k, v in timing.items()}, flush=True)

    # 3: training drift
    steps = int(args["steps"])
    torch_march = functools.partial(original, use_native=False)
    native_march = functools.partial(original, use_native=True)
    noise = torch.Generator().manual_seed(1)

    def noisy_march(*a, **k):
        d, b = original(*a, **k, use_native=False)
        return torch.where(d > 0, d + 1e-5 * torch.randn(d.shape, generator=noise), d), b

    def rel(x: np.ndarray, y: np.ndarray) -> float:
        return float((np.abs(x - y) / np.abs(x)).max())

    drift: Dict[str, Dict[str, float]] = {}
    for precision, bf16 in (("fp32", False), ("bf16", True)):
        base = _losses(data_root, steps, bf16, torch_march)
        row = {
            "native vs PyTorch march": rel(base, _losses(data_root, steps, bf16, native_march)),
            "PyTorch march, 1 vs 2 threads": rel(base, _losses(data_root, steps, bf16, torch_march, threads=1)),
            "PyTorch march + 1e-5 m depth noise": rel(base, _losses(data_root, steps, bf16, noisy_march)),
            "decoder.channels_last true (the recipe) vs false": rel(base, _losses(
                data_root, steps, bf16, torch_march, ["decoder.channels_last=false"])),
        }
        drift[precision] = row
        print(precision, {k: round(v, 5) for k, v in row.items()}, flush=True)

    report = {"samples": len(calls), "threads": int(args["threads"]), "seconds_per_sample": timing,
              "fusion_bit_identical": bool(fusion_equal),
              "rays_with_depth": rays, "rays_one_path_only": only_one, "rays_differing_over_1mm": flips,
              "max_depth_difference_m_otherwise": max_diff, "steps": steps, "loss_drift": drift,
              "torch": torch.__version__}
    out = ROOT / args["out"]
    write_json_atomic(out / "ray_march.json", report)
    md = [f"The ray march, compiled kernel vs PyTorch path, on {len(calls)} samples of `experiment=synthetic_cpu` "
          f"({args['threads']} threads):", "",
          "| | PyTorch | native | speed-up |", "|---|---|---|---|",
          f"| march, s/sample | {timing['pytorch']:.4f} | {timing['native']:.4f} | "
          f"{timing['pytorch'] / timing['native']:.1f}x |",
          f"| fusion of its depths, s/sample | {timing['fusion_pytorch']:.4f} | {timing['fusion_native']:.4f} | "
          f"{timing['fusion_pytorch'] / timing['fusion_native']:.1f}x |",
          f"| fusion, 150 frames of 320x240 into 100 x 100 x 40, s | {timing['fusion_150_frames_pytorch']:.3f} | "
          f"{timing['fusion_150_frames_native']:.3f} | "
          f"{timing['fusion_150_frames_pytorch'] / timing['fusion_150_frames_native']:.1f}x |", "",
          f"The two fusions give {'equal' if fusion_equal else 'DIFFERENT'} volumes on every sample.", "",
          f"Rays with a depth: {rays}; given one by one path only: {only_one}; depths differing by more than 1 mm "
          f"(an argmin between two near-equal minima): {flips}; otherwise the largest difference is "
          f"{max_diff:.1e} m.", "",
          f"Largest relative loss difference over {steps} seeded Adam steps of the recipe:", "",
          "| pair | fp32 | bf16 |", "|---|---|---|"]
    for key in drift["fp32"]:
        md.append(f"| {key} | {drift['fp32'][key]:.2e} | {drift['bf16'][key]:.2e} |")
    write_text_atomic(out / "ray_march.md", "\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    main()
