"""Where the recipe's feature volume is computed, alone on the machine with every core to torch's threads.

    python benchmarks/loader_volume.py [repeats=2] [steps=40] [warmup=12] [data=DIR] [out=benchmarks/results]

The current code only, ``experiment=synthetic_cpu`` with torch's threads fixed to the cores, in four
settings run in lockstep (as ``train_speed.py``: taking turns of 4 steps, the others stopped):

* ``no_loader_process``: ``data.num_workers=0``, the default on 2 cores alone;
* ``loader_auto``: one loader process, ``data.volume_in_loader=auto``: the volume follows the thread
  count, so with every core to torch it is computed by the model;
* ``loader_model``: one loader process, ``data.volume_in_loader=false``;
* ``loader_always``: one loader process, ``data.volume_in_loader=true`` (what ``auto`` avoids).

This is the case of a run that started beside a busy neighbour (and so with a loader process) after
the neighbour has left. Writes ``loader_volume.json`` and ``loader_volume.md``.
"""

from __future__ import annotations

import statistics
import sys
from pathlib import Path
from typing import Dict

sys.path.insert(0, str(Path(__file__).resolve().parent))

from train_speed import ROOT, _pinned, lockstep_repeats  # noqa: E402

from atlas.runtime.cli import tool_args  # noqa: E402
from atlas.runtime.io import write_json_atomic, write_text_atomic  # noqa: E402

SETTINGS = {
    "no_loader_process": ["data.num_workers=0"],
    "loader_auto": ["data.num_workers=1", "data.volume_in_loader=auto"],
    "loader_model": ["data.num_workers=1", "data.volume_in_loader=false"],
    "loader_always": ["data.num_workers=1", "data.volume_in_loader=true"],
}


def main(argv=None) -> Dict:
    args = tool_args(argv, {"repeats": 2, "steps": 40, "warmup": 12, "data": None, "out": "benchmarks/results"},
                     __doc__)
    out, results = lockstep_repeats(args, "loader_volume", {n: (ROOT, _pinned(ov)) for n, ov in SETTINGS.items()})
    runs = {n: [r["s_per_step"] for r in v] for n, v in results.items()}
    report = {"runs_s_per_step": runs, "s_per_step": {n: statistics.median(v) for n, v in runs.items()}}
    write_json_atomic(out / "loader_volume.json", report)
    md = [f"The recipe alone, torch's threads fixed to the cores, {len(runs['loader_auto'])} lockstep runs of the "
          "four settings (median s/step, each run):", "", "| setting | s/step | runs |", "|---|---|---|"]
    for name, v in runs.items():
        md.append(f"| {name} (`{' '.join(SETTINGS[name])}`) | {statistics.median(v):.3f} | "
                  + ", ".join(f"{x:.3f}" for x in v) + " |")
    write_text_atomic(out / "loader_volume.md", "\n".join(md) + "\n")
    print("\n".join(md))
    return report


if __name__ == "__main__":
    main()
