"""The upper bound: TSDF fusion of the scene's true depth maps, meshed like a prediction."""

from __future__ import annotations

from pathlib import Path
from typing import Tuple

import numpy as np

from atlas.geometry.fusion import fuse_depth_tsdf
from atlas.geometry.grid import VoxelGrid, grid_to_arrays
from atlas.geometry.meshing import tsdf_to_mesh
from atlas.geometry.prediction import Prediction
from atlas.runtime.io import save_npz_atomic, write_ply

__all__ = ["fuse_true_depth", "save_prediction"]


def fuse_true_depth(evaluator, grid: VoxelGrid):
    """Fuse the true depth of ``evaluator``'s frames on ``grid``.

    Args:
        evaluator: a :class:`~atlas.evaluation.scene_eval.SceneEvaluator` (its
            depth maps, depth intrinsics, GT poses, truncation and depth cut-off are used).
        grid: the voxel grid (world metres) to fuse on.

    Returns:
        a :class:`~atlas.geometry.prediction.Prediction` with the fused TSDF
        and the mesh of the cells whose 8 corners were all observed.
    """
    tsdf, weight = fuse_depth_tsdf(evaluator.depths, evaluator.K, evaluator.poses, grid, evaluator.trunc_vox,
                                   evaluator.max_depth_m)
    tsdf, weight = tsdf.numpy(), weight.numpy()
    v, f = tsdf_to_mesh(tsdf, grid, observed=weight > 0)
    return Prediction(v, f, tsdf=tsdf, grid=grid, source="tsdf fusion of true depth")


def save_prediction(pred, out_dir: "str | Path", scene: str) -> Tuple[Path, Path]:
    """Write a prediction as ``<out_dir>/<scene>.npz`` and ``.ply``, atomically.

    The ``.npz`` holds ``tsdf`` and the grid in the one schema of predictions and ground truth
    (:func:`atlas.geometry.grid.grid_to_arrays`, with the old key names too, as ``reconstruct.py`` writes).
    """
    out = Path(out_dir)
    npz, ply = out / f"{scene}.npz", out / f"{scene}.ply"
    save_npz_atomic(npz, {"tsdf": np.asarray(pred.tsdf, np.float32), **grid_to_arrays(pred.grid, legacy=True)})
    props = None if pred.labels is None else {"label": np.asarray(pred.labels, np.uint16)}
    write_ply(ply, pred.vertices, pred.faces, vertex_properties=props)
    return npz, ply
