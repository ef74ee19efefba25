"""Where a training / validation sample's voxel grid sits, and ground truth resampled onto it.

A sample is expressed in its own *sample world* frame, in which its grid is
axis aligned: ``cam_to_world_sample = world_to_sample @ cam_to_world``. The
ground truth, stored on the scene's own axis-aligned grid, is resampled at the
sample voxel centres mapped back into the scene world (SPEC §3): nearest
neighbour everywhere, trilinear where the nearest value is near the surface
(|tsdf| < 1) so the zero crossing keeps sub-voxel accuracy; outside the scene
grid tsdf = 1 (unobserved) and labels = 0 (ignored).
"""

from __future__ import annotations

import math
from typing import Optional, Sequence, Tuple

import numpy as np
import torch
import torch.nn.functional as F

from ..geometry.grid import VoxelGrid


def rotation_z(angle_rad: float, centre_m: Sequence[float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    """4x4 rigid transform rotating by ``angle_rad`` about the vertical axis through ``centre_m``."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    centre = np.asarray(centre_m, dtype=np.float64)
    T[:3, 3] = centre - T[:3, :3] @ centre
    return T


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ T[:3, :3].T + T[:3, 3]


def box_corners(bmin: np.ndarray, bmax: np.ndarray) -> np.ndarray:
    """The 8 corners (8, 3) of the axis-aligned box [bmin, bmax]."""
    idx = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], dtype=np.float64)
    return bmin + idx * (bmax - bmin)


def sample_placement(
    bounds_min_m: np.ndarray,
    bounds_max_m: np.ndarray,
    grid_extent_m: Sequence[float],
    rng: Optional[np.random.Generator],
    pad_xy_m: float = 1.0,
    pad_below_m: float = 0.25,
    rotate: bool = True,
) -> Tuple[np.ndarray, np.ndarray]:
    """Choose a sample grid placement for a scene whose observed region is ``[bounds_min, bounds_max]``.

    With ``rng`` (training): a random rotation about z (about the scene centre)
    and a random origin such that the grid lies inside the rotated scene
    bounds padded by ``pad_xy_m`` in x and y and ``pad_below_m`` below; an axis
    on which the grid is larger than the padded scene is centred instead.
    Without ``rng`` (validation): no rotation, the grid centred on the scene
    in x and y and starting ``pad_below_m`` below its bottom.

    Returns:
        ``world_to_sample`` (4, 4) and ``origin_m`` (3,): the sample grid's origin
        (voxel (0,0,0) centre) in the sample world frame.
    """
    bmin = np.asarray(bounds_min_m, dtype=np.float64)
    bmax = np.asarray(bounds_max_m, dtype=np.float64)
    extent = np.asarray(grid_extent_m, dtype=np.float64)
    centre = (bmin + bmax) / 2
    if rng is not None and rotate:
        T = rotation_z(float(rng.uniform(0, 2 * math.pi)), centre)
    else:
        T = np.eye(4)
    corners = transform_points(T, box_corners(bmin, bmax))
    rmin, rmax = corners.min(0), corners.max(0)
    lo = np.array([rmin[0] - pad_xy_m, rmin[1] - pad_xy_m, rmin[2] - pad_below_m])
    hi = np.array([rmax[0] + pad_xy_m, rmax[1] + pad_xy_m, max(rmax[2], rmin[2] - pad_below_m + extent[2])]) - extent
    start = np.empty(3)
    for axis in range(3):
        if rng is None or hi[axis] <= lo[axis]:
            if axis == 2:
                start[axis] = lo[axis]
            else:
                start[axis] = (rmin[axis] + rmax[axis]) / 2 - extent[axis] / 2
        else:
            start[axis] = rng.uniform(lo[axis], hi[axis])
    return T, start


def _to_sample_coords(scene_grid: VoxelGrid, sample_grid: VoxelGrid, sample_to_world: np.ndarray) -> torch.Tensor:
    """Continuous scene-grid voxel coordinates (X, Y, Z, 3) of the sample grid's voxel centres."""
    centres = sample_grid.voxel_centres(dtype=torch.float64)
    T = torch.as_tensor(sample_to_world, dtype=torch.float64)
    world = centres @ T[:3, :3].T + T[:3, 3]
    return scene_grid.world_to_voxel(world)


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
) -> Tuple[torch.Tensor, Optional[torch.Tensor]]:
    """Resample scene ground truth onto a sample grid.

    Args:
        scene_grid, tsdf (X, Y, Z), labels (X, Y, Z) or None: the scene's volumes.
        sample_grid: the target grid, in the sample world frame.
        sample_to_world: (4, 4) sample world -> scene world.

    Returns:
        tsdf (X', Y', Z') float32 (1 outside the scene grid) and labels
        (X', Y', Z') int64 (0 outside), on ``sample_grid``.
    """
    tsdf_t = torch.as_tensor(np.asarray(tsdf, dtype=np.float32))
    ijk = _to_sample_coords(scene_grid, sample_grid, sample_to_world)
    dims = torch.tensor(tsdf_t.shape, dtype=ijk.dtype)
    nearest_idx = torch.round(ijk)
    inside = ((nearest_idx >= 0) & (nearest_idx <= dims - 1)).all(-1)
    nearest = _grid_sample(tsdf_t, nearest_idx, "nearest", 1.0)
    nearest = torch.where(inside, nearest, torch.ones_like(nearest))
    linear = _grid_sample(tsdf_t, ijk, "bilinear", 1.0)
    out = torch.where(nearest.abs() < 1, linear, nearest).clamp(-1, 1)
    lab = None
    if labels is not None:
        lab_t = torch.as_tensor(np.asarray(labels).astype(np.float32))
        lab = _grid_sample(lab_t, nearest_idx, "nearest", 0.0).round().long()
        lab = torch.where(inside, lab, torch.zeros_like(lab))
    return out, lab
