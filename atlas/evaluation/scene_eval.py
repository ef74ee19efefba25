"""Evaluate a reconstruction of one scene against its ground truth (the "atlas" protocol).

* TSDF L1: the predicted TSDF resampled (trilinear) onto the scene's ground
  truth grid of the same voxel size, mean |t - t*| over voxels with t* < 1.
* Mesh: the predicted mesh is trimmed by rendering its depth at the ground
  truth poses and re-fusing it (cuts away fill-in no camera saw); points are
  taken densely on the trimmed surface and on the ground-truth surface (the
  true depth maps back-projected, up to the fusion depth limit) and
  downsampled on a ``point_voxel_m`` grid; Acc = mean distance pred -> GT,
  Comp = GT -> pred, Prec / Recall = fractions under ``threshold_m`` in those
  two directions, F = their harmonic mean.
"""

from __future__ import annotations

from pathlib import Path
from typing import Dict, Optional, Tuple

import numpy as np
import torch

from ..data.placement import resample_gt
from ..geometry.fusion import fuse_depth_tsdf
from ..geometry.grid import VoxelGrid
from ..geometry.meshing import tsdf_to_mesh
from .metrics import downsample_points, mesh_metrics
from .trim import trim_mesh

PROTOCOL = "atlas"


def sample_surface(vertices: np.ndarray, faces: np.ndarray, spacing_m: float = 0.01, seed: int = 0,
                   max_points: int = 2_000_000) -> np.ndarray:
    """Area-weighted random points (N, 3) on a triangle mesh, about one per ``spacing_m**2``; vertices included."""
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if len(faces) == 0:
        return vertices.reshape(-1, 3)
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    n = int(min(max_points, max(1, area.sum() / spacing_m**2)))
    rng = np.random.default_rng(seed)
    tri = rng.choice(len(faces), size=n, p=area / area.sum()) if area.sum() > 0 else rng.integers(0, len(faces), n)
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    pts = (1 - s)[:, None] * a[tri] + (s * (1 - r2))[:, None] * b[tri] + (s * r2)[:, None] * c[tri]
    return np.concatenate([pts, vertices], 0)


def load_depth_frames(scene, frame_step: int = 1) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Depth (T, H, W) metres, depth intrinsics (T, 3, 3) and cam_to_world (T, 4, 4) of a scene."""
    ids = list(scene.frame_ids)[::frame_step]
    depths = np.stack([scene.read_depth(i) for i in ids])
    K = np.repeat(np.asarray(scene.intrinsics_depth, np.float64)[None], len(ids), 0)
    poses = np.stack([scene.read_pose(i) for i in ids])
    return (torch.as_tensor(depths, dtype=torch.float32), torch.as_tensor(K, dtype=torch.float32),
            torch.as_tensor(poses, dtype=torch.float32))


def depth_points(depths: torch.Tensor, intrinsics: torch.Tensor, cam_to_world: torch.Tensor,
                 max_depth_m: float, voxel_m: float) -> np.ndarray:
    """World points of every valid depth pixel (0 < d <= max_depth_m), downsampled on a ``voxel_m`` grid."""
    from ..data.prepare import backproject_depth

    chunks = [downsample_points(backproject_depth(d.numpy(), K.double().numpy(), P.double().numpy(), max_depth_m), voxel_m)
              for d, K, P in zip(depths, intrinsics, cam_to_world)]
    return downsample_points(np.concatenate(chunks, 0), voxel_m) if chunks else np.zeros((0, 3))


class SceneEvaluator:
    """Holds one scene's ground truth (depth frames, GT points, GT volume) for repeated evaluations."""

    def __init__(self, scene_dir: str, voxel_size_m: float, threshold_m: Optional[float] = None,
                 max_depth_m: float = 3.0, trunc_vox: float = 3.0, point_voxel_m: float = 0.02, frame_step: int = 1) -> None:
        from ..data.prepare import load_scene_gt
        from ..data.scene import SceneFolder

        self.scene = SceneFolder(scene_dir)
        self.voxel_size_m = voxel_size_m
        self.threshold_m = threshold_m if threshold_m is not None else 1.5 * voxel_size_m
        self.max_depth_m = max_depth_m
        self.trunc_vox = trunc_vox
        self.point_voxel_m = point_voxel_m
        self.depths, self.K, self.poses = load_depth_frames(self.scene, frame_step)
        self.gt_points = depth_points(self.depths, self.K, self.poses, max_depth_m, point_voxel_m)
        self.gt_grid, self.gt_tsdf, _ = load_scene_gt(scene_dir, voxel_size_m)

    @property
    def params(self) -> Dict[str, float]:
        return {"protocol": PROTOCOL, "threshold_m": self.threshold_m, "point_voxel_m": self.point_voxel_m,
                "max_depth_m": self.max_depth_m, "trunc_vox": self.trunc_vox, "voxel_size_m": self.voxel_size_m}

    def tsdf_l1(self, tsdf: np.ndarray, grid: VoxelGrid) -> float:
        on_gt, _ = resample_gt(grid, tsdf, None, self.gt_grid, np.eye(4))
        observed = self.gt_tsdf < 1
        if not observed.any():
            return float("nan")
        return float(np.abs(on_gt.numpy() - self.gt_tsdf)[observed].mean())

    def mesh_scores(self, vertices: np.ndarray, faces: np.ndarray, grid: VoxelGrid, trim: bool = True) -> Dict[str, float]:
        if trim and len(faces):
            H, W = self.depths.shape[1:]
            vertices, faces = trim_mesh(vertices, faces, self.K, self.poses, H, W, grid,
                                        trunc_vox=self.trunc_vox, max_depth_m=self.max_depth_m)
        pred = downsample_points(sample_surface(vertices, faces, self.point_voxel_m / 2), self.point_voxel_m) \
            if len(vertices) else np.zeros((0, 3))
        return mesh_metrics(pred, self.gt_points, self.threshold_m)

    def evaluate(self, tsdf: np.ndarray, grid: VoxelGrid, vertices: np.ndarray, faces: np.ndarray,
                 trim: bool = True) -> Dict[str, float]:
        scores = {"l1": self.tsdf_l1(tsdf, grid)}
        scores.update(self.mesh_scores(vertices, faces, grid, trim=trim))
        return scores

    def fusion_upper_bound(self, grid: VoxelGrid) -> Dict[str, float]:
        """TSDF fusion of the true depth on ``grid``, evaluated exactly like a prediction."""
        tsdf, weight = fuse_depth_tsdf(self.depths, self.K, self.poses, grid, self.trunc_vox, self.max_depth_m)
        tsdf, weight = tsdf.numpy(), weight.numpy()
        v, f = tsdf_to_mesh(tsdf, grid, observed=weight > 0)
        return self.evaluate(tsdf, grid, v, f)


def load_prediction(pred_dir: str, scene: str) -> Tuple[np.ndarray, VoxelGrid, np.ndarray, np.ndarray]:
    """TSDF, grid and mesh of ``<pred_dir>/<scene>.npz`` / ``.ply`` (as written by reconstruct.py)."""
    from ..io import DataError, load_npz, read_ply

    npz = Path(pred_dir) / f"{scene}.npz"
    ply = Path(pred_dir) / f"{scene}.ply"
    arrays = load_npz(npz)
    for key in ("tsdf", "origin", "voxel_size"):
        if key not in arrays:
            raise DataError(f"{npz}: missing array {key!r}")
    grid = VoxelGrid(tuple(arrays["origin"]), float(arrays["voxel_size"]), arrays["tsdf"].shape)
    mesh = read_ply(ply) if ply.is_file() else None
    if mesh is None:
        raise DataError(f"{ply}: predicted mesh not found")
    return arrays["tsdf"], grid, mesh["vertices"], mesh["faces"]
