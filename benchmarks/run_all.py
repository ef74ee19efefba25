"""Run every benchmark (what ``make bench`` does) and write one summary: ``results/summary.json`` + ``summary.md``.

    python benchmarks/run_all.py [out=benchmarks/results] [only=backproject,decoder,...] [full=false] [dry_run=false]

Each benchmark runs in its own process (so that its peak memory is its own),
one after the other, with the settings below; a failing one is recorded and the
others still run. ``full=true`` runs the end-to-end benchmark at the paper's
640x480 (slow on 2 cores: well over the 15-minute budget of ``make bench``).
``dry_run=true`` prints the commands only.

Default settings (5.5 minutes on a quiet 2-core machine without the last two, which add about 9 minutes: the
last times they were timed, separately):

* backproject: 8 frames into the test grid, dense reference in the same run;
* decoder: the four variants on 96 x 96 x 104, the tiled bf16 one on the test grid;
* reconstruct_e2e: 100 and 1000 frames, 320x240 images, the test grid;
* train_data_wait: 40 steps of the CPU recipe;
* train_step: the existing fp32 / bf16 x 1 / 2 threads step timing (4 steps each);
* train_step_parts: one training step by part (2D CNN, back-projection, 3D CNN, heads, optimiser,
  data) for the recipe and its 320x240, 50-frame, learned-features and plain-layout variants;
* train_speed: steps per minute of the recipe and its variants against commit 26e138f (a git
  worktree of it), alone and beside a busy neighbour process, as ratios;
* ray_march: the compiled ray march and fusion against the PyTorch paths (time, agreement, 20-step loss drift);
* decoder_compile: the recipe's 3D CNN eager against torch.compile;
* data_sample: one cold training sample by stage, and each data speed-up against the path it replaced;
* seeded_losses: the first 20 seeded training steps' losses, commit 26e138f against the current code;
* precision: fp32 against bf16, plain against channels-last (a conv, a decoder pass, a training step), as the
  machine is and under the AVX2 emulation.

These scripts, their helpers (``common.py``, ``trees.py``) and the quality instruments ``real_scenes.py``,
``learning_curve.py`` and ``ray_cost_probe.py`` are what ``benchmarks/`` holds; the research probes that the docs cite
(the GPU check among them) live in ``experiments/``.

On a CPU without native bf16 the benchmarks of bf16 kernels (``BF16_ONLY``) are skipped, with the reason.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import ROOT, machine_info  # noqa: E402

from atlas.runtime.cli import tool_args  # noqa: E402
from atlas.runtime.io import write_json_atomic, write_text_atomic  # noqa: E402

BENCHMARKS = {
    "backproject": ["benchmarks/backproject.py", "frames=8", "repeats=3"],
    "decoder": ["benchmarks/decoder.py", "dims=400,400,104", "dense_dims=96,96,104"],
    "reconstruct_e2e": ["benchmarks/reconstruct_e2e.py", "frames=100,1000", "image_size=320,240"],
    "train_data_wait": ["benchmarks/train_data_wait.py", "steps=40"],
    "train_step": ["benchmarks/train_step.py", "steps=4"],
    "train_step_parts": ["benchmarks/train_step_parts.py", "reps=6"],
    "train_speed": ["benchmarks/train_speed.py", "steps=30", "warmup=10"],
    "ray_march": ["benchmarks/ray_march.py", "samples=20", "steps=20"],
    "decoder_compile": ["benchmarks/decoder_compile.py"],
    "data_sample": ["benchmarks/data_sample.py", "samples=40"],
    "seeded_losses": ["benchmarks/seeded_losses.py", "steps=20"],
    "reconstruct_neighbour": ["benchmarks/reconstruct_neighbour.py", "pairs=3"],
    "loader_volume": ["benchmarks/loader_volume.py", "repeats=2"],
    "keep_memory": ["benchmarks/keep_memory.py", "repeats=2"],
    "precision": ["benchmarks/precision.py", "steps=4"],
}
#: benchmarks of bf16 kernels (or against a commit that trains in bf16): on a CPU without native bf16 they would run for hours (benchmarks/precision.py
#: measures that slow path in bounded time instead), so there they are skipped and the summary says why
BF16_ONLY = ("decoder", "decoder_compile", "train_step", "seeded_losses", "ray_march",
             "train_speed")  # train_speed: its baseline commit trains in bf16


def main(argv=None) -> dict:
    args = tool_args(argv, {"out": "benchmarks/results", "only": "", "full": False, "dry_run": False}, __doc__)
    out = ROOT / str(args["out"])
    names = [n.strip() for n in str(args["only"]).split(",") if n.strip()] or list(BENCHMARKS)
    unknown = [n for n in names if n not in BENCHMARKS]
    if unknown:
        raise SystemExit(f"unknown benchmark(s) {unknown}; known: {', '.join(BENCHMARKS)}")
    summary: dict = {"machine": machine_info(), "benchmarks": {}}
    md = ["# Benchmarks", "", (f"Machine: {summary['machine']['cpu']}, {summary['machine']['cores']} cores, "
          f"torch {summary['machine']['torch']}, 1-min load average at the start {summary['machine']['load_avg_1min']:.1f} "
          "(numbers from a loaded machine are slower, ratios less so)."), "",
          f"Made by `python benchmarks/run_all.py{' full=true' if args['full'] else ''}` (`make bench`).", ""]
    from atlas.runtime.precision import native_bf16

    native, why = native_bf16("cpu")
    for name in names:
        if name in BF16_ONLY and not native:
            print(f"skipping {name}: {why} (its bf16 kernels would run for hours; see benchmarks/precision.py)")
            summary["benchmarks"][name] = {"skipped": why, "seconds": 0.0}
            md += [f"## {name}: skipped ({why}; benchmarks/precision.py measures bf16 here)", ""]
            continue
        cmd = [sys.executable, *BENCHMARKS[name], f"out={args['out']}"]
        if name == "reconstruct_e2e" and args["full"]:
            cmd.append("full=true")
        print("$", " ".join(cmd[1:]), flush=True)
        if args["dry_run"]:
            continue
        t = time.perf_counter()
        proc = subprocess.run(cmd, cwd=str(ROOT), check=False)
        seconds = time.perf_counter() - t
        entry: dict = {"command": " ".join(["python"] + cmd[1:]), "returncode": proc.returncode, "seconds": seconds}
        res_json, res_md = out / f"{name}.json", out / f"{name}.md"
        if proc.returncode == 0 and res_json.is_file():
            entry["result"] = json.loads(res_json.read_text())
            md += [f"## {name} ({seconds:.0f} s)", "", res_md.read_text().strip(), ""]
        else:
            md += [f"## {name}: FAILED (exit code {proc.returncode}, {seconds:.0f} s)", ""]
        summary["benchmarks"][name] = entry
    if args["dry_run"]:
        return summary
    summary["total_seconds"] = sum(e["seconds"] for e in summary["benchmarks"].values())
    md.append(f"Total: {summary['total_seconds'] / 60:.1f} min.")
    write_json_atomic(out / "summary.json", summary)
    write_text_atomic(out / "summary.md", "\n".join(md) + "\n")
    print("\n".join(md))
    return summary


if __name__ == "__main__":
    main()
