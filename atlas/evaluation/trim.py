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

from typing import Dict, List, Optional, Tuple

import numpy as np
import torch

from atlas.geometry.fusion import fuse_depth_tsdf
from atlas.geometry.grid import VoxelGrid
from atlas.geometry.meshing import tsdf_to_mesh
from atlas.geometry.raycast import MeshRaycaster
from atlas.evaluation.depth_metrics import DEPTH_KEYS, frame_depth_metrics

__all__ = ["render_depths", "render_and_refuse", "trim_mesh"]

_CHUNK = 32  # frames rendered / fused at once


def _np64(a) -> np.ndarray:
    return np.asarray(a.detach().cpu() if hasattr(a, "detach") else a, dtype=np.float64)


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
    tsdf, weight, _ = render_and_refuse(vertices, faces, intrinsics, cam_to_world, height, width, grid, trunc_vox,
                                        max_depth_m)
    return tsdf_to_mesh(tsdf.numpy(), grid, level=0.0, observed=(weight > 0).numpy())


def render_and_refuse(vertices: np.ndarray, faces: np.ndarray, intrinsics: torch.Tensor, cam_to_world: torch.Tensor,
                      height: int, width: int, grid: Optional[VoxelGrid], trunc_vox: float, max_depth_m: float,
                      gt_depths: Optional[torch.Tensor] = None):
    """Render a mesh at every pose; optionally re-fuse the renders on ``grid`` and score them against ``gt_depths``.

    Streams ``_CHUNK`` frames at a time, so memory holds one chunk of renders.

    Returns:
        ``(tsdf (X, Y, Z) or None, weight or None, depth scores dict or None)``.
    """
    caster = MeshRaycaster(np.asarray(vertices, np.float64), np.asarray(faces, np.int64))
    K = _np64(intrinsics).reshape(-1, 3, 3)
    P = _np64(cam_to_world).reshape(-1, 4, 4)
    if len(K) == 1 and len(P) > 1:
        K = np.repeat(K, len(P), axis=0)
    tsdf_sum = weight = None
    preds: List[np.ndarray] = []
    gts: List[np.ndarray] = []
    depth_frames: Dict[str, float] = {}
    for start in range(0, len(P), _CHUNK):
        idx = range(start, min(len(P), start + _CHUNK))
        rendered = np.stack([caster.cast(K[t], P[t], height, width)["depth"] for t in idx])
        if gt_depths is not None:
            preds.extend(rendered)
            gts.extend(gt_depths[start:start + len(idx)].numpy())
        if grid is not None:
            t, w = fuse_depth_tsdf(torch.from_numpy(rendered), torch.from_numpy(K[start:idx.stop]),
                                   torch.from_numpy(P[start:idx.stop]), grid, trunc_vox, max_depth_m)
            s = torch.where(w > 0, t * w, torch.zeros_like(t))
            tsdf_sum = s if tsdf_sum is None else tsdf_sum + s
            weight = w if weight is None else weight + w
        if gt_depths is not None and len(preds) >= 4 * _CHUNK:  # fold scores in as we go: bounded memory
            depth_frames = _merge_depth(depth_frames, preds, gts)
            preds, gts = [], []
    if gt_depths is not None and preds:
        depth_frames = _merge_depth(depth_frames, preds, gts)
    depth_scores = {k: v for k, v in depth_frames.items() if not k.startswith("_")} if gt_depths is not None else None
    if grid is None:
        return None, None, depth_scores
    tsdf = torch.where(weight > 0, tsdf_sum / weight.clamp_min(1), torch.ones_like(tsdf_sum))
    return tsdf, weight, depth_scores


def _merge_depth(acc: Dict[str, float], preds, gts) -> Dict[str, float]:
    """Running frame-weighted means of :func:`scene_depth_metrics` over batches of frames."""
    acc = dict(acc)
    for p, g in zip(preds, gts):
        m = frame_depth_metrics(p, g)
        if m is None:
            continue
        for k, v in m.items():
            n = acc.get(f"_n_{k}", 0)
            acc[k] = (acc.get(k, 0.0) * n + v) / (n + 1)
            acc[f"_n_{k}"] = n + 1
    for k in DEPTH_KEYS:
        acc.setdefault(k, float("nan"))
    return acc
