"""Semantic label transfer and IoU on a known labelling."""

from __future__ import annotations

import math

import numpy as np

from atlas.evaluation.report import mean_scores
from atlas.evaluation.semantic import confusion_matrix, iou_from_confusion, semantic_scores, transfer_labels


def test_known_labelling_iou():
    # GT: 4 wall (1), 4 floor (2), 2 unlabelled (0, ignored)
    gt = np.array([1, 1, 1, 1, 2, 2, 2, 2, 0, 0])
    pred = np.array([1, 1, 1, 2, 2, 2, 5, 5, 1, 2])
    s = semantic_scores(gt, pred)
    # wall: TP 3, FN 1, FP 0 -> 3/4; floor: TP 2, FN 2 (two predicted chair), FP 1 -> 2/5; chair: TP 0, FP 2 -> 0
    assert math.isclose(s["iou_nyu40"]["wall"], 3 / 4)
    assert math.isclose(s["iou_nyu40"]["floor"], 2 / 5)
    assert s["iou_nyu40"]["chair"] == 0.0
    assert math.isnan(s["iou_nyu40"]["bed"])  # absent from both: not averaged
    assert math.isclose(s["miou_nyu40"], (3 / 4 + 2 / 5 + 0) / 3)
    assert math.isclose(s["miou_scannet20"], (3 / 4 + 2 / 5 + 0) / 3)  # all three are benchmark classes


def test_scannet20_ignores_other_gt_classes_and_counts_other_predictions_wrong():
    gt = np.array([1, 1, 22, 22])  # ceiling (22) is not a ScanNet-20 class
    pred = np.array([1, 22, 1, 1])  # a wall vertex predicted as ceiling
    s = semantic_scores(gt, pred)
    assert math.isclose(s["iou_scannet20"]["wall"], 1 / 2)  # TP 1, FN 1 (ceiling counts as "other")
    assert math.isclose(s["miou_scannet20"], 1 / 2)
    # NYU40: wall TP 1, FN 1, FP 2 -> 1/4; ceiling TP 0 -> 0
    assert math.isclose(s["miou_nyu40"], (1 / 4 + 0) / 2)


def test_confusion_against_naive_counting():
    rng = np.random.default_rng(0)
    gt, pred = rng.integers(0, 41, 500), rng.integers(0, 41, 500)
    ids = [1, 2, 3, 7]
    conf = confusion_matrix(gt, pred, ids)
    for r, g in enumerate(ids):
        for c, p in enumerate(ids):
            assert conf[r, c] == np.sum((gt == g) & (pred == p))
        assert conf[r, -1] == np.sum((gt == g) & ~np.isin(pred, ids))
    iou = iou_from_confusion(conf)
    for r, g in enumerate(ids):
        keep = np.isin(gt, ids)
        tp = np.sum((gt == g) & (pred == g))
        union = np.sum(keep & ((gt == g) | (pred == g)))
        assert math.isclose(iou[r], tp / union)


def test_transfer_by_nearest_vertex_and_dataset_miou():
    pv = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    gv = np.array([[0.1, 0, 0], [0.9, 0, 0], [0.4, 0, 0]])
    assert transfer_labels(pv, np.array([3, 4]), gv).tolist() == [3, 4, 3]
    assert transfer_labels(np.zeros((0, 3)), np.zeros(0), gv).tolist() == [0, 0, 0]
    # dataset mIoU sums the confusions: scene a (wall right), scene b (wall wrong)
    a = semantic_scores(np.array([1, 1]), np.array([1, 1]))
    b = semantic_scores(np.array([1, 1]), np.array([2, 2]))
    m = mean_scores({"a": a, "b": b})
    # wall: TP 2, FN 2 -> 1/2; floor: FP 2 -> 0
    assert math.isclose(m["miou_nyu40"], (0.5 + 0.0) / 2)
