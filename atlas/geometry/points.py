"""World points that pinhole cameras see: their frustums, and the pixels of a depth map.

Conventions (SPEC §2, :mod:`atlas.geometry.projection`): world frame metric, Z up;
``cam_to_world`` (4, 4) maps an OpenCV camera (x right, y down, z forward) to
the world; ``K`` is the 3x3 intrinsics of the image; integer pixel coordinates
are pixel centres.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

__all__ = ["frustum_points", "backproject_depth", "seen_in_depth"]


def frustum_points(intrinsics: np.ndarray, cam_to_world: np.ndarray, width: int, height: int,
                   depths_m: Sequence[float]) -> np.ndarray:
    """World points (T * len(depths) * 9, 3) on each camera's frustum (corners, edge midpoints, centre).

    ``intrinsics`` (T, 3, 3) and ``cam_to_world`` (T, 4, 4); the points lie at camera
    depth ``z = d`` for each ``d`` of ``depths_m`` (metres), at the pixel positions
    ``0, width / 2, width`` x ``0, height / 2, height``.
    """
    us = np.array([0, width / 2, width, 0, width / 2, width, 0, width / 2, width], dtype=np.float64)
    vs = np.array([0, 0, 0, height / 2, height / 2, height / 2, height, height, height], dtype=np.float64)
    pts = []
    for K, T in zip(np.asarray(intrinsics, np.float64), np.asarray(cam_to_world, np.float64)):
        rays = np.linalg.inv(K) @ np.stack([us, vs, np.ones_like(us)])  # (3, 9), z = 1
        for d in depths_m:
            cam = rays * d
            pts.append((T[:3, :3] @ cam).T + T[:3, 3])
    return np.concatenate(pts, 0)


def backproject_depth(depth: np.ndarray, K: np.ndarray, cam_to_world: np.ndarray, max_depth_m: float,
                      stride: int = 1) -> np.ndarray:
    """World points (N, 3) metres of the valid pixels (0 < d <= max_depth_m) of one depth map.

    Pixel ``(u, v)`` (integer column, row) is the point ``d * K^-1 (u, v, 1)`` in the
    OpenCV camera; only every ``stride``-th row and column is used.
    """
    d = depth[::stride, ::stride].astype(np.float64)
    v, u = np.mgrid[0 : depth.shape[0] : stride, 0 : depth.shape[1] : stride]
    ok = np.isfinite(d) & (d > 0) & (d <= max_depth_m)
    d, u, v = d[ok], u[ok].astype(np.float64), v[ok].astype(np.float64)
    Kinv = np.linalg.inv(K)
    cam = np.stack([u, v, np.ones_like(u)], 1) @ Kinv.T * d[:, None]
    return cam @ cam_to_world[:3, :3].T + cam_to_world[:3, 3]


def seen_in_depth(points: np.ndarray, depths: np.ndarray, intrinsics: np.ndarray, cam_to_world: np.ndarray,
                  max_depth_m: float, tol_m: float = 0.05) -> np.ndarray:
    """``(N,)`` bool: some frame's depth map saw each world point.

    A point is seen in frame ``t`` when it lies in front of the camera, its projection
    (:func:`atlas.geometry.projection.project_points`) falls on a pixel inside the image
    (:func:`~atlas.geometry.projection.nearest_pixel`, the convention of :func:`backproject_depth`),
    and that pixel's depth ``d`` is valid (``0 < d <= max_depth_m``) and within ``tol_m`` of the
    point's own depth ``z``. A point behind a nearer surface, outside every frustum or beyond the
    depth range is not seen.

    Args:
        points: (N, 3) world points, metres.
        depths: (T, H, W) depth maps, metres (0 = invalid).
        intrinsics: (T, 3, 3) or (3, 3) depth intrinsics.
        cam_to_world: (T, 4, 4) camera-to-world poses (OpenCV camera: x right, y down, z forward).
        max_depth_m: depths beyond this are invalid.
        tol_m: largest ``|d - z|`` at which the pixel sees the point.
    """
    import torch

    from atlas.geometry.projection import nearest_pixel, project_points

    pts = torch.as_tensor(np.asarray(points, np.float64).reshape(-1, 3))
    depths = np.asarray(depths)
    if depths.ndim != 3:
        raise ValueError(f"seen_in_depth: depths must be (T, H, W), got shape {depths.shape}")
    T, H, W = depths.shape
    K = np.asarray(intrinsics, np.float64)
    K = np.broadcast_to(K, (T, 3, 3)) if K.ndim == 2 else K
    poses = np.asarray(cam_to_world, np.float64)
    if K.shape != (T, 3, 3) or poses.shape != (T, 4, 4):
        raise ValueError(f"seen_in_depth: {T} depth maps need (T, 3, 3) intrinsics and (T, 4, 4) poses, "
                         f"got {K.shape} and {poses.shape}")
    seen = np.zeros(len(pts), bool)
    for t in range(T):  # one frame at a time: (N, 2) pixels, not (T, N, 2)
        uv, z = project_points(pts, torch.tensor(K[t]), torch.tensor(poses[t]))
        px = nearest_pixel(uv).numpy()
        z = z.numpy()
        u, v = px[:, 0], px[:, 1]
        idx = np.nonzero((z > 1e-6) & (u >= 0) & (u < W) & (v >= 0) & (v < H))[0]
        d = depths[t][v[idx], u[idx]].astype(np.float64)
        ok = np.isfinite(d) & (d > 0) & (d <= max_depth_m) & (np.abs(d - z[idx]) <= tol_m)
        seen[idx[ok]] = True
    return seen
