"""2D depth metrics of the paper's Table 1 (SPEC §8), on depth rendered from a mesh.

For one frame with ground-truth depth ``g`` and predicted depth ``p`` (both
``(H, W)``, metres along the camera z axis, 0 = none), a pixel is *valid* when
``0 < g < max_gt_depth_m`` (10 m) and *scored* when it is valid and ``p > 0``.
Over the scored pixels:

* AbsRel = mean ``|p - g| / g``,  AbsDiff = mean ``|p - g|`` (metres),
* SqRel = mean ``(p - g)^2 / g`` (metres),  RMSE = ``sqrt(mean (p - g)^2)`` (metres),
* delta<1.25^i = fraction with ``max(p / g, g / p) < 1.25^i`` for i = 1, 2, 3,
* Comp = scored / valid pixels (the fraction of valid pixels with a prediction).

A scene's value is the mean over its frames (frames with no scored pixel
count only towards Comp, with 0); this is how the release averaged them.
"""

from __future__ import annotations

from typing import Dict, Iterable, Optional

import numpy as np

__all__ = ["DEPTH_KEYS", "frame_depth_metrics", "scene_depth_metrics", "worst_case_depth_scores"]

DEPTH_KEYS = ["abs_rel", "abs_diff", "sq_rel", "rmse", "delta1", "delta2", "delta3", "depth_comp"]


def frame_depth_metrics(pred: np.ndarray, gt: np.ndarray, max_gt_depth_m: float = 10.0) -> Optional[Dict[str, float]]:
    """Metrics of one ``(H, W)`` depth map against its ground truth (see the module docstring).

    Returns None when the frame has no valid ground-truth pixel; when it has
    valid pixels but no prediction on them, only ``depth_comp`` (= 0) is given.
    """
    p = np.asarray(pred, dtype=np.float64)
    g = np.asarray(gt, dtype=np.float64)
    if p.shape != g.shape:
        raise ValueError(f"frame_depth_metrics: shapes differ, pred {p.shape} vs gt {g.shape}")
    valid = np.isfinite(g) & (g > 0) & (g < max_gt_depth_m)
    n_valid = int(valid.sum())
    if n_valid == 0:
        return None
    scored = valid & np.isfinite(p) & (p > 0)
    n = int(scored.sum())
    out: Dict[str, float] = {"depth_comp": n / n_valid}
    if n == 0:
        return out
    ps, gs = p[scored], g[scored]
    err = ps - gs
    ratio = np.maximum(ps / gs, gs / ps)
    out.update(
        abs_rel=float(np.mean(np.abs(err) / gs)),
        abs_diff=float(np.mean(np.abs(err))),
        sq_rel=float(np.mean(err**2 / gs)),
        rmse=float(np.sqrt(np.mean(err**2))),
        delta1=float(np.mean(ratio < 1.25)),
        delta2=float(np.mean(ratio < 1.25**2)),
        delta3=float(np.mean(ratio < 1.25**3)),
    )
    return out


def scene_depth_metrics(preds: Iterable[np.ndarray], gts: Iterable[np.ndarray], max_gt_depth_m: float = 10.0) -> Dict[str, float]:
    """Frame-averaged depth metrics of a sequence of ``(H, W)`` predicted / GT depth pairs.

    Error metrics average over the frames that have scored pixels; ``depth_comp``
    over all frames with valid ground truth. Keys without any frame are NaN.
    """
    sums = {k: 0.0 for k in DEPTH_KEYS}
    counts = {k: 0 for k in DEPTH_KEYS}
    for p, g in zip(preds, gts):
        m = frame_depth_metrics(p, g, max_gt_depth_m)
        if m is None:
            continue
        for k, v in m.items():
            sums[k] += v
            counts[k] += 1
    return {k: (sums[k] / counts[k] if counts[k] else float("nan")) for k in DEPTH_KEYS}


def worst_case_depth_scores() -> Dict[str, float]:
    """Depth scores of a missing prediction: nothing rendered (Comp 0, deltas 0, errors undefined = NaN)."""
    out = {k: float("nan") for k in DEPTH_KEYS}
    out.update(delta1=0.0, delta2=0.0, delta3=0.0, depth_comp=0.0)
    return out
