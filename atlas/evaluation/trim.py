"""The "atlas" trimming protocol (SPEC §8): keep only what the cameras saw.

The predicted mesh is rendered to depth at the ground-truth poses, the depth
maps are fused into a TSDF (same truncation and depth cut-off as the ground
truth) and the fused TSDF is meshed again, only in cells whose 8 corners were
observed. Geometry no camera saw (fill-in behind walls, outside the views)
disappears. Note the re-meshed result is the fused view-dependent surface, so
thin structures become double-walled where seen from both sides (the
unfairness against single-walled GT noted by the authors); name the protocol
with every number.
"""

from __future__ import annotations

from typing import Tuple

import numpy as np
import torch

from ..geometry.fusion import fuse_depth_tsdf
from ..geometry.grid import VoxelGrid
from ..geometry.meshing import tsdf_to_mesh
from ..geometry.raycast import MeshRaycaster

__all__ = ["render_depths", "trim_mesh"]


def render_depths(vertices: np.ndarray, faces: np.ndarray, intrinsics, cam_to_world, height: int, width: int) -> np.ndarray:
    """``(T, H, W)`` float32 camera-z depth (metres, 0 = no hit) of a mesh at each pose.

    ``intrinsics`` ``(T, 3, 3)`` K of the rendered image, ``cam_to_world``
    ``(T, 4, 4)`` OpenCV camera to world; ``vertices`` ``(V, 3)`` world metres.
    """
    K = np.asarray(intrinsics.detach().cpu() if hasattr(intrinsics, "detach") else intrinsics, dtype=np.float64)
    P = np.asarray(cam_to_world.detach().cpu() if hasattr(cam_to_world, "detach") else cam_to_world, dtype=np.float64)
    K = K.reshape(-1, 3, 3)
    P = P.reshape(-1, 4, 4)
    if len(K) == 1 and len(P) > 1:
        K = np.repeat(K, len(P), axis=0)
    caster = MeshRaycaster(np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64))
    out = np.zeros((len(P), int(height), int(width)), np.float32)
    for t in range(len(P)):
        out[t] = caster.cast(K[t], P[t], int(height), int(width))["depth"]
    return out


def trim_mesh(
    vertices: np.ndarray,
    faces: np.ndarray,
    intrinsics,
    cam_to_world,
    height: int,
    width: int,
    grid: VoxelGrid,
    trunc_vox: float = 3.0,
    max_depth_m: float = 3.0,
) -> Tuple[np.ndarray, np.ndarray]:
    """Trim a mesh to the part the cameras observed ("atlas" protocol).

    Args:
        vertices: ``(V, 3)`` world coordinates, metres; faces: ``(F, 3)`` indices.
        intrinsics: ``(T, 3, 3)`` K of ``height x width`` images (numpy or torch).
        cam_to_world: ``(T, 4, 4)`` OpenCV camera to world (the GT poses).
        height, width: rendered image size, pixels.
        grid: voxel grid of the re-fusion (e.g. the GT grid at 4 cm).
        trunc_vox, max_depth_m: as for the ground-truth fusion.

    Returns:
        ``(vertices (V', 3) float64 world metres, faces (F', 3) int64)``; empty
        arrays when nothing was seen.
    """
    vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if len(faces) == 0:
        return np.zeros((0, 3), np.float64), np.zeros((0, 3), np.int64)
    depths = render_depths(vertices, faces, intrinsics, cam_to_world, height, width)
    K = torch.as_tensor(np.asarray(intrinsics.detach().cpu() if hasattr(intrinsics, "detach") else intrinsics)).double()
    P = torch.as_tensor(np.asarray(cam_to_world.detach().cpu() if hasattr(cam_to_world, "detach") else cam_to_world)).double()
    tsdf, weight = fuse_depth_tsdf(torch.from_numpy(depths), K, P.reshape(-1, 4, 4), grid, trunc_vox, max_depth_m)
    return tsdf_to_mesh(tsdf.numpy(), grid, level=0.0, observed=(weight > 0).numpy())
