"""Depth along each camera ray from a per-voxel photo-consistency cost, and the TSDF those depths fuse to.

The variance of the back-projected colours (:class:`~atlas.accumulators.ray_cue.RayCueAccumulator`)
is low where the frames agree: on a surface they all
see. Thresholding it voxel by voxel is a weak cue (free space and surface
overlap). Comparing it *along each ray* is the plane-sweep idea: the surface
a pixel sees is the voxel of least cost on its ray. Here every frame marches
its pixels' rays through the cost volume (trilinear samples every ``step_m``),
takes the argmin (refined by a parabola through its neighbours) as that
pixel's depth, and the depths of all frames are fused into a TSDF like true
depth would be (:func:`atlas.geometry.fusion.fuse_depth_tsdf`). That TSDF and
its weight are channels the 3D CNN can start from (``accumulator=ray_cue``).

Conventions as everywhere: grids are :class:`~atlas.geometry.grid.VoxelGrid`
with voxel ``(i, j, k)`` centred at ``origin + voxel_size * (i, j, k)``;
volumes are ``(X, Y, Z)``; poses camera-to-world, OpenCV axes; depth is the
camera z in metres.
"""

from __future__ import annotations

import math
from typing import List, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor

from atlas.geometry import native
from atlas.geometry.fusion import fuse_depth_tsdf
from atlas.geometry.grid import VoxelGrid

__all__ = ["sample_volume", "ray_argmin_depth", "ray_cost_tsdf"]


def sample_volume(volume: Tensor, grid: VoxelGrid, points_m: Tensor) -> Tensor:
    """Trilinear samples of ``volume`` (C, X, Y, Z) at world ``points_m`` (N, 3): ``(C, N)``, 0 outside the grid."""
    X, Y, Z = grid.dims
    origin = torch.as_tensor(grid.origin_m, dtype=points_m.dtype, device=points_m.device)
    idx = (points_m - origin) / grid.voxel_size_m  # (N, 3) in voxel units, centres at integers
    sizes = torch.tensor([X, Y, Z], dtype=points_m.dtype, device=points_m.device)
    norm = 2.0 * idx / (sizes - 1).clamp(min=1) - 1.0  # align_corners=True: -1 / +1 at the first / last centre
    # grid_sample's last axis is (W, H, D) = (Z, Y, X) of a (N, C, D=X, H=Y, W=Z) input
    g = norm.flip(-1).reshape(1, 1, 1, -1, 3).to(volume.dtype)
    out = F.grid_sample(volume[None], g, mode="bilinear", padding_mode="zeros", align_corners=True)
    return out.reshape(volume.shape[0], -1)


def ray_argmin_depth(cost: Tensor, count: Tensor, grid: VoxelGrid, intrinsics: Tensor, cam_to_world: Tensor,
                     size_hw: Tuple[int, int], min_views: float = 3.0, depth_min_m: float = 0.2,
                     depth_max_m: float = 4.0, step_m: float | None = None, max_points: int = 4_000_000,
                     use_native: bool | None = None) -> Tuple[Tensor, Tensor]:
    """Per-pixel depth of least ``cost`` along every frame's rays.

    Args:
        cost: ``(X, Y, Z)`` float cost per voxel (low = photo-consistent).
        count: ``(X, Y, Z)`` frames that saw each voxel. The cost is interpolated
            over the voxels seen by at least ``min_views`` frames only (weights
            renormalised), and a ray sample is a candidate where those voxels
            carry at least half of its trilinear weight.
        intrinsics: ``(T, 3, 3)`` K of the ``size_hw = (h, w)`` depth maps to make.
        cam_to_world: ``(T, 4, 4)``.
        step_m: spacing of the samples along z (default half a voxel).
        use_native: march with the compiled kernel (:mod:`atlas.geometry.native`, one ray at a time in
            double precision, threads over the rays); ``None``: on the CPU when the kernel is available.
            The PyTorch path (float32 ``grid_sample``, frame by frame) is the reference it is tested against.

    Returns:
        ``depth (T, h, w)`` float32 metres and ``best (T, h, w)`` the least
        cost; 0 and inf where the ray had no candidate, or where its minimum
        lies next to a sample that is not one (the first or last sample, the
        edge of the grid or of the seen space: where the search stopped).
    """
    h, w = int(size_hw[0]), int(size_hw[1])
    step = float(step_m or grid.voxel_size_m / 2)
    device = cost.device
    zs = torch.arange(depth_min_m, depth_max_m + 1e-9, step, dtype=torch.float32, device=device)  # (D,)
    D = len(zs)
    if D < 3:
        raise ValueError(f"ray_argmin_depth: need at least 3 samples between {depth_min_m} and {depth_max_m} m "
                         f"at steps of {step} m")
    # normalised interpolation over the candidate voxels only: an unseen voxel (variance 0) or the space
    # outside the grid would otherwise pull the interpolated cost toward 0 at the edge of what was seen
    candidate = (count.float() >= min_views).float()
    weighted = cost.float() * candidate
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float32, device=device),
                          torch.arange(w, dtype=torch.float32, device=device), indexing="ij")
    pix = torch.stack([u.reshape(-1), v.reshape(-1), torch.ones(h * w, device=device)], 0)  # (3, hw)
    depths, bests = [], []
    # samples farther than one voxel outside the centres' box get no interpolation weight (non-candidates):
    # each frame samples only the stretch of the lattice zs where some of its rays are inside that box
    v_m = grid.voxel_size_m
    box_lo = torch.as_tensor(grid.origin_m, dtype=torch.float64, device=device) - v_m
    box_hi = box_lo + v_m * (torch.as_tensor(grid.dims, dtype=torch.float64, device=device) + 1)
    all_zs, all_D = zs, D
    T = intrinsics.shape[0]
    rays_all = cam_to_world[:, :3, :3].double() @ torch.linalg.solve(intrinsics.double(), pix.double())  # (T, 3, hw)
    spans = _lattice_spans(cam_to_world[:, :3, 3], rays_all, box_lo, box_hi, depth_min_m, step, all_D)
    lib = native.choose(use_native, device, "ray_argmin_depth")
    if lib is not None:
        return _march_native(lib, torch.stack([weighted, candidate], -1), grid, rays_all, cam_to_world[:, :3, 3].double(), all_zs, spans, step, h, w)
    vol = torch.stack([weighted, candidate], 0)  # (2, X, Y, Z)
    for t in range(T):
        P = cam_to_world[t].double()
        rays64 = rays_all[t]  # (3, hw) world ray per unit z
        k0, k1 = spans[t]
        if k1 - k0 < 2:  # fewer than 3 samples inside: no minimum can have two neighbours
            depths.append(torch.zeros((h, w), device=device))
            bests.append(torch.full((h, w), float("inf"), device=device))
            continue
        zs = all_zs[k0:k1 + 1]
        D = len(zs)
        rows_per_chunk = max(1, int(max_points // max(D * w, 1)))
        rays = rays64.float()
        C = P[:3, 3].float()
        d_rows, b_rows = [], []
        for r0 in range(0, h, rows_per_chunk):
            sl = slice(r0 * w, min(h, r0 + rows_per_chunk) * w)
            ray = rays[:, sl]  # (3, n)
            pts = C[None, :, None] + zs[:, None, None] * ray[None]  # (D, 3, n)
            s = sample_volume(vol, grid, pts.permute(0, 2, 1).reshape(-1, 3)).reshape(2, D, -1)
            # a candidate where most of the interpolation weight lies on voxels seen by >= min_views frames
            c = torch.where(s[1] >= 0.5, s[0] / s[1].clamp(min=0.5), torch.full_like(s[0], float("inf")))  # (D, n)
            best, k = c.min(0)
            # parabola through the argmin and its neighbours (in sample index)
            kk = k.clamp(1, D - 2)
            c0, c1, c2 = (c.gather(0, (kk + o)[None])[0] for o in (-1, 0, 1))
            # a minimum next to a non-candidate (the ray leaves the grid or the seen space there) is where
            # the search stopped, not a surface: no depth
            inner = torch.isfinite(c0) & torch.isfinite(c2) & (k == kk)
            den = c0 - 2 * c1 + c2
            off = torch.where(inner & (den > 1e-12), (0.5 * (c0 - c2) / den.clamp(min=1e-12)).clamp(-0.5, 0.5),
                              torch.zeros_like(den))
            d = zs[0] + step * (k.float() + off)
            best = torch.where(inner, best, torch.full_like(best, float("inf")))
            d_rows.append(torch.where(inner, d, torch.zeros_like(d)))
            b_rows.append(best)
        depths.append(torch.cat(d_rows).reshape(h, w))
        bests.append(torch.cat(b_rows).reshape(h, w))
    return torch.stack(depths), torch.stack(bests)


def _march_native(lib, vol: Tensor, grid: VoxelGrid, rays: Tensor, centres: Tensor, zs: Tensor, spans,
                  step: float, h: int, w: int) -> Tuple[Tensor, Tensor]:
    """:func:`ray_argmin_depth`'s march in the compiled kernel: ``vol (X, Y, Z, 2)`` (a sample's two values side by
    side), ``rays (T, 3, hw)`` and ``centres (T, 3)`` float64."""
    T, hw = rays.shape[0], h * w
    vol_c = vol.contiguous().float()
    rays_c = rays.permute(0, 2, 1).contiguous()  # (T, hw, 3)
    cent_c = centres.contiguous()
    zs_c = zs.float().contiguous()
    k0 = torch.tensor([s[0] for s in spans], dtype=torch.int64)
    k1 = torch.tensor([s[1] for s in spans], dtype=torch.int64)
    origin = torch.tensor(grid.origin_m, dtype=torch.float64)
    depth = torch.empty(T * hw, dtype=torch.float32)
    best = torch.empty(T * hw, dtype=torch.float32)
    X, Y, Z = (int(d) for d in grid.dims)
    fixed = (vol_c.data_ptr(), X, Y, Z, origin.data_ptr(), float(grid.voxel_size_m), rays_c.data_ptr(),
             cent_c.data_ptr(), hw, zs_c.data_ptr(), k0.data_ptr(), k1.data_ptr(), float(step), depth.data_ptr(),
             best.data_ptr())
    native.run_loop(lib, lib.atlas_ray_march, fixed, T * hw)
    return depth.reshape(T, h, w), best.reshape(T, h, w)


def _lattice_spans(C: Tensor, rays: Tensor, lo: Tensor, hi: Tensor, z0: float, step: float, D: int
                   ) -> List[Tuple[int, int]]:
    """Per frame ``t``: the first and last index ``k`` of the samples ``z0 + step * k`` (``k < D``) at which
    some ray ``C[t] + z * rays[t, :, n]`` is inside the box ``[lo, hi]``, widened by one sample each side;
    ``(0, -1)`` when no ray meets the box in front of the camera. ``C (T, 3)``, ``rays (T, 3, n)``."""
    with torch.no_grad():
        r = rays.double()
        safe = torch.where(r.abs() < 1e-12, torch.full_like(r, 1e-12), r)
        t1 = (lo[None, :, None] - C.double()[:, :, None]) / safe
        t2 = (hi[None, :, None] - C.double()[:, :, None]) / safe
        near = torch.minimum(t1, t2).amax(1).clamp(min=z0)  # (T, n)
        far = torch.maximum(t1, t2).amin(1)
        hit = far >= near
        z_lo = torch.where(hit, near, torch.full_like(near, math.inf)).amin(1).tolist()
        z_hi = torch.where(hit, far, torch.full_like(far, -math.inf)).amax(1).tolist()
        any_hit = hit.any(1).tolist()
    spans = []
    for lo_t, hi_t, ok in zip(z_lo, z_hi, any_hit):
        if not ok:
            spans.append((0, -1))
            continue
        spans.append((max(0, int(math.floor((lo_t - z0) / step)) - 1), min(D - 1, int(math.ceil((hi_t - z0) / step)) + 1)))
    return spans


def ray_cost_tsdf(cost: Tensor, count: Tensor, grid: VoxelGrid, intrinsics: Tensor, cam_to_world: Tensor,
                  size_hw: Tuple[int, int], min_views: float = 3.0, trunc_vox: float = 3.0, max_depth_m: float = 3.0,
                  depth_min_m: float = 0.2, depth_max_m: float = 4.0, step_m: float | None = None,
                  valid: Tensor | None = None) -> Tuple[Tensor, Tensor]:
    """The TSDF ``(X, Y, Z)`` (negative in front, 1 unobserved) and weight fused from :func:`ray_argmin_depth`.

    ``valid``: bool ``(T, h, w)`` on the rays' maps, False for the rays that give no depth (their pixels carry
    no colour: :mod:`atlas.data.pixel_mask`); None: every ray.
    """
    depth, _ = ray_argmin_depth(cost, count, grid, intrinsics, cam_to_world, size_hw, min_views=min_views,
                                depth_min_m=depth_min_m, depth_max_m=depth_max_m, step_m=step_m)
    if valid is not None:
        if tuple(valid.shape) != tuple(depth.shape):
            raise ValueError(f"ray_cost_tsdf: valid has shape {tuple(valid.shape)}, the rays' depths {tuple(depth.shape)}")
        depth = torch.where(valid.to(depth.device), depth, torch.zeros_like(depth))
    return fuse_depth_tsdf(depth, intrinsics, cam_to_world, grid, trunc_vox=trunc_vox, max_depth_m=max_depth_m)
