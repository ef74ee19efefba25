"""Per-scene report pictures, rendered headless by ray casting (:mod:`atlas.evaluation.preview`).

For one scene: the ground-truth mesh, each method's mesh, and each method's
mesh coloured by its error (the distance of every vertex to the nearest GT
point, metres, on a blue - green - yellow - red ramp from 0 to
``2 * threshold_m``; darker red beyond). All images of a scene share one
camera (fitted to the GT mesh, looking down steeply from ``VIEW_DIR``) and a cut-away: faces whose centroid lies
within ``ceiling_cut_m`` of the GT's top are left out, so the ceiling does
not hide the room.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Dict, Mapping, Optional, Tuple

import numpy as np

from atlas.geometry.meshing import tsdf_to_mesh
from atlas.evaluation.metrics import nearest_distances
from atlas.evaluation.preview import preview_camera, render_preview, save_png
from atlas.semantics.labels import NUM_NYU40_LOGITS, label_colors

__all__ = ["error_colors", "gt_picture_mesh", "render_scene_pictures"]

VIEW_DIR = (-0.5, -0.7, 2.0)
_RAMP = np.array([[40, 70, 220], [40, 200, 90], [240, 220, 40], [220, 40, 30]], np.float64)


def error_colors(distances_m: np.ndarray, max_m: float) -> np.ndarray:
    """``(N, 3)`` uint8 colours of distances: 0 blue, ``max_m / 3`` green, ``2 max_m / 3`` yellow, ``max_m`` red.

    Distances beyond ``max_m`` (and ``inf``) are dark red.
    """
    d = np.asarray(distances_m, np.float64).reshape(-1)
    t = np.clip(np.nan_to_num(d / max(max_m, 1e-9), nan=1.0, posinf=1.0), 0, 1) * (len(_RAMP) - 1)
    i = np.minimum(np.floor(t).astype(int), len(_RAMP) - 2)
    f = (t - i)[:, None]
    rgb = _RAMP[i] * (1 - f) + _RAMP[i + 1] * f
    rgb[~(d <= max_m)] = (120, 10, 10)
    return rgb.astype(np.uint8)


def _slug(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "_", name).strip("_").lower() or "method"


def _cut(vertices: np.ndarray, faces: np.ndarray, z_max: Optional[float]) -> np.ndarray:
    faces = np.asarray(faces, np.int64).reshape(-1, 3)
    if z_max is None or len(faces) == 0:
        return faces
    return faces[np.asarray(vertices)[faces][:, :, 2].mean(1) < z_max]


def gt_picture_mesh(gt_mesh: Optional[Mapping[str, np.ndarray]], gt_tsdf: np.ndarray, gt_grid
                    ) -> Tuple[Tuple[np.ndarray, np.ndarray], str]:
    """The surface the GT picture shows and its caption.

    The GT mesh when the scene has one; otherwise the zero level of the depth-fused GT TSDF
    (``gt/tsdf_XX.npz``, meshed where all 8 corners of a cell were observed), so that the
    picture is not blank and its caption says what it is.
    """
    if gt_mesh is not None:
        return (np.asarray(gt_mesh["vertices"]), np.asarray(gt_mesh["faces"])), "ground truth"
    tsdf = np.asarray(gt_tsdf, np.float32)
    v, f = tsdf_to_mesh(tsdf, gt_grid, observed=tsdf < 1)
    if len(f) == 0:
        return (v, f), "ground truth: none (no GT mesh, and the depth-fused GT TSDF has no surface)"
    return (v, f), "ground truth: depth-fused TSDF surface (the scene has no GT mesh)"


def render_scene_pictures(out_dir: "str | Path", scene: str, gt_mesh: Tuple[np.ndarray, np.ndarray],
                          gt_points: np.ndarray, methods: Mapping[str, Tuple[np.ndarray, np.ndarray]],
                          threshold_m: float, width: int = 480, height: int = 360,
                          ceiling_cut_m: float = 0.25, gt_caption: str = "ground truth",
                          labels: Optional[Mapping[str, np.ndarray]] = None,
                          gt_labels: Optional[np.ndarray] = None) -> Dict[str, str]:
    """Write ``<out_dir>/<scene>_gt.png``, ``<scene>_<method>.png`` and ``<scene>_<method>_error.png``.

    Args:
        gt_mesh: ``(vertices (V, 3), faces (F, 3))`` world metres: the GT mesh, or for a scene
            without one the surface of its depth-fused GT TSDF (:func:`gt_picture_mesh`).
        gt_caption: caption of the GT picture (says which surface it shows).
        gt_points: ``(M, 3)`` GT points the errors are measured to.
        methods: ``{name: (vertices, faces)}``.
        labels: ``{name: (V,) NYU40 id per vertex}`` of the methods that label their mesh: each gets
            ``<scene>_<method>_labels.png`` in the class palette (:func:`atlas.semantics.labels.label_colors`).
        gt_labels: the GT mesh's vertex labels: ``<scene>_gt_labels.png`` beside them (the evaluation passes
            0, grey, for the vertices that no frame saw, which the scores leave out).

    Returns:
        ``{caption: file name}`` in display order (paths relative to ``out_dir``).
    """
    out = Path(out_dir)
    gv, gf = np.asarray(gt_mesh[0], np.float64), np.asarray(gt_mesh[1], np.int64)
    ref = gv[np.unique(gf)] if len(gf) else np.concatenate([np.asarray(v) for v, _ in methods.values()] + [gt_points])
    z_cut = float(ref[:, 2].max()) - ceiling_cut_m if len(ref) else None
    camera = preview_camera(ref, width, height, view_dir=VIEW_DIR) if len(ref) else None
    pics: Dict[str, str] = {}

    def _render(name: str, v, f, colors=None) -> None:
        path = out / f"{scene}_{name}.png"
        img = render_preview(v, _cut(v, f, z_cut), colors, width=width, height=height, camera=camera)
        save_png(path, img)
        pics[name] = path.name

    _render("gt", gv, gf)
    for method, (v, f) in methods.items():
        v = np.asarray(v, np.float64).reshape(-1, 3)
        slug = _slug(method)
        _render(slug, v, f)
        err = error_colors(nearest_distances(v, gt_points), 2 * threshold_m) if len(v) else None
        _render(f"{slug}_error", v, f, err)
    captions = {"gt": gt_caption}
    labels = {m: lab for m, lab in (labels or {}).items() if lab is not None and m in methods}
    if labels and gt_labels is not None:
        palette = label_colors(max(NUM_NYU40_LOGITS, int(np.max(gt_labels, initial=0)) + 1,
                                   *[int(np.max(lab, initial=0)) + 1 for lab in labels.values()]))
        _render("gt_labels", gv, gf, palette[np.asarray(gt_labels, np.int64)])
        captions["gt_labels"] = "ground truth: labels (grey: unlabelled, or seen by no frame and not scored)"
        for method, lab in labels.items():
            v, f = methods[method]
            _render(f"{_slug(method)}_labels", np.asarray(v, np.float64).reshape(-1, 3), f,
                    palette[np.asarray(lab, np.int64)])
            captions[f"{_slug(method)}_labels"] = f"{method}: labels"
    for method in methods:
        captions[_slug(method)] = method
        captions[f"{_slug(method)}_error"] = f"{method}: error (0 to {2 * threshold_m:.2f} m)"
    return {captions[k]: p for k, p in pics.items()}
