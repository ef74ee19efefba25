"""Marching cubes on a TSDF volume (scikit-image), vertices in world metres.

Sign convention (SPEC §4): the TSDF is negative in front of the surface (free
space) and positive behind it. The faces are wound so that their right-hand
normals point towards the negative side, i.e. out of the objects, towards the
free space the cameras were in.

Unobserved voxels (TSDF = 1) next to observed free space (-1) produce a false
surface (SPEC §11); pass ``observed`` to keep only the faces of cells whose 8
corner voxels were all observed.
"""

from __future__ import annotations

from typing import Optional, Tuple

import numpy as np

from atlas.geometry.grid import VoxelGrid

__all__ = ["tsdf_to_mesh", "cells_all_observed", "dilate_mask"]


def _empty() -> Tuple[np.ndarray, np.ndarray]:
    return np.zeros((0, 3), np.float64), np.zeros((0, 3), np.int64)


def cells_all_observed(observed: np.ndarray) -> np.ndarray:
    """``(X-1, Y-1, Z-1)`` bool: cell ``(i, j, k)`` (between voxel centres ``i..i+1`` etc.) has all 8 corners observed."""
    o = np.asarray(observed, dtype=bool)
    c = o[:-1, :-1, :-1].copy()
    for di in (0, 1):
        for dj in (0, 1):
            for dk in (0, 1):
                if di or dj or dk:
                    c &= o[di : o.shape[0] - 1 + di, dj : o.shape[1] - 1 + dj, dk : o.shape[2] - 1 + dk]
    return c


def dilate_mask(mask: np.ndarray, steps: int) -> np.ndarray:
    """``mask`` grown by ``steps`` face-neighbour steps: True where some True voxel is within Manhattan distance ``steps``."""
    out = np.asarray(mask, dtype=bool).copy()
    if int(steps) < 0:
        raise ValueError(f"dilate_mask: steps must be >= 0, got {steps!r}")
    for _ in range(int(steps)):
        grown = out.copy()
        for axis in range(out.ndim):
            n = out.shape[axis]
            if n < 2:
                continue
            lo = [slice(None)] * out.ndim
            hi = [slice(None)] * out.ndim
            lo[axis], hi[axis] = slice(0, n - 1), slice(1, n)
            grown[tuple(lo)] |= out[tuple(hi)]
            grown[tuple(hi)] |= out[tuple(lo)]
        out = grown
    return out


def tsdf_to_mesh(
    tsdf: np.ndarray,
    grid: VoxelGrid,
    level: float = 0.0,
    observed: Optional[np.ndarray] = None,
) -> Tuple[np.ndarray, np.ndarray]:
    """Extract the ``level`` iso-surface of a TSDF.

    Args:
        tsdf: ``(X, Y, Z)`` values on ``grid`` (numpy or torch; NaN is treated as 1).
        grid: voxel grid; voxel ``(i, j, k)`` centre = ``origin_m + voxel_size_m * (i, j, k)``.
        level: iso-value (0 for the surface).
        observed: optional ``(X, Y, Z)`` bool; only cells whose 8 corners are
            all observed produce faces.

    Returns:
        ``vertices_m`` ``(V, 3)`` float64 world coordinates (metres) and
        ``faces`` ``(F, 3)`` int64; both empty (shape ``(0, 3)``) when the volume
        has no crossing of ``level`` (never raises for that). Unreferenced
        vertices are removed.
    """
    vol = np.asarray(tsdf.detach().cpu().numpy() if hasattr(tsdf, "detach") else tsdf, dtype=np.float32)
    if vol.ndim != 3 or tuple(vol.shape) != tuple(grid.dims):
        raise ValueError(f"tsdf must have the grid's dims {grid.dims}, got shape {vol.shape}")
    if min(vol.shape) < 2:
        return _empty()
    vol = np.where(np.isnan(vol), np.float32(1.0), vol)
    cell_ok = None
    if observed is not None:
        obs = np.asarray(observed.detach().cpu().numpy() if hasattr(observed, "detach") else observed, dtype=bool)
        if obs.shape != vol.shape:
            raise ValueError(f"observed must have shape {vol.shape}, got {obs.shape}")
        cell_ok = cells_all_observed(obs)
        if not cell_ok.any():
            return _empty()
    vmin, vmax = float(vol.min()), float(vol.max())
    if not (vmin < level < vmax):
        return _empty()
    from skimage.measure import marching_cubes

    try:
        verts, faces, _, _ = marching_cubes(vol, level=level, gradient_direction="ascent")
    except (ValueError, RuntimeError):  # e.g. no surface found
        return _empty()
    faces = faces.astype(np.int64)
    if cell_ok is not None and len(faces):
        # the cell of a triangle: its vertices lie on the edges of one cell; the centroid is inside it
        cell = np.floor(verts[faces].mean(axis=1)).astype(np.int64)
        cell = np.clip(cell, 0, np.asarray(cell_ok.shape) - 1)
        faces = faces[cell_ok[cell[:, 0], cell[:, 1], cell[:, 2]]]
    if len(faces) == 0:
        return _empty()
    used = np.zeros(len(verts), dtype=bool)
    used[faces.reshape(-1)] = True
    remap = np.cumsum(used) - 1
    verts = verts[used].astype(np.float64)
    faces = remap[faces].astype(np.int64)
    vertices_m = np.asarray(grid.origin_m, dtype=np.float64) + grid.voxel_size_m * verts
    return vertices_m, faces
