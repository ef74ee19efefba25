"""Aggregate a sweep (e.g. the frame-count ablation) into a table and a plot.

    python evaluate.py -m ckpt=CKPT data=ROOT scenes=[...] pred=OUT reconstruct.num_frames=10,25,50,100,all
    python -m atlas.evaluation.ablation dir=OUT/sweep [key=num_frames] [method=atlas] [protocol=atlas]

Every ``metrics*.json`` under ``dir`` (one per job of a Hydra multirun)
contributes one row: the value of ``params[key]`` and the mean scores of
``method``. Rows are sorted by the key, numbers first, then ``all``.
Writes ``ablation.{json,md,png}`` in ``dir``: the plot shows F-score and
TSDF L1 against the key, as the paper's frame-count figure. ``evaluate.py``
records ``num_frames`` (frames used to reconstruct) and ``train_num_frames``
(frames per training sample of the checkpoint), so the same works for a
sweep over training frame counts (``train.py -m num_frames=...`` then one
``evaluate.py -m ckpt=a,b,c`` over the checkpoints, ``key=train_num_frames``).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

import numpy as np

from atlas.runtime.cli import tool_args
from atlas.runtime.io import atomic_path, write_json_atomic, write_text_atomic
from atlas.evaluation.report import markdown_table

__all__ = ["collect_sweep", "plot_curves", "aggregate", "AblationCallback"]


def _sort_key(v: Any):
    try:
        return (0, float(v), "")
    except (TypeError, ValueError):
        return (1, math.inf, str(v))


def collect_sweep(sweep_dir: "str | Path", key: str = "num_frames", method: Optional[str] = None,
                  protocol: Optional[str] = None) -> List[Dict[str, Any]]:
    """Rows ``{key: value, "method", "protocol", <mean scores>, "path"}`` of the metrics files under ``sweep_dir``.

    ``method`` None takes the first method of each file; ``protocol`` None
    takes every protocol found (one row each).
    """
    rows = []
    for path in sorted(Path(sweep_dir).rglob("metrics*.json")):
        if path.name == "metrics.json" and any(path.parent.glob("metrics_*.json")):
            continue  # the same numbers as metrics_<protocol>.json
        try:
            data = json.loads(path.read_text())
        except (OSError, ValueError):
            continue
        params, means = data.get("params", {}), data.get("mean", {})
        if key not in params or not means:
            continue
        if protocol is not None and params.get("protocol") != protocol:
            continue
        name = method if method is not None else next(iter(means))
        if name not in means:
            continue
        rows.append({key: params[key], "method": name, "protocol": params.get("protocol"), **means[name],
                     "path": str(path)})
    rows.sort(key=lambda r: (str(r["protocol"]), _sort_key(r[key])))
    return rows


def plot_curves(rows: Sequence[Dict[str, Any]], key: str, out_png: "str | Path",
                series: Sequence[str] = ("fscore", "l1"), width: int = 720, height: int = 300) -> None:
    """Line plots (one panel per metric in ``series``) of the rows' means against ``key``; PNG, atomically.

    Drawn with matplotlib; x positions are the rows in order (evenly spaced,
    labelled with the key's values), one line per protocol.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    protocols = list(dict.fromkeys(r["protocol"] for r in rows))
    labels = list(dict.fromkeys(str(r[key]) for r in rows))
    dpi = 100
    fig, axes = plt.subplots(1, max(1, len(series)), figsize=(width / dpi, height / dpi), dpi=dpi, squeeze=False)
    titles = {"fscore": "F-score", "l1": "TSDF L1"}
    for ax, metric in zip(axes[0], series):
        for proto in protocols:
            pts = [(labels.index(str(r[key])), float(r[metric])) for r in rows
                   if r["protocol"] == proto and isinstance(r.get(metric), (int, float)) and math.isfinite(float(r[metric]))]
            if pts:
                ax.plot([x for x, _ in pts], [y for _, y in pts], marker="o", label=str(proto))
        ax.set_xticks(range(len(labels)))
        ax.set_xticklabels(labels)
        ax.set_xlabel(key)
        ax.set_title(f"{titles.get(metric, metric)} vs {key}", fontsize=10)
        ax.grid(alpha=0.3)
        if len(protocols) > 1:
            ax.legend(fontsize=7)
    fig.tight_layout()
    with atomic_path(out_png) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)


def aggregate(sweep_dir: "str | Path", key: str = "num_frames", method: Optional[str] = None,
              protocol: Optional[str] = None) -> Dict[str, Path]:
    """:func:`collect_sweep` + ``ablation.json`` / ``ablation.md`` / ``ablation.png`` in ``sweep_dir``."""
    sweep_dir = Path(sweep_dir)
    rows = collect_sweep(sweep_dir, key, method, protocol)
    if not rows:
        raise FileNotFoundError(f"{sweep_dir}: no metrics*.json with params[{key!r}] found")
    write_json_atomic(sweep_dir / "ablation.json", {"key": key, "rows": rows})
    table = {f"{r[key]} | {r['protocol']}": r for r in rows}
    md = markdown_table(table, caption=f"Ablation over `{key}` (method `{rows[0]['method']}`; mean over scenes)\n",
                        first=f"{key} | protocol").replace("|---|", "|---|---|", 1)
    write_text_atomic(sweep_dir / "ablation.md", md + "\n![F-score and L1](ablation.png)\n")
    plot_curves(rows, key, sweep_dir / "ablation.png")
    return {"json": sweep_dir / "ablation.json", "md": sweep_dir / "ablation.md", "png": sweep_dir / "ablation.png"}


try:  # Hydra is a dependency; the callback is only used from evaluate.py's config
    from hydra.experimental.callback import Callback as _HydraCallback
except ImportError:  # pragma: no cover
    _HydraCallback = object  # type: ignore[assignment,misc]


class AblationCallback(_HydraCallback):  # type: ignore[misc,valid-type]
    """Hydra callback: after a multirun of ``evaluate.py``, aggregate its jobs (:func:`aggregate`)."""

    def __init__(self, key: str = "num_frames", method: Optional[str] = None) -> None:
        self.key, self.method = key, method

    def on_multirun_end(self, config, **kwargs) -> None:
        sweep_dir = Path(str(config.hydra.sweep.dir))
        try:
            paths = aggregate(sweep_dir, self.key, self.method)
        except FileNotFoundError as err:
            print(f"ablation: nothing to aggregate ({err})")
            return
        print(paths["md"].read_text())
        print(f"ablation: wrote {paths['md']} and {paths['png']}")


def main(argv=None) -> None:
    args = tool_args(argv, {"dir": ..., "key": "num_frames", "method": None, "protocol": None}, __doc__)
    paths = aggregate(args["dir"], args["key"], args["method"], args["protocol"])
    print(paths["md"].read_text())


if __name__ == "__main__":
    main()
