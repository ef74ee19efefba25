"""3D reconstruction metrics of the paper's Table 1 (SPEC §8).

* :func:`tsdf_l1`: mean ``|t - t*|`` over the voxels observed in the ground
  truth (``t* < 1``).
* :func:`mesh_metrics`: on point sets (mesh vertices after 2 cm voxel
  downsampling, :func:`downsample_points`):

  - Acc  = mean distance from each predicted point to the nearest GT point,
  - Comp = mean distance from each GT point to the nearest predicted point,
  - Prec = fraction of predicted points closer than the threshold to the GT,
  - Recall = fraction of GT points closer than the threshold to the prediction,
  - F = harmonic mean of Prec and Recall (0 when both are 0).

  The authors' release computed Prec and Recall the other way round; here
  they follow the definitions above. Distances are in metres, Euclidean,
  unclamped unless ``clamp_m`` is given (later work clamps them at 1 m so that
  a few far outliers do not dominate the means); "closer than" is strict
  (``d < threshold``).
"""

from __future__ import annotations

from typing import Dict, Optional

import numpy as np

__all__ = ["tsdf_l1", "downsample_points", "mesh_metrics", "nearest_distances", "kd_tree", "worst_case_mesh_scores"]


def _np(a) -> np.ndarray:
    if hasattr(a, "detach"):
        a = a.detach().cpu().numpy()
    return np.asarray(a)


def tsdf_l1(pred, gt) -> float:
    """Mean absolute TSDF error over GT-observed voxels.

    Args:
        pred: ``(X, Y, Z)`` predicted TSDF (numpy or torch), same grid as ``gt``.
        gt: ``(X, Y, Z)`` ground-truth TSDF, 1 where unobserved.

    Returns:
        ``mean(|pred - gt|)`` over voxels with ``gt < 1``; ``nan`` if there are none.
    """
    p = _np(pred).astype(np.float64)
    g = _np(gt).astype(np.float64)
    if p.shape != g.shape:
        raise ValueError(f"tsdf_l1: shapes differ, pred {p.shape} vs gt {g.shape}")
    m = g < 1
    if not m.any():
        return float("nan")
    return float(np.abs(p[m] - g[m]).mean())


def downsample_points(points, voxel_m: float = 0.02) -> np.ndarray:
    """One point per occupied ``voxel_m`` cube: the mean of the points inside it.

    Args:
        points: ``(N, 3)`` world coordinates, metres.
        voxel_m: cube edge, metres (cubes aligned to multiples of ``voxel_m``).

    Returns:
        ``(M, 3)`` float64, ``M <=`` N, ordered by cube index.
    """
    pts = _np(points).astype(np.float64).reshape(-1, 3)
    if len(pts) == 0:
        return np.zeros((0, 3), np.float64)
    if not voxel_m > 0:
        raise ValueError(f"voxel_m must be positive, got {voxel_m}")
    key = np.floor(pts / voxel_m).astype(np.int64)
    key -= key.min(axis=0)
    span = key.max(axis=0) + 1
    if np.prod(span.astype(np.float64)) < 2**62:
        lin = (key[:, 0] * span[1] + key[:, 1]) * span[2] + key[:, 2]
        _, inv = np.unique(lin, return_inverse=True)
    else:  # pragma: no cover - absurdly large extents
        _, inv = np.unique(key, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    n = inv.max() + 1
    cnt = np.bincount(inv, minlength=n).astype(np.float64)
    out = np.stack([np.bincount(inv, weights=pts[:, a], minlength=n) for a in range(3)], axis=1)
    return out / cnt[:, None]


def kd_tree(points: np.ndarray):
    """A scipy ``cKDTree`` of ``(N, 3)`` points, built as :func:`nearest_distances` explains."""
    from scipy.spatial import cKDTree

    return cKDTree(points, balanced_tree=False, compact_nodes=False)


def nearest_distances(query, reference) -> np.ndarray:
    """``(N,)`` float64 Euclidean distance (metres) from each query point to the nearest reference point.

    KD-tree (scipy ``cKDTree``); ``inf`` for every query point when ``reference`` is empty.
    The tree is built without shrinking its cells to the data
    (``compact_nodes=False``, ``balanced_tree=False``): for query points
    metres away from a surface-like reference set (unseen GT against a
    trimmed prediction) that was 10-18x faster here, at equal speed for near points.
    """
    q = _np(query).astype(np.float64).reshape(-1, 3)
    r = _np(reference).astype(np.float64).reshape(-1, 3)
    if len(r) == 0:
        return np.full(len(q), np.inf)
    if len(q) == 0:
        return np.zeros(0)
    d, _ = kd_tree(r).query(q, k=1, workers=-1)
    return np.asarray(d, dtype=np.float64)


def worst_case_mesh_scores(clamp_m: Optional[float] = None) -> Dict[str, float]:
    """The scores of an empty (or missing) prediction: no match, distances ``inf`` (or ``clamp_m``)."""
    far = float("inf") if clamp_m is None else float(clamp_m)
    return {"acc": far, "comp": far, "prec": 0.0, "recall": 0.0, "fscore": 0.0}


def mesh_metrics(pred_points, gt_points, threshold_m: float = 0.05, clamp_m: Optional[float] = None) -> Dict[str, float]:
    """Accuracy, completeness, precision, recall and F-score between point sets.

    Args:
        pred_points: ``(N, 3)`` predicted points, world metres.
        gt_points: ``(M, 3)`` ground-truth points, world metres.
        threshold_m: distance under which a point counts as matched (5 cm in the paper).
        clamp_m: optional cap on every nearest-neighbour distance before the
            means (1 m in later work); precision and recall are unaffected.

    Returns:
        ``{"acc", "comp", "prec", "recall", "fscore"}`` as floats. If either set
        is empty, a distance from or to it is undefined: ``acc`` and ``comp``
        are ``inf`` (``clamp_m`` when given) and ``prec``, ``recall``, ``fscore`` are 0.
    """
    pred = _np(pred_points).astype(np.float64).reshape(-1, 3)
    gt = _np(gt_points).astype(np.float64).reshape(-1, 3)
    if len(pred) == 0 or len(gt) == 0:
        return worst_case_mesh_scores(clamp_m)
    d_pred_to_gt = nearest_distances(pred, gt)
    d_gt_to_pred = nearest_distances(gt, pred)
    prec = float(np.mean(d_pred_to_gt < threshold_m))
    recall = float(np.mean(d_gt_to_pred < threshold_m))
    f = 0.0 if prec + recall == 0 else 2 * prec * recall / (prec + recall)
    if clamp_m is not None:
        d_pred_to_gt = np.minimum(d_pred_to_gt, clamp_m)
        d_gt_to_pred = np.minimum(d_gt_to_pred, clamp_m)
    return {
        "acc": float(np.mean(d_pred_to_gt)),
        "comp": float(np.mean(d_gt_to_pred)),
        "prec": prec,
        "recall": recall,
        "fscore": float(f),
    }
