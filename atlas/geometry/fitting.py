"""Fitting a voxel grid to the region cameras observe: one module, two placement rules.

The observed region is an axis-aligned box ``(lo, hi)`` (metres, world frame):

* :func:`frustum_bounds`: the cameras' frustums up to some depths (no depth
  needed; what a reconstruction can see), from :func:`~atlas.geometry.points.frustum_points`;
* :func:`depth_bounds`: the points of valid depth (0 < d <= ``max_depth_m``) and
  the camera centres (what the ground truth is fused from), from
  :func:`~atlas.geometry.points.backproject_depth`.

A grid is then placed on the box by one of two rules, each for one purpose:

* :func:`fit_grid` (reconstruction): the frustum box plus a margin, each axis
  longer than ``max_extent_m`` clipped to a window around the median camera
  (:func:`clip_to_extent`), the grid centred on the box (:func:`centred_grid`),
  its dims multiples of ``multiple``, its origin optionally snapped to the world
  lattice ``k * voxel_size_m``;
* :func:`grid_from_bounds` (ground truth): origin on the lattice of the coarsest
  voxel size, at or below ``lo - margin``, dims covering ``hi + margin`` and a
  multiple of ``lcm(8, coarsest_factor)``.

The snapped reconstruction grid lies on the ground truth's lattice (the GT
origin is a multiple of ``origin_quantum_m``, itself a multiple of the voxel
size), so predictions and ground truth compare voxel for voxel.
"""

from __future__ import annotations

import math
from typing import Iterable, List, Sequence, Tuple

import numpy as np

from atlas.geometry.grid import VoxelGrid
from atlas.geometry.points import backproject_depth, frustum_points

__all__ = ["frustum_bounds", "depth_bounds", "clip_to_extent", "centred_grid", "fit_grid", "grid_from_bounds"]


def frustum_bounds(intrinsics: np.ndarray, cam_to_world: np.ndarray, width: int, height: int,
                   depths_m: Sequence[float]) -> Tuple[np.ndarray, np.ndarray]:
    """Box ``(lo (3,), hi (3,))`` metres of the cameras' frustum points at ``depths_m`` (:func:`frustum_points`)."""
    pts = frustum_points(intrinsics, cam_to_world, width, height, depths_m)
    return pts.min(0), pts.max(0)


def depth_bounds(frames: Iterable[Tuple[np.ndarray, np.ndarray, np.ndarray]], max_depth_m: float,
                 pixel_stride: int = 1) -> Tuple[np.ndarray, np.ndarray]:
    """Box ``(lo, hi)`` metres of the valid depth points and camera centres of ``frames``.

    ``frames``: ``(depth (H, W) metres, K (3, 3), cam_to_world (4, 4))`` per frame; every
    ``pixel_stride``-th row and column is used (:func:`backproject_depth`). Without frames
    ``lo`` is +inf and ``hi`` -inf.
    """
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    for depth, K, pose in frames:
        pts = backproject_depth(depth, K, pose, max_depth_m, pixel_stride)
        pts = np.concatenate([pts, pose[None, :3, 3]], 0)
        lo = np.minimum(lo, pts.min(0))
        hi = np.maximum(hi, pts.max(0))
    return lo, hi


def clip_to_extent(lo: np.ndarray, hi: np.ndarray, centre: np.ndarray, max_extent_m: Sequence[float]) -> List[str]:
    """Clip the box ``[lo, hi]`` IN PLACE to at most ``max_extent_m`` per axis; returns one message per clipped axis.

    The window kept on a clipped axis is centred on ``centre`` (e.g. the median
    camera position) and moved inside the box where the centre is near its edge.
    """
    notes = []
    for axis, name in enumerate("xyz"):
        cap = float(max_extent_m[axis])
        if hi[axis] - lo[axis] > cap:
            new_lo = min(max(centre[axis] - cap / 2, lo[axis]), hi[axis] - cap)
            notes.append(f"{name}: observed region [{lo[axis]:.2f}, {hi[axis]:.2f}] m clipped to "
                         f"[{new_lo:.2f}, {new_lo + cap:.2f}] m (max extent {cap:.2f} m)")
            lo[axis], hi[axis] = new_lo, new_lo + cap
    return notes


def centred_grid(lo: np.ndarray, hi: np.ndarray, voxel_size_m: float, multiple: int = 8, snap: bool = True) -> VoxelGrid:
    """The grid of dims a multiple of ``multiple`` (at least ``multiple``) centred on the box ``[lo, hi]``.

    With ``snap`` the origin (centre of voxel (0, 0, 0)) is rounded to the world
    lattice ``k * voxel_size_m`` (a shift of at most half a voxel).
    """
    dims = [max(multiple, int(math.ceil((hi[a] - lo[a]) / voxel_size_m / multiple)) * multiple) for a in range(3)]
    extra = np.array(dims) * voxel_size_m - (hi - lo)
    origin = lo - extra / 2 + voxel_size_m / 2
    if snap:
        origin = np.round(origin / voxel_size_m) * voxel_size_m
    return VoxelGrid(tuple(float(o) for o in origin), voxel_size_m, tuple(dims))


def fit_grid(intrinsics: np.ndarray, cam_to_world: np.ndarray, width: int, height: int, voxel_size_m: float,
             multiple: int = 8, fit_depth_m: float = 3.0, max_extent_m: Sequence[float] = (16.0, 16.0, 4.16),
             margin_m: float = 0.1, snap: bool = True) -> Tuple[VoxelGrid, List[str]]:
    """A grid covering what the cameras observe up to ``fit_depth_m``, capped at ``max_extent_m``.

    Returns the grid and messages describing every axis that was clipped
    (the window kept is centred on the median camera position). With ``snap``
    the voxel centres lie on the world lattice ``k * voxel_size_m`` (the
    origin is rounded to it, a shift of at most half a voxel, inside the
    margin), which is the lattice of the ground truth this package prepares
    (its origin is a multiple of ``origin_quantum_m``, itself a multiple of
    the voxel size): a prediction is then compared voxel for voxel, with no
    sub-voxel offset that would move TSDF L1.
    """
    depths = np.linspace(0.1, fit_depth_m, 6)
    lo, hi = frustum_bounds(intrinsics, cam_to_world, width, height, depths)
    lo, hi = lo - margin_m, hi + margin_m
    cams = np.median(np.asarray(cam_to_world)[:, :3, 3], axis=0)
    notes = clip_to_extent(lo, hi, cams, max_extent_m)
    return centred_grid(lo, hi, voxel_size_m, multiple, snap), notes


def grid_from_bounds(lo_m: Sequence[float], hi_m: Sequence[float], voxel_size_m: float, coarsest_factor: int = 1,
                     margin_m: float = 0.25) -> VoxelGrid:
    """The finest grid covering ``[lo - margin, hi + margin]``.

    The origin (centre of voxel (0,0,0)) is the largest multiple of the
    coarsest voxel size ``voxel_size_m * coarsest_factor`` at or below
    ``lo - margin``; dims are a multiple of ``lcm(8, coarsest_factor)``.
    """
    coarsest_factor = int(coarsest_factor)
    if coarsest_factor < 1:
        raise ValueError(f"coarsest_factor must be >= 1, got {coarsest_factor}")
    vs = float(voxel_size_m)
    q = vs * coarsest_factor
    lo = np.asarray(lo_m, np.float64) - margin_m
    hi = np.asarray(hi_m, np.float64) + margin_m
    origin = np.floor(lo / q + 1e-9) * q
    origin = np.round(origin, 9)
    mult = 8 * coarsest_factor // math.gcd(8, coarsest_factor)
    n = np.ceil((hi - origin) / vs - 1e-9).astype(np.int64) + 1
    dims = (np.ceil(n / mult) * mult).astype(np.int64)
    return VoxelGrid(tuple(origin), vs, tuple(int(d) for d in dims))
