"""Freed memory kept for the next step (``malloc_keep``): page faults and steps per minute, alone and beside a
busy neighbour.

    python benchmarks/keep_memory.py [repeats=3] [steps=40] [warmup=12] [data=DIR] [out=benchmarks/results]

The current code only, ``experiment=synthetic_cpu``, four runs in lockstep (as ``train_speed.py``: taking
turns of 4 steps, the others stopped): ``malloc_keep=true`` (the default) and ``malloc_keep=false``, each
alone (torch's threads fixed to the cores) and beside a busy neighbour process (its own thread policy).
Reports the training process's minor page faults per step and s/step (medians over the counted steps of a
run, then over runs), and each setting's slowdown beside the neighbour. Writes ``keep_memory.json`` and
``keep_memory.md``.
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

SIDES = {  # name: (overrides, beside a neighbour)
    "keep_alone": (["malloc_keep=true"], False),
    "default_alone": (["malloc_keep=false"], False),
    "keep_neighbour": (["malloc_keep=true"], True),
    "default_neighbour": (["malloc_keep=false"], True),
}


def main(argv=None) -> Dict:
    args = tool_args(argv, {"repeats": 3, "steps": 40, "warmup": 12, "data": None, "out": "benchmarks/results"},
                     __doc__)
    out, runs = lockstep_repeats(args, "keep_memory", {name: (ROOT, ov, True) if busy else (ROOT, _pinned(ov))
                                                       for name, (ov, busy) in SIDES.items()})

    def med(name: str, key: str) -> float:
        return statistics.median(r[key] for r in runs[name])

    slowdowns = {k: [n["s_per_step"] / a["s_per_step"] for a, n in zip(runs[f"{k}_alone"], runs[f"{k}_neighbour"])]
                 for k in ("keep", "default")}
    report = {"runs": runs, "s_per_step": {n: med(n, "s_per_step") for n in SIDES},
              "minor_faults_per_step": {n: med(n, "minor_faults_per_step") for n in SIDES},
              "pair_slowdowns": slowdowns}
    write_json_atomic(out / "keep_memory.json", report)
    md = [f"The recipe, {len(runs['keep_alone'])} lockstep runs of the four settings (medians; each run's "
          "s/step in the last column). Page faults are the training process's minor faults per step.", "",
          "| setting | page faults / step | s/step | runs |", "|---|---|---|---|"]
    for name, (ov, _) in SIDES.items():
        md.append(f"| {name} (`{' '.join(ov)}`) | {med(name, 'minor_faults_per_step'):.0f} | "
                  f"{med(name, 's_per_step'):.3f} | " + ", ".join(f"{r['s_per_step']:.3f}" for r in runs[name]) + " |")
    md += ["", "| setting | slowdown beside the neighbour (each run) |", "|---|---|"]
    for k, v in slowdowns.items():
        md.append(f"| malloc_keep={'true' if k == 'keep' else 'false'} | {statistics.median(v):.2f}x ("
                  + ", ".join(f"{x:.2f}x" for x in v) + ") |")
    md += ["", "Speed-up of `malloc_keep=true`, each run: alone "
           + ", ".join(f"{d['s_per_step'] / k['s_per_step']:.2f}x" for k, d in zip(runs["keep_alone"], runs["default_alone"]))
           + "; beside the neighbour "
           + ", ".join(f"{d['s_per_step'] / k['s_per_step']:.2f}x"
                       for k, d in zip(runs["keep_neighbour"], runs["default_neighbour"])) + "."]
    write_text_atomic(out / "keep_memory.md", "\n".join(md) + "\n")
    print("\n".join(md))
    return report


if __name__ == "__main__":
    main()
