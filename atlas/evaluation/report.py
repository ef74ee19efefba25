"""Tables of per-scene metrics: JSON, CSV and markdown in the paper's column order (SPEC §8).

3D columns: L1, Acc, Comp, Prec, Recall, F (distances in metres). 2D columns:
AbsRel, AbsDiff, SqRel, RMSE, delta<1.25, delta<1.25^2, delta<1.25^3, Comp.
Semantic columns: mIoU over NYU40 and over the ScanNet-20 classes. Every file
records the protocol and its parameters. Means over scenes skip NaN values
(e.g. depth errors of a scene with nothing rendered); a dataset's mIoU comes
from the scenes' summed confusion matrices, as the ScanNet benchmark counts.
"""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path
from typing import Dict, List, Mapping, Optional, Sequence

import numpy as np

from atlas.runtime.io import write_json_atomic, write_text_atomic
from atlas.evaluation.semantic import iou_from_confusion

COLUMNS = ["l1", "acc", "comp", "prec", "recall", "fscore"]
DEPTH_COLUMNS = ["abs_rel", "abs_diff", "sq_rel", "rmse", "delta1", "delta2", "delta3", "depth_comp"]
SEMANTIC_COLUMNS = ["miou_nyu40", "miou_scannet20"]
HEADERS = {"l1": "L1", "acc": "Acc", "comp": "Comp", "prec": "Prec", "recall": "Recall", "fscore": "F",
           "abs_rel": "AbsRel", "abs_diff": "AbsDiff", "sq_rel": "SqRel", "rmse": "RMSE", "delta1": "δ<1.25",
           "delta2": "δ<1.25²", "delta3": "δ<1.25³", "depth_comp": "Comp", "miou_nyu40": "mIoU (NYU40)",
           "miou_scannet20": "mIoU (ScanNet-20)"}
ALL_COLUMNS = COLUMNS + DEPTH_COLUMNS + SEMANTIC_COLUMNS


def _num(v) -> Optional[float]:
    return float(v) if isinstance(v, (int, float, np.floating, np.integer)) and not isinstance(v, bool) else None


def mean_scores(per_scene: Mapping[str, Mapping[str, object]]) -> Dict[str, float]:
    """Mean over scenes of every numeric column (NaN skipped); mIoU from the summed confusion matrices."""
    out: Dict[str, float] = {}
    for c in ALL_COLUMNS:
        vals = [_num(s.get(c)) for s in per_scene.values()]
        vals = [v for v in vals if v is not None and not math.isnan(v)]
        present = any(c in s for s in per_scene.values())
        if present or c in COLUMNS:
            out[c] = float(np.mean(vals)) if vals else float("nan")
    for name in ("nyu40", "scannet20"):
        confs = [np.asarray(s[f"confusion_{name}"]) for s in per_scene.values() if f"confusion_{name}" in s]
        if confs:
            iou = iou_from_confusion(sum(confs))
            out[f"miou_{name}"] = float(np.nanmean(iou)) if np.isfinite(iou).any() else float("nan")
    return out


def _cell(v) -> str:
    x = _num(v)
    if x is None or math.isnan(x):
        return "n/a"
    return "inf" if math.isinf(x) else f"{x:.3f}"


def markdown_table(rows: Mapping[str, Mapping[str, object]], caption: str = "", columns: Sequence[str] = COLUMNS,
                   first: str = "method") -> str:
    """A markdown table, one row per entry of ``rows``, the given columns in order."""
    lines = [caption] if caption else []
    lines.append(f"| {first} | " + " | ".join(HEADERS.get(c, c) for c in columns) + " |")
    lines.append("|---|" + "---|" * len(columns))
    for name, s in rows.items():
        lines.append(f"| {name} | " + " | ".join(_cell(s.get(c)) for c in columns) + " |")
    return "\n".join(lines) + "\n"


def _present(means: Mapping[str, Mapping[str, float]], columns: Sequence[str]) -> List[str]:
    return [c for c in columns if any(c in m and _num(m[c]) is not None and not math.isnan(m[c]) for m in means.values())]


def write_report(out_dir: str, results: Mapping[str, Mapping[str, Mapping[str, object]]], params: Mapping[str, object],
                 stem: str = "metrics") -> Dict[str, Path]:
    """``results[method][scene] = scores``; writes ``<stem>.json``, ``<stem>.csv`` and ``<stem>.md`` atomically.

    The JSON holds ``params`` (protocol and its parameters), ``mean[method]``
    and ``per_scene[method][scene]``; the CSV one row per method and scene
    plus a ``mean`` row per method, with a ``protocol`` column; the markdown
    the mean 3D table (then 2D and semantic tables where computed).
    """
    out = Path(out_dir)
    means = {m: mean_scores(per_scene) for m, per_scene in results.items()}
    write_json_atomic(out / f"{stem}.json", {"params": dict(params), "mean": means, "per_scene": results})
    cols = COLUMNS + _present(means, DEPTH_COLUMNS + SEMANTIC_COLUMNS)
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["method", "scene"] + cols + ["protocol"])
    for m, per_scene in results.items():
        for scene, s in per_scene.items():
            w.writerow([m, scene] + [s.get(c) for c in cols] + [params.get("protocol")])
        w.writerow([m, "mean"] + [means[m].get(c) for c in cols] + [params.get("protocol")])
    write_text_atomic(out / f"{stem}.csv", buf.getvalue())
    n = len(next(iter(results.values()), {}))
    desc = ", ".join(f"{k}={v}" for k, v in params.items())
    md = markdown_table(means, caption=f"Mean over {n} scene(s); {desc}\n")
    for title, group in (("2D depth metrics", DEPTH_COLUMNS), ("Semantics", SEMANTIC_COLUMNS)):
        present = _present(means, group)
        if present:
            md += f"\n{title}:\n\n" + markdown_table(means, columns=present)
    write_text_atomic(out / f"{stem}.md", md)
    return {"json": out / f"{stem}.json", "csv": out / f"{stem}.csv", "md": out / f"{stem}.md"}


def write_report_page(out_dir: str, by_protocol: Mapping[str, Mapping[str, Mapping[str, Mapping[str, object]]]],
                      params: Mapping[str, object], pictures: Optional[Mapping[str, Mapping[str, str]]] = None,
                      title: str = "Evaluation report") -> Path:
    """One markdown page: 3D metrics of every method under every protocol, 2D and semantic tables, pictures.

    Args:
        by_protocol: ``{protocol: {method: {scene: scores}}}``.
        params: shared parameters (printed at the top).
        pictures: ``{scene: {caption: relative PNG path}}``.
    """
    lines = [f"# {title}", "", "Parameters: " + ", ".join(f"`{k}={v}`" for k, v in params.items()), ""]
    rows: Dict[str, Dict[str, float]] = {}
    first_means: Dict[str, Dict[str, float]] = {}
    for protocol, results in by_protocol.items():
        for method, per_scene in results.items():
            m = mean_scores(per_scene)
            rows[f"{method} | {protocol}"] = m
            first_means.setdefault(method, m)
    n = len(next(iter(next(iter(by_protocol.values())).values()), {})) if by_protocol else 0
    lines.append(f"## 3D metrics (mean over {n} scene(s); distances in metres)\n")
    lines.append(markdown_table(rows, columns=COLUMNS, first="method | protocol").replace(
        "|---|", "|---|---|", 1))
    for title_, group in (("2D depth metrics (same under every protocol)", DEPTH_COLUMNS),
                          ("Semantics (labels transferred to GT vertices)", SEMANTIC_COLUMNS)):
        present = _present(first_means, group)
        if present:
            lines.append(f"## {title_}\n")
            lines.append(markdown_table(first_means, columns=present))
    for protocol, results in by_protocol.items():
        lines.append(f"## Per scene, protocol `{protocol}`\n")
        for method, per_scene in results.items():
            lines.append(markdown_table(per_scene, caption=f"**{method}**\n", columns=COLUMNS, first="scene"))
    if pictures:
        lines.append("## Pictures\n")
        for scene, pics in pictures.items():
            lines.append(f"### {scene}\n")
            lines.append("| " + " | ".join(pics) + " |")
            lines.append("|" + "---|" * len(pics))
            lines.append("| " + " | ".join(f"![{c}]({p})" for c, p in pics.items()) + " |\n")
    path = Path(out_dir) / "report.md"
    write_text_atomic(path, "\n".join(lines) + "\n")
    return path
