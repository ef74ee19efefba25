"""Where a training / validation sample's voxel grid sits.

A sample is expressed in its own *sample world* frame, in which its grid is
axis aligned: ``cam_to_world_sample = world_to_sample @ cam_to_world``. The
ground truth, stored on the scene's own axis-aligned grid, is resampled onto
the sample grid by :func:`atlas.geometry.resample.resample_gt` (SPEC §3;
importable from here too).
"""

from __future__ import annotations

import math
from typing import Optional, Sequence, Tuple

import numpy as np

from atlas.geometry.resample import resample_gt

__all__ = ["rotation_z", "transform_points", "box_corners", "sample_placement", "resample_gt"]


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
    pad_below_max_m: Optional[float] = None,
) -> Tuple[np.ndarray, np.ndarray]:
    """Choose a sample grid placement for a scene whose observed region is ``[bounds_min, bounds_max]``.

    With ``rng`` (training): a random rotation about z (about the scene centre)
    and a random origin such that the grid lies inside the rotated scene
    bounds padded by ``pad_xy_m`` in x and y and ``pad_below_max_m`` (default ``pad_below_m``) below; an axis
    on which the grid is larger than the padded scene is centred instead. A reconstruction grid is fitted
    to the cameras' frustums, so its bottom lies well below the floor (1.2-1.4 m in the synthetic rooms);
    a model trained only on grids that start just below the floor learns where the floor is from the
    grid's edge (``pad_below_max_m`` = 1.5 in the data configs, docs/results.md).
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
    below = pad_below_m if rng is None or pad_below_max_m is None else float(pad_below_max_m)
    lo = np.array([rmin[0] - pad_xy_m, rmin[1] - pad_xy_m, rmin[2] - below])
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
