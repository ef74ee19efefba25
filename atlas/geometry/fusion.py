"""Classic TSDF fusion of depth maps into a :class:`~atlas.geometry.grid.VoxelGrid`.

Used to make the ground-truth TSDF (SPEC §4) and for the "atlas" trimming
protocol (SPEC §8).

Sign convention (SPEC §4): for a voxel centre at camera depth ``z`` (metres,
along the camera z axis) that projects to a pixel with depth ``d``,
``sdf = z - d`` is NEGATIVE in front of the surface (free space, towards the
camera) and positive behind it; ``tsdf = clip(sdf / (trunc_vox * voxel_size_m), -1, 1)``.

A frame updates a voxel only if the voxel centre has ``z > 0``, projects inside
the image (nearest pixel, see :mod:`atlas.geometry.projection`), the depth at
that pixel is valid (``0 < d <= max_depth_m``) and ``sdf < trunc`` (voxels
farther behind the surface than the truncation are left alone). Every update
has weight 1 and the result is the running average, i.e. ``sum / count``;
voxels never updated have ``tsdf = 1`` and ``weight = 0``.

Per frame only the voxels inside the bounding box of the frame's frustum
(``0 < z <= max valid depth + trunc``) clipped to the grid are visited, in
vectorised slabs of at most ~4M voxels
(:func:`~atlas.geometry.projection.iter_frustum_voxels`). Measured here: 150
frames of 320x240 into a 100x100x40 grid in about 0.5 s on one thread. On
this shared 2-core machine 2 torch threads were at times several times slower
than 1 (SPEC §11); set ``torch.set_num_threads(1)`` for data generation.
"""

from __future__ import annotations

from typing import List, Sequence, Tuple

import torch
from torch import Tensor

from atlas.geometry import native
from atlas.geometry.backproject import frame_tables, run_frame_kernel
from atlas.geometry.grid import VoxelGrid
from atlas.geometry.projection import iter_frustum_voxels, pixel_index

__all__ = ["fuse_depth_tsdf", "fuse_depth_tsdf_multiscale"]


_MAX_BOX_VOXELS = 1 << 22  # frustum-box voxels evaluated at once (bounds temporary memory)


@torch.no_grad()
def fuse_depth_tsdf(
    depths: Tensor,
    intrinsics: Tensor,
    cam_to_world: Tensor,
    grid: VoxelGrid,
    trunc_vox: float = 3.0,
    max_depth_m: float = 3.0,
    use_native: bool | None = None,
) -> Tuple[Tensor, Tensor]:
    """Fuse depth maps into a truncated signed distance volume.

    Args:
        depths: ``(T, H, W)`` depth along the camera z axis, metres; 0 (or
            non-finite, or > ``max_depth_m``) = invalid.
        intrinsics: ``(T, 3, 3)`` K of the depth maps (or one ``(3, 3)`` for all).
        cam_to_world: ``(T, 4, 4)`` OpenCV camera (x right, y down, z forward) to world.
        grid: voxel grid (world frame, metres).
        trunc_vox: truncation distance in voxels of ``grid``.
        max_depth_m: depth readings beyond this are ignored.
        use_native: fuse with the compiled kernel (:mod:`atlas.geometry.native`: the voxels in view of the
            back-projection's column intervals, all frames in one call, threads over slabs); ``None``: on the
            CPU when the kernel is available. Bit-identical to the PyTorch path (tested), which is the
            fallback.

    Returns:
        ``tsdf`` ``(X, Y, Z)`` float32 in ``[-1, 1]`` (1 where never observed) and
        ``weight`` ``(X, Y, Z)`` float32 (number of frames that updated the voxel),
        on the device of ``depths``.
    """
    depths = torch.as_tensor(depths)
    if depths.dim() == 2:
        depths = depths[None]
    device = depths.device
    nT, H, W = depths.shape
    K = torch.as_tensor(intrinsics, device=device).double()
    if K.dim() == 2:
        K = K[None].expand(nT, 3, 3)
    P = torch.as_tensor(cam_to_world, device=device).double().reshape(-1, 4, 4)
    if K.shape[0] != nT or P.shape[0] != nT:
        raise ValueError(f"fuse_depth_tsdf: {nT} depth maps but {K.shape[0]} intrinsics and {P.shape[0]} poses")
    trunc = float(trunc_vox) * grid.voxel_size_m
    X, Y, Z = grid.dims
    N = X * Y * Z
    tsdf_sum = torch.zeros(N, dtype=torch.float32, device=device)
    weight = torch.zeros(N, dtype=torch.float32, device=device)
    out_tsdf = torch.ones(N, dtype=torch.float32, device=device)
    if nT == 0:
        return out_tsdf.view(X, Y, Z), weight.view(X, Y, Z)

    d_all = depths.to(torch.float32)
    # NaN fails both comparisons and +inf the second, so this also drops non-finite depths
    d_all = d_all.masked_fill(~((d_all > 0) & (d_all <= max_depth_m)), 0.0)
    d_max = d_all.reshape(nT, -1).amax(dim=1)  # (T,) largest valid depth per frame
    # frames without valid depth get a far plane behind the camera: skipped
    z_far = torch.where(d_max > 0, d_max.double() + trunc, torch.full_like(d_max, -1.0, dtype=torch.float64))
    lib = native.choose(use_native, device, "fuse_depth_tsdf")
    if lib is not None:
        _fuse_native(lib, tsdf_sum, weight, d_all, K, P, d_max, grid, trunc)
        seen = weight > 0
        out_tsdf[seen] = tsdf_sum[seen] / weight[seen]
        return out_tsdf.view(X, Y, Z), weight.view(X, Y, Z)
    d_flat = d_all.reshape(-1)
    for frame, vox, u, v, z in iter_frustum_voxels(
        K, P, H, W, grid, z_far_m=z_far.cpu().numpy(), device=device, max_elements=_MAX_BOX_VOXELS
    ):
        d = d_flat.index_select(0, pixel_index(u, v, H, W, frame))
        sdf = z - d
        keep = ((d > 0) & (sdf < trunc)).nonzero().squeeze(1)
        vox = vox.index_select(0, keep)
        sdf = sdf.index_select(0, keep)
        tsdf_sum.index_add_(0, vox, torch.clamp(sdf / trunc, -1.0, 1.0))
        weight.index_add_(0, vox, torch.ones_like(sdf))
    seen = weight > 0
    out_tsdf[seen] = tsdf_sum[seen] / weight[seen]
    return out_tsdf.view(X, Y, Z), weight.view(X, Y, Z)


def _fuse_native(lib, tsdf_sum: Tensor, weight: Tensor, depths: Tensor, K: Tensor, P: Tensor, d_max: Tensor,
                 grid: VoxelGrid, trunc: float) -> None:
    """:func:`fuse_depth_tsdf`'s loop in the compiled kernel (``atlas_fuse_frames_f32``), all frames in one call;
    every voxel takes its frames in order, as the PyTorch path does."""
    nT, H, W = depths.shape
    keep = (d_max > 0).nonzero().squeeze(1)  # frames without a valid depth change nothing
    if keep.numel() == 0:
        return
    d = depths.index_select(0, keep).contiguous()
    tables = frame_tables(K.index_select(0, keep), P.index_select(0, keep), H, W, grid)
    run_frame_kernel(lib, lib.atlas_fuse_frames_f32, (tsdf_sum.data_ptr(), weight.data_ptr(), d.data_ptr(), float(trunc)),
                     tables, grid)


def fuse_depth_tsdf_multiscale(
    depths: Tensor,
    intrinsics: Tensor,
    cam_to_world: Tensor,
    grids: Sequence[VoxelGrid],
    trunc_vox: float = 3.0,
    max_depth_m: float = 3.0,
) -> List[Tuple[Tensor, Tensor]]:
    """:func:`fuse_depth_tsdf` for several grids (e.g. 4, 8, 16 cm).

    The truncation is ``trunc_vox`` voxels *of each grid* (12 / 24 / 48 cm for
    3 voxels at 4 / 8 / 16 cm, SPEC §4). Returns one ``(tsdf, weight)`` pair
    of ``(X, Y, Z)`` float32 tensors per grid, in the order given.
    """
    return [fuse_depth_tsdf(depths, intrinsics, cam_to_world, g, trunc_vox, max_depth_m) for g in grids]
