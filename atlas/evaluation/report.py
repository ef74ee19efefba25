"""Tables of per-scene metrics: JSON, CSV and a markdown table in the paper's column order."""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path
from typing import Dict, Mapping

from ..io import write_json_atomic, write_text_atomic

COLUMNS = ["l1", "acc", "comp", "prec", "recall", "fscore"]
HEADERS = {"l1": "L1", "acc": "Acc", "comp": "Comp", "prec": "Prec", "recall": "Recall", "fscore": "F"}


def mean_scores(per_scene: Mapping[str, Mapping[str, float]]) -> Dict[str, float]:
    out: Dict[str, float] = {}
    for c in COLUMNS:
        vals = [float(s[c]) for s in per_scene.values() if c in s]
        out[c] = sum(vals) / len(vals) if vals else float("nan")
    return out


def markdown_table(rows: Mapping[str, Mapping[str, float]], caption: str = "") -> str:
    lines = [caption] if caption else []
    lines.append("| method | " + " | ".join(HEADERS[c] for c in COLUMNS) + " |")
    lines.append("|---|" + "---|" * len(COLUMNS))
    for name, s in rows.items():
        cells = []
        for c in COLUMNS:
            v = s.get(c, float("nan"))
            cells.append("n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.3f}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_report(out_dir: str, results: Mapping[str, Mapping[str, Mapping[str, float]]], params: Mapping[str, object],
                 stem: str = "metrics") -> Dict[str, Path]:
    """``results[method][scene] = scores``; writes ``<stem>.json``, ``<stem>.csv`` and ``<stem>.md``."""
    out = Path(out_dir)
    means = {m: mean_scores(per_scene) for m, per_scene in results.items()}
    write_json_atomic(out / f"{stem}.json", {"params": dict(params), "mean": means, "per_scene": results})
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["method", "scene"] + COLUMNS + ["protocol"])
    for m, per_scene in results.items():
        for scene, s in per_scene.items():
            w.writerow([m, scene] + [s.get(c) for c in COLUMNS] + [params.get("protocol")])
        w.writerow([m, "mean"] + [means[m][c] for c in COLUMNS] + [params.get("protocol")])
    write_text_atomic(out / f"{stem}.csv", buf.getvalue())
    desc = ", ".join(f"{k}={v}" for k, v in params.items())
    md = markdown_table(means, caption=f"Mean over {len(next(iter(results.values()), {}))} scene(s); {desc}\n")
    write_text_atomic(out / f"{stem}.md", md)
    return {"json": out / f"{stem}.json", "csv": out / f"{stem}.csv", "md": out / f"{stem}.md"}
