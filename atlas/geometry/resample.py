"""Ground truth on one grid resampled onto another, possibly rotated, grid (SPEC §3).

The source volume lives on an axis-aligned ``scene_grid`` in the scene world;
the target ``sample_grid`` is axis aligned in its own *sample world*, which
``sample_to_world`` maps to the scene world. The source is sampled at the
target voxel centres mapped into the scene world: nearest neighbour
everywhere, trilinear where the nearest value is near the surface (|tsdf| < 1)
so the zero crossing keeps sub-voxel accuracy; outside the scene grid
tsdf = 1 (unobserved) and labels = 0 (ignored).
"""

from __future__ import annotations

from typing import Optional, Tuple

import numpy as np
import torch
import torch.nn.functional as F

from atlas.geometry import native
from atlas.geometry.grid import VoxelGrid

__all__ = ["resample_gt"]


def _affine(scene_grid: VoxelGrid, sample_grid: VoxelGrid, sample_to_world: np.ndarray
            ) -> Tuple[torch.Tensor, torch.Tensor]:
    """``(base (3,), step (3, 3))`` float64: sample voxel ``(i, j, k)`` is at scene voxel coordinates
    ``base + i a + j b + k c`` for the columns ``a, b, c`` of ``step``."""
    T = torch.as_tensor(sample_to_world, dtype=torch.float64)
    R, t = T[:3, :3], T[:3, 3]
    s_origin = torch.tensor(sample_grid.origin_m, dtype=torch.float64)
    g_origin = torch.tensor(scene_grid.origin_m, dtype=torch.float64)
    g_size = float(scene_grid.voxel_size_m)
    base = (R @ s_origin + t - g_origin) / g_size  # (3,) the coordinates of sample voxel (0, 0, 0)
    step = R * (float(sample_grid.voxel_size_m) / g_size)  # column a: one sample voxel along axis a
    return base, step


def _to_sample_coords(scene_grid: VoxelGrid, sample_grid: VoxelGrid, sample_to_world: np.ndarray) -> torch.Tensor:
    """Continuous scene-grid voxel coordinates (X, Y, Z, 3) of the sample grid's voxel centres (float64).

    The map from a sample voxel index ``(i, j, k)`` to scene voxel coordinates is affine,
    ``base + i a + j b + k c``, so the volume is two broadcast sums of per-axis rows (one pass over
    it) instead of the voxel centres, a rotation and a division (six passes).
    """
    return _coords_grid(*_affine(scene_grid, sample_grid, sample_to_world), sample_grid.dims)


def _coords_grid(base: torch.Tensor, step: torch.Tensor, dims) -> torch.Tensor:
    """:func:`_to_sample_coords` from the affine map ``(base, step)`` of :func:`_affine` over ``dims``."""
    X, Y, Z = (int(d) for d in dims)
    rows = [torch.arange(n, dtype=torch.float64)[:, None] * step[:, a] for a, n in enumerate((X, Y, Z))]
    plane = (base + rows[0])[:, None, :] + rows[1][None, :, :]  # (X, Y, 3)
    return plane[:, :, None, :] + rows[2][None, None, :, :]


def _coords_at(base: torch.Tensor, step: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """The coordinates of :func:`_to_sample_coords` at sample voxels ``index`` (N, 3) only: the same sums in the
    same order, so the same doubles."""
    rows = [index[:, a].to(torch.float64)[:, None] * step[:, a] for a in range(3)]
    return ((base + rows[0]) + rows[1]) + rows[2]


def _nearest_native(lib, tsdf: torch.Tensor, labels: Optional[torch.Tensor], base: torch.Tensor, step: torch.Tensor,
                    dims) -> Tuple[torch.Tensor, Optional[torch.Tensor], int]:
    """The nearest-neighbour gather in the compiled kernel: ``(tsdf (X', Y', Z'), labels int64 or None, the number
    of voxels with |tsdf| < 1)``."""
    X2, Y2, Z2 = (int(d) for d in dims)
    X, Y, Z = (int(d) for d in tsdf.shape)
    out = torch.empty((X2, Y2, Z2), dtype=torch.float32)
    lab = torch.empty((X2, Y2, Z2), dtype=torch.int64) if labels is not None else None
    base_c, step_c = base.contiguous(), step.contiguous()
    head = (tsdf.data_ptr(), labels.data_ptr() if labels is not None else None, X, Y, Z, base_c.data_ptr(),
            step_c.data_ptr(), Y2, Z2, out.data_ptr(), lab.data_ptr() if lab is not None else None)
    n_near = native.run_loop(lib, lib.atlas_resample_nearest, head, X2)
    return out, lab, n_near


def _grid_sample(volume: torch.Tensor, ijk: torch.Tensor, mode: str, pad_value: float) -> torch.Tensor:
    """Sample ``volume`` (X, Y, Z) at continuous voxel coordinates ``ijk`` (..., 3)."""
    dims = torch.tensor(volume.shape, dtype=ijk.dtype)
    # grid_sample's last-dim order is (W, H, D) = (Z, Y, X); align_corners=True maps -1/+1 to voxel centres 0 / D-1
    norm = 2 * ijk / (dims - 1).clamp(min=1) - 1
    grid = norm.flip(-1).to(torch.float32)[None]  # (1, X', Y', Z', 3)
    shifted = volume.to(torch.float32)[None, None] - pad_value  # pad with zeros == pad_value after shifting
    out = F.grid_sample(shifted, grid, mode=mode, padding_mode="zeros", align_corners=True)
    return out[0, 0] + pad_value


def resample_gt(
    scene_grid: VoxelGrid,
    tsdf: np.ndarray,
    labels: Optional[np.ndarray],
    sample_grid: VoxelGrid,
    sample_to_world: np.ndarray,
    use_native: Optional[bool] = None,
) -> Tuple[torch.Tensor, Optional[torch.Tensor]]:
    """Resample scene ground truth onto a sample grid.

    Args:
        scene_grid, tsdf (X, Y, Z), labels (X, Y, Z) or None: the scene's volumes.
        sample_grid: the target grid, in the sample world frame.
        sample_to_world: (4, 4) sample world -> scene world.
        use_native: the nearest-neighbour gather in the compiled kernel (:mod:`atlas.geometry.native`, one pass);
            ``None``: when it is available. The PyTorch path is the reference it equals bit for bit (tested).

    Returns:
        tsdf (X', Y', Z') float32 (1 outside the scene grid) and labels
        (X', Y', Z') int64 (0 outside), on ``sample_grid``.
    """
    tsdf_t = torch.as_tensor(np.asarray(tsdf, dtype=np.float32)).contiguous()
    lab_t = torch.as_tensor(np.asarray(labels)) if labels is not None else None
    base, step = _affine(scene_grid, sample_grid, sample_to_world)
    lib = native.choose(use_native, "cpu", "resample_gt")
    if lib is not None and (lab_t is None or lab_t.dtype == torch.uint8):
        # the gather in one compiled pass (the same doubles, rounding and picks as below)
        nearest, lab, n_near = _nearest_native(lib, tsdf_t, None if lab_t is None else lab_t.contiguous(), base,
                                               step, sample_grid.dims)
        ijk = None
    else:
        ijk = _coords_grid(base, step, sample_grid.dims)
        X, Y, Z = tsdf_t.shape
        nearest_idx = torch.round(ijk)
        # nearest neighbour at integer coordinates is a gather (what grid_sample's nearest mode returns there);
        # indices clamped into the grid: the voxels outside it take tsdf 1 / label 0 below, whatever they read
        ix, iy, iz = (nearest_idx[..., a] for a in range(3))
        inside = (ix >= 0) & (ix <= X - 1) & (iy >= 0) & (iy <= Y - 1) & (iz >= 0) & (iz <= Z - 1)
        flat = ((ix.clamp(0, X - 1) * Y + iy.clamp(0, Y - 1)) * Z + iz.clamp(0, Z - 1)).to(torch.int64)
        nearest = tsdf_t.reshape(-1)[flat].masked_fill_(~inside, 1.0)
        lab = None
        if lab_t is not None:  # gathered in the stored dtype, then widened: not the whole scene volume per call
            lab = lab_t.reshape(-1)[flat].to(torch.int64).masked_fill_(~inside, 0)
        n_near = None
    # trilinear only where it is used: the voxels whose nearest value lies near the surface (usually a
    # tenth of them; when most are, one dense sample is cheaper than picking them out)
    near = nearest.abs() < 1
    if n_near is None:
        n_near = int(near.sum())
    if n_near * 2 > near.numel():
        if ijk is None:
            ijk = _coords_grid(base, step, sample_grid.dims)
        out = torch.where(near, _grid_sample(tsdf_t, ijk, "bilinear", 1.0), nearest)
    else:
        out = nearest
        if n_near:
            pts = ijk[near] if ijk is not None else _coords_at(base, step, near.nonzero())
            out[near] = _grid_sample(tsdf_t, pts[None, None], "bilinear", 1.0)[0]
    return out.clamp_(-1, 1), lab
