"""The evaluation run behind ``evaluate.py``: predictions (and baselines) of many scenes, every protocol, reports.

Outputs in ``out_dir`` (all written atomically):

* ``metrics_<protocol>.{json,csv,md}`` per protocol (and ``metrics.{json,csv,md}``
  when one protocol was asked for), each recording the protocol and its parameters;
* ``pictures/<scene>_*.png`` and ``report.md`` (tables + pictures);
* ``baselines/<name>/<scene>.{npz,ply}``: the baselines' reconstructions.

A scene without a prediction stops the run with a message naming the
missing file, unless every protocol asked for scores it worst-case
(``occlusion_mask``).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence

import numpy as np

from atlas.baselines.gt_fusion import fuse_true_depth, save_prediction
from atlas.baselines.mvs import mvs_reconstruct
from atlas.data.prepare import available_gt_sizes
from atlas.geometry.prediction import Prediction
from atlas.runtime.io import DataError
from atlas.evaluation.pictures import gt_picture_mesh, render_scene_pictures
from atlas.evaluation.protocols import Protocol, parse_protocols
from atlas.evaluation.report import write_report, write_report_page
from atlas.evaluation.scene_eval import SceneEvaluator, load_prediction_full

GT_FUSION = "tsdf fusion of true depth"
MVS = "plane-sweep MVS + fusion"
BASELINE_NAMES = {"gt_fusion": GT_FUSION, "mvs": MVS}


def _baseline(name: str, ev: SceneEvaluator, grid, scene_dir: str, mvs_options: Mapping[str, Any]) -> Prediction:
    if name == "gt_fusion":
        return fuse_true_depth(ev, grid)
    if name == "mvs":
        opts = dict(mvs_options)
        return mvs_reconstruct(scene_dir, grid, trunc_vox=ev.trunc_vox, max_depth_m=ev.max_depth_m, **opts)
    raise ValueError(f"unknown baseline {name!r}; known: {', '.join(BASELINE_NAMES)}")


def evaluate_predictions(pred_dir: str, data: str, scenes: Sequence[str], out_dir: str,
                         protocol: "str | Sequence[str]" = "atlas", method: str = "atlas",
                         baselines: Sequence[str] = (), mvs_options: Optional[Mapping[str, Any]] = None,
                         pictures: bool = True, extra_params: Optional[Mapping[str, Any]] = None,
                         trim: bool = True, log: Callable[[str], None] = print,
                         **evaluator_options) -> Dict[str, Dict[str, Dict[str, Dict[str, object]]]]:
    """Score ``<pred_dir>/<scene>.ply`` for every scene and protocol; returns ``{protocol: {method: {scene: scores}}}``.

    Args:
        pred_dir: folder of predictions (``reconstruct.py``'s layout).
        data: folder of prepared scene folders.
        scenes: scene names.
        out_dir: where metrics, pictures and the report go.
        protocol: protocol name(s) (:func:`~atlas.evaluation.protocols.parse_protocols`).
        method: name of the prediction in the tables.
        baselines: ``gt_fusion`` and / or ``mvs``, run on the prediction's grid
            (the GT grid when the prediction has none).
        evaluator_options: passed to :class:`SceneEvaluator` (threshold_m, points, ...;
            ``gt_surface`` defaults to ``"auto"``: the GT mesh where there is one).
    """
    protocols = parse_protocols(protocol)
    if not trim:
        protocols = [Protocol(p.name, False, p.trim_gt, p.occlusion_mask, p.clamp_m, p.missing_is_worst)
                     for p in protocols]
    if not scenes:
        raise DataError(f"{pred_dir}: no scenes to evaluate (no <scene>.ply there and none given)")
    out = Path(out_dir)
    methods = [method] + [BASELINE_NAMES[b] if b in BASELINE_NAMES else b for b in baselines]
    results: Dict[str, Dict[str, Dict[str, Dict[str, object]]]] = {p.name: {m: {} for m in methods} for p in protocols}
    pics: Dict[str, Dict[str, str]] = {}
    params: Dict[str, object] = {}
    notes: List[str] = []
    default_voxel = evaluator_options.pop("voxel_size_m", None)
    evaluator_options.setdefault("gt_surface", "auto")
    for scene in scenes:
        t0 = time.perf_counter()
        scene_dir = str(Path(data) / scene)
        if not Path(scene_dir).is_dir():
            raise DataError(f"{scene_dir}: scene folder does not exist (data={data} holds no prepared scene {scene!r})")
        try:
            pred: Optional[Prediction] = load_prediction_full(pred_dir, scene)
        except DataError as err:
            if "not found" not in str(err) or not all(p.missing_is_worst for p in protocols):
                need = [p.name for p in protocols if not p.missing_is_worst]
                raise DataError(f"{err}; protocol {', '.join(need) or protocols[0].name} needs a prediction for "
                                f"every scene (protocol=occlusion_mask scores a missing one worst-case; "
                                f"scenes= leaves it out)") from None
            pred = None
            notes.append(f"{scene}: {err}; scored worst-case")
            log(f"evaluate: {scene}: {err}; scored worst-case")
        voxel = pred.grid.voxel_size_m if pred is not None and pred.grid is not None else default_voxel
        if voxel is None:
            sizes = available_gt_sizes(scene_dir)
            if not sizes:
                raise DataError(f"{scene_dir}: no prepared ground truth (gt/tsdf_XX.npz); make it with: "
                                f"python -m atlas.data.prepare {scene_dir} overwrite=true")
            voxel = min(sizes)
        ev = SceneEvaluator(scene_dir, voxel, **evaluator_options)
        params = ev.params
        if pred is not None:
            notes.extend(pred.notes)
            for n in pred.notes:
                log(f"evaluate: {n}")
            scores = ev.evaluate_all(pred, protocols)
        else:
            scores = {p.name: ev.worst_case(p) for p in protocols}
        for p in protocols:
            results[p.name][method][scene] = scores[p.name]
        grid = pred.grid if pred is not None and pred.grid is not None else ev.gt_grid
        meshes = {method: (pred.vertices, pred.faces)} if pred is not None else {}
        for b in baselines:
            name = BASELINE_NAMES.get(b, b)
            bp = _baseline(b, ev, grid, scene_dir, mvs_options or {})
            save_prediction(bp, out / "baselines" / b, scene)
            for pname, s in ev.evaluate_all(bp, protocols).items():
                results[pname][name][scene] = s
            meshes[name] = (bp.vertices, bp.faces)
        if pictures:
            gt, gt_caption = gt_picture_mesh(ev.gt_mesh, ev.gt_tsdf, ev.gt_grid)
            if ev.gt_mesh is None:
                notes.append(f"{scene}: pictures/{scene}_gt.png shows the {gt_caption}")
            gt_labels = ev.gt_mesh.get("label") if ev.gt_mesh is not None else None
            labelled = pred is not None and pred.labels is not None  # the label pictures are drawn only then
            if gt_labels is not None and labelled:  # what the scores count: unseen vertices drawn unlabelled (grey)
                gt_labels = np.where(ev.seen_gt_vertices(), np.asarray(gt_labels), 0)
            pics[scene] = {c: f"pictures/{p}" for c, p in render_scene_pictures(
                out / "pictures", scene, gt, ev.gt_points(protocols[0]), meshes, ev.threshold_m,
                gt_caption=gt_caption, labels={method: pred.labels} if pred is not None else None,
                gt_labels=gt_labels).items()}
        first = results[protocols[0].name][method][scene]
        log(f"{scene} [{protocols[0].name}] {method}: " + ", ".join(
            f"{k}={first[k]:.3f}" for k in ("l1", "acc", "comp", "prec", "recall", "fscore"))
            + f" ({time.perf_counter() - t0:.1f} s)")
    base = dict(params, **(extra_params or {}), scenes=len(scenes), methods=methods)
    if "mvs" in baselines:
        base["mvs"] = dict(mvs_options or {})
    if notes:
        base["notes"] = notes
    for p in protocols:
        pp = dict(base, protocol=p.name, trim_pred=p.trim_pred, trim_gt=p.trim_gt, occlusion_mask=p.occlusion_mask,
                  clamp_m=p.clamp_m, missing_is_worst=p.missing_is_worst)
        paths = write_report(str(out), results[p.name], pp, stem=f"metrics_{p.name}")
        if len(protocols) == 1:
            write_report(str(out), results[p.name], pp, stem="metrics")
        log(paths["md"].read_text())
    page_params = {k: v for k, v in base.items() if k not in ("protocol", "notes")}
    page = write_report_page(str(out), results, page_params, pics if pictures else None)
    log(f"evaluate: report {page}")
    return results
