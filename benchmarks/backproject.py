"""Back-projection + accumulation of one frame into the test grid, against the dense reference.

    python benchmarks/backproject.py [frames=8] [repeats=3] [threads=2] [dims=400,400,104] [out=benchmarks/results]

Scene: the SPEC test grid (400 x 400 x 104 voxels of 4 cm, a 16 x 16 x 4.16 m
room), 32-channel features of 160 x 120 (stride 4 of a 640 x 480 image), cameras
inside the room (:func:`common.room_cameras`).

Measured in the same run:

* ``dense reference``: the release's algorithm, written here: for every frame,
  project every voxel centre of the grid, keep those inside the image and add
  the nearest pixel's feature (a ``(C, N)`` channels-first sum).
* ``atlas``: :func:`atlas.geometry.backproject.backproject_accumulate`, one
  call per frame (``per frame``) and one call for all ``frames`` (``batched``),
  with the compiled kernel (:mod:`atlas.geometry.native`, when a C compiler
  is there) and with the PyTorch path it falls back to (``ATLAS_NATIVE=0``).
* the memory-traffic bound: the bytes a frame must touch (read + write the
  running sum and count of every voxel in view; the feature map is small and
  stays in cache) divided by this machine's copy bandwidth measured now.
* the error of the fast path against the reference (max abs of the mean).
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from common import (  # noqa: E402
    K_640,
    ROOT,
    TEST_GRID,
    copy_bandwidth_bytes_per_s,
    gib,
    int_tuple,
    machine_info,
    room_cameras,
    timeit,
    write_result,
)

from atlas.runtime.cli import tool_args  # noqa: E402
from atlas.geometry import backproject as bp  # noqa: E402
from atlas.geometry import native  # noqa: E402
from atlas.geometry.backproject import backproject_accumulate, new_feature_sum  # noqa: E402
from atlas.geometry.grid import VoxelGrid  # noqa: E402
from atlas.geometry.projection import scale_intrinsics  # noqa: E402


def dense_reference(features: torch.Tensor, K: torch.Tensor, cam_to_world: torch.Tensor, centres: torch.Tensor,
                    feature_sum: torch.Tensor, count: torch.Tensor) -> None:
    """Add one frame by projecting every voxel: ``features (C, h, w)``, ``centres (N, 3)``, sum ``(C, N)``, count ``(N,)``."""
    _, h, w = features.shape
    w2c = torch.linalg.inv(cam_to_world.double()).float()
    cam = centres @ w2c[:3, :3].T + w2c[:3, 3]
    z = cam[:, 2]
    pix = cam @ K.float().T
    u = pix[:, 0] / z
    v = pix[:, 1] / z
    px = torch.floor(u + 0.5).long()
    py = torch.floor(v + 0.5).long()
    valid = (z > 0) & (px >= 0) & (px < w) & (py >= 0) & (py < h)
    idx = valid.nonzero().squeeze(1)
    feature_sum[:, idx] += features[:, py[idx], px[idx]]
    count[idx] += 1


def main(argv=None) -> dict:
    args = tool_args(argv, {"frames": 8, "repeats": 3, "threads": 2, "dims": "400,400,104", "channels": 32,
                           "out": "benchmarks/results"}, __doc__)
    torch.set_num_threads(int(args["threads"]))
    dims = int_tuple(args["dims"])
    grid = TEST_GRID if dims == TEST_GRID.dims else VoxelGrid(TEST_GRID.origin_m, TEST_GRID.voxel_size_m, dims)
    C, h, w = int(args["channels"]), 120, 160
    T = int(args["frames"])
    reps = int(args["repeats"])
    poses = torch.tensor(room_cameras(T, grid))
    K = scale_intrinsics(torch.tensor(K_640), 0.25, 0.25)
    Ks = K[None].repeat(T, 1, 1)
    gen = torch.Generator().manual_seed(0)
    feats = torch.randn(T, C, h, w, generator=gen)
    N = grid.num_voxels

    bw = copy_bandwidth_bytes_per_s()

    # --- dense reference (one frame per call, as the release) -----------------------------------
    centres = grid.voxel_centres().reshape(N, 3)
    ref_sum = torch.zeros(C, N)
    ref_cnt = torch.zeros(N)
    import time

    ref_times = []
    for t in range(T):
        a = time.perf_counter()
        dense_reference(feats[t], K, poses[t], centres, ref_sum, ref_cnt)
        ref_times.append(time.perf_counter() - a)
    ref_s = float(np.median(ref_times))
    in_view = []
    del centres

    # --- atlas: one frame per call -----------------------------------------------------------------
    with torch.no_grad():
        fs = new_feature_sum(C, grid)
        cnt = torch.zeros(1, *grid.dims)
        def one_call_per_frame() -> float:
            """Median seconds of ``backproject_accumulate`` called once per frame, frames in order."""
            times = []
            for t in range(T):
                a = time.perf_counter()
                backproject_accumulate(feats[t:t + 1], Ks[t:t + 1], poses[t:t + 1], grid, fs, cnt)
                times.append(time.perf_counter() - a)
            return float(np.median(times))

        in_kernel = [0.0]  # seconds inside the compiled kernel's calls (the rest is PyTorch set-up)
        run_loop = native.run_loop

        def timed_run_loop(*a, **k):
            t0 = time.perf_counter()
            try:
                return run_loop(*a, **k)
            finally:
                in_kernel[0] += time.perf_counter() - t0

        native.run_loop = timed_run_loop
        try:
            fast_s = one_call_per_frame()
        finally:
            native.run_loop = run_loop
        kernel_s = in_kernel[0] / T
        # correctness against the reference (same frames, same order). The reference projects in float32 from
        # world coordinates, atlas in float64 from voxel indices: voxels within rounding of a pixel border may
        # pick the neighbouring pixel, so count the voxels that disagree and bound the error on the others.
        cnt_flat = cnt.view(N)
        mean_fast = fs.permute(1, 2, 3, 0).reshape(N, C)
        err, n_count_diff, n_value_diff = 0.0, 0, 0
        for a in range(0, N, 1 << 22):  # chunked to bound memory
            b = min(N, a + (1 << 22))
            n_count_diff += int((cnt_flat[a:b] != ref_cnt[a:b]).sum())
            m = (cnt_flat[a:b] == ref_cnt[a:b]) & (ref_cnt[a:b] > 0)
            d = (mean_fast[a:b][m] - ref_sum[:, a:b][:, m].T).abs().amax(1) / ref_cnt[a:b][m]
            bad = d > 1e-4
            n_value_diff += int(bad.sum())
            if (~bad).any():
                err = max(err, float(d[~bad].max()))
        same_count = n_count_diff == 0
        del ref_sum
        # in-view voxels per frame (from one-frame counts)
        for t in range(min(T, 3)):
            c1 = torch.zeros(1, *grid.dims)
            s1 = new_feature_sum(1, grid)
            backproject_accumulate(feats[t:t + 1, :1], Ks[t:t + 1], poses[t:t + 1], grid, s1, c1)
            in_view.append(int(c1.sum()))
            del c1, s1
        # --- atlas: all frames in one call ----------------------------------------------------------
        fs.zero_()
        cnt.zero_()

        def batched():
            backproject_accumulate(feats, Ks, poses, grid, fs, cnt)

        batched_s, _ = timeit(batched, reps, warmup=0)
        batched_per_frame = batched_s / T
        # --- the PyTorch path (what runs without a C compiler), one call per frame ---------------------
        has_native = native.kernel() is not None
        saved = bp._USE_NATIVE
        bp._USE_NATIVE = False
        try:
            torch_s = one_call_per_frame()
        finally:
            bp._USE_NATIVE = saved
    n_view = float(np.mean(in_view))
    bytes_frame = n_view * (2 * C * 4 + 2 * 4)  # read + write the fp32 sum (C values) and the count
    bound_s = bytes_frame / bw
    report = {
        "grid_dims": list(grid.dims), "channels": C, "feature_size": [w, h], "frames": T,
        "voxels": N, "in_view_voxels_per_frame": n_view, "in_view_fraction": n_view / N,
        "copy_bandwidth_GBps": bw / 1e9, "bytes_per_frame": bytes_frame, "traffic_bound_s_per_frame": bound_s,
        "dense_reference_s_per_frame": ref_s, "atlas_per_frame_call_s": fast_s,
        "atlas_batched_s_per_frame": batched_per_frame,
        "speedup_per_frame_call": ref_s / fast_s, "speedup_batched": ref_s / batched_per_frame,
        "per_frame_call_over_bound": fast_s / bound_s, "batched_over_bound": batched_per_frame / bound_s,
        "achieved_GBps_per_frame_call": bytes_frame / fast_s / 1e9,
        "achieved_GBps_batched": bytes_frame / batched_per_frame / 1e9,
        "native_kernel": has_native, "kernel_pass_s_per_frame": kernel_s, "torch_path_s_per_frame": torch_s, "speedup_torch_path": ref_s / torch_s,
        "torch_path_over_bound": torch_s / bound_s,
        "max_abs_error_vs_reference": err, "count_identical": same_count,
        "voxels_count_differs": n_count_diff, "voxels_other_pixel": n_value_diff,
        "machine": machine_info(),
    }
    kern = ", compiled kernel" if has_native else " (no C compiler: PyTorch path)"
    md = [
        (f"Back-projection + accumulation, grid {'x'.join(map(str, grid.dims))} ({N / 1e6:.1f} M voxels), "
         f"{C} channels, {w}x{h} features, {T} frames, {n_view / N * 100:.1f} % of the voxels in view per frame, "
         f"{torch.get_num_threads()} threads:"), "",
        "| method | s/frame | speed-up vs dense | x traffic bound | achieved GB/s |", "|---|---|---|---|---|",
        (f"| dense reference (every voxel, every frame) | {ref_s:.3f} | 1.0x | {ref_s / bound_s:.1f} | "
         f"{bytes_frame / ref_s / 1e9:.2f} |"),
        (f"| atlas{kern}, one call per frame | {fast_s:.3f} | {ref_s / fast_s:.1f}x | {fast_s / bound_s:.2f} | "
         f"{bytes_frame / fast_s / 1e9:.2f} |"),
        (f"| atlas{kern}, {T} frames per call | {batched_per_frame:.3f} | {ref_s / batched_per_frame:.1f}x | "
         f"{batched_per_frame / bound_s:.2f} | {bytes_frame / batched_per_frame / 1e9:.2f} |"),
        (f"| atlas, PyTorch path (`ATLAS_NATIVE=0`), one call per frame | {torch_s:.3f} | {ref_s / torch_s:.1f}x | "
         f"{torch_s / bound_s:.2f} | {bytes_frame / torch_s / 1e9:.2f} |"),
        "",
        (f"Traffic bound: {bytes_frame / 1e6:.0f} MB per frame (read + write of the fp32 sum and count of the "
         f"voxels in view) at the copy bandwidth measured in this run, {bw / 1e9:.1f} GB/s "
         f"(read + write) = {bound_s * 1e3:.1f} ms. Against the reference: {n_count_diff} voxels "
         f"({n_count_diff / N:.1e} of the grid) differ in count and {n_value_diff} took a neighbouring pixel "
         f"(float32 rounding at pixel borders); max abs error of the mean elsewhere {err:.1e}. "
         "Sum and features stay float32 (no cheaper dtype is used)."
         + (f" Of the compiled path's time per frame (mean over the frames), {kernel_s * 1e3:.1f} ms is the kernel's "
            f"pass ({kernel_s / bound_s:.2f}x the bound), the rest PyTorch set-up (frustum box, affine maps, "
            "per-axis terms)." if has_native else "")),
    ]
    write_result(ROOT / args["out"], "backproject", report, "\n".join(md))
    print(f"peak memory {gib(__import__('common').peak_rss_bytes()):.1f} GiB")
    return report


if __name__ == "__main__":
    main()
