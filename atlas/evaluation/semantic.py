"""Semantic metrics on meshes: label transfer by nearest neighbour, per-class IoU and mIoU.

Predicted vertex labels (NYU40 ids, 0 = unlabelled) are transferred to each
ground-truth vertex from its nearest predicted vertex (KD-tree, Euclidean,
world metres); IoU is then computed over the ground-truth vertices, as the
paper describes (SPEC §8; its release never computed it). The scene evaluator
passes only the GT vertices that the frames' true depth saw
(:meth:`atlas.evaluation.scene_eval.SceneEvaluator.seen_gt_vertices`): a ScanNet
GT mesh holds nothing else, a synthetic room's mesh the whole room.

Two label sets:

* ``nyu40``: the 40 NYU40 classes (ids 1..40); GT vertices labelled 0 are ignored.
* ``scannet20``: the ScanNet-20 benchmark classes (``SCANNET20_IDS``); GT
  vertices of any other class are ignored, a predicted label outside the
  benchmark counts as wrong for the GT class.

For class ``c``: ``IoU = TP / (TP + FP + FN)`` over the non-ignored GT vertices.
mIoU is the mean over the classes with ``TP + FP + FN > 0``. Over several
scenes, :func:`iou_from_confusion` of the summed confusion matrices gives the
dataset IoU (as the ScanNet benchmark does).
"""

from __future__ import annotations

from typing import Dict, List, Sequence

import numpy as np

from atlas.semantics.labels import NYU40_CLASSES, SCANNET20_IDS
from atlas.evaluation.metrics import kd_tree

__all__ = ["LABEL_SETS", "transfer_labels", "confusion_matrix", "iou_from_confusion", "semantic_scores"]

#: label set name -> the NYU40 ids it evaluates, in order
LABEL_SETS: Dict[str, List[int]] = {"nyu40": list(range(1, 41)), "scannet20": list(SCANNET20_IDS)}


def transfer_labels(pred_vertices: np.ndarray, pred_labels: np.ndarray, gt_vertices: np.ndarray) -> np.ndarray:
    """``(M,)`` int64: the label of the nearest predicted vertex for each of the ``(M, 3)`` GT vertices.

    An empty prediction gives 0 (unlabelled) everywhere.
    """
    pv = np.asarray(pred_vertices, dtype=np.float64).reshape(-1, 3)
    pl = np.asarray(pred_labels).reshape(-1).astype(np.int64)
    gv = np.asarray(gt_vertices, dtype=np.float64).reshape(-1, 3)
    if len(pl) != len(pv):
        raise ValueError(f"transfer_labels: {len(pv)} predicted vertices but {len(pl)} labels")
    if len(pv) == 0:
        return np.zeros(len(gv), np.int64)
    _, idx = kd_tree(pv).query(gv, k=1, workers=-1)
    return pl[idx]


def confusion_matrix(gt_labels: np.ndarray, pred_labels: np.ndarray, class_ids: Sequence[int]) -> np.ndarray:
    """``(C, C + 1)`` int64 counts: row = GT class index, column = predicted class index.

    Only GT labels in ``class_ids`` are counted (the rest is ignored); a
    predicted label outside ``class_ids`` falls in the last column ("other").
    """
    ids = np.asarray(class_ids, dtype=np.int64)
    C = len(ids)
    lut_size = int(max(ids.max(), np.max(gt_labels, initial=0), np.max(pred_labels, initial=0))) + 1
    lut = np.full(lut_size, -1, np.int64)
    lut[ids] = np.arange(C)
    g = lut[np.asarray(gt_labels, dtype=np.int64).reshape(-1)]
    p = lut[np.asarray(pred_labels, dtype=np.int64).reshape(-1)]
    p = np.where(p < 0, C, p)
    keep = g >= 0
    return np.bincount(g[keep] * (C + 1) + p[keep], minlength=C * (C + 1)).reshape(C, C + 1)


def iou_from_confusion(conf: np.ndarray) -> np.ndarray:
    """``(C,)`` float64 IoU per class from a :func:`confusion_matrix`; NaN where ``TP + FP + FN = 0``."""
    conf = np.asarray(conf, dtype=np.float64)
    C = conf.shape[0]
    tp = np.diag(conf[:, :C])
    fn = conf.sum(1) - tp
    fp = conf[:, :C].sum(0) - tp
    den = tp + fp + fn
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, tp / np.where(den > 0, den, 1), np.nan)


def semantic_scores(gt_labels: np.ndarray, transferred: np.ndarray) -> Dict[str, object]:
    """mIoU for every label set, per-class IoU and the confusion matrices (for dataset totals).

    Returns ``{"miou_nyu40": float, "miou_scannet20": float, "iou_nyu40": {class: IoU},
    "iou_scannet20": {...}, "confusion_nyu40": list, "confusion_scannet20": list}``
    (IoU values NaN for classes absent from both GT and prediction).
    """
    out: Dict[str, object] = {}
    for name, ids in LABEL_SETS.items():
        conf = confusion_matrix(gt_labels, transferred, ids)
        iou = iou_from_confusion(conf)
        out[f"miou_{name}"] = float(np.nanmean(iou)) if np.isfinite(iou).any() else float("nan")
        out[f"iou_{name}"] = {NYU40_CLASSES[i]: float(v) for i, v in zip(ids, iou)}
        out[f"confusion_{name}"] = conf.tolist()
    return out
