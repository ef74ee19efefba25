"""2D depth metrics on hand-made depth maps."""

from __future__ import annotations

import math

import numpy as np
import pytest

from atlas.evaluation.depth_metrics import frame_depth_metrics, scene_depth_metrics, worst_case_depth_scores


def test_hand_made_depth_map():
    gt = np.full((4, 4), 2.0)
    gt[0, 0] = 0.0  # invalid ground truth: ignored
    gt[0, 1] = 12.0  # beyond 10 m: ignored
    pred = np.full((4, 4), 2.0)
    pred[1, :] = 2.5  # 4 pixels 0.5 m too far: ratio 1.25 (not < 1.25)
    pred[2, :2] = 1.0  # 2 pixels at half the depth: ratio 2
    pred[3, :2] = 0.0  # 2 valid pixels without a prediction
    m = frame_depth_metrics(pred, gt)
    # valid: 14 pixels; scored: 12 (6 exact, 4 at +0.5 m, 2 at -1 m)
    assert math.isclose(m["depth_comp"], 12 / 14)
    assert math.isclose(m["abs_diff"], (4 * 0.5 + 2 * 1.0) / 12)
    assert math.isclose(m["abs_rel"], (4 * 0.25 + 2 * 0.5) / 12)
    assert math.isclose(m["sq_rel"], (4 * 0.25 / 2 + 2 * 1.0 / 2) / 12)
    assert math.isclose(m["rmse"], math.sqrt((4 * 0.25 + 2 * 1.0) / 12))
    assert math.isclose(m["delta1"], 6 / 12)  # ratio 1.25 is not < 1.25
    assert math.isclose(m["delta2"], 10 / 12)  # 1.25 < 1.5625; 2 is not
    assert math.isclose(m["delta3"], 10 / 12)  # 1.25**3 = 1.953 < 2: the half-depth pixels fail


def test_delta3_boundary():
    gt = np.full((1, 2), 1.0)
    pred = np.array([[1.95, 2.0]])
    m = frame_depth_metrics(pred, gt)
    assert m["delta3"] == 0.5 and m["delta2"] == 0.0


def test_perfect_and_empty_frames():
    gt = np.random.default_rng(0).uniform(0.5, 5, (6, 8))
    m = frame_depth_metrics(gt.copy(), gt)
    assert m["abs_rel"] == 0 and m["rmse"] == 0 and m["delta1"] == 1 and m["depth_comp"] == 1
    assert frame_depth_metrics(np.zeros((2, 2)), np.zeros((2, 2))) is None  # no valid GT
    assert frame_depth_metrics(np.zeros((2, 2)), np.ones((2, 2))) == {"depth_comp": 0.0}
    with pytest.raises(ValueError, match="shapes"):
        frame_depth_metrics(np.zeros((2, 2)), np.zeros((3, 2)))


def test_scene_average_over_frames():
    gt = np.full((2, 2), 1.0)
    s = scene_depth_metrics([gt * 1.1, gt, np.zeros((2, 2))], [gt, gt, gt])
    assert math.isclose(s["abs_rel"], (0.1 + 0.0) / 2)  # the empty frame has no error terms
    assert math.isclose(s["depth_comp"], 2 / 3)  # but counts for completeness
    w = worst_case_depth_scores()
    assert w["depth_comp"] == 0 and w["delta1"] == 0 and math.isnan(w["abs_rel"])
