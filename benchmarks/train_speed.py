"""Training steps per minute, alone and beside a busy neighbour, against a baseline commit, in one run.

    python benchmarks/train_speed.py [baseline=26e138f] [steps=40] [warmup=12] [repeats=2] [lockstep=true]
        [variants=[recipe,img320_var,frames50]] [neighbour=true] [out=benchmarks/results]

(Default: every variant below but ``recipe_fp32`` and ``recipe_one_thread``, and the neighbour runs, about
30-50 minutes on 2 cores.)

The baseline is the code of commit ``baseline`` itself, checked out with ``git worktree`` into a
temporary folder and run with the same Python environment, so nothing of the current code (thread
policy, recipe) leaks into it. Each measurement is one fresh process that trains ``warmup + steps``
steps through that version's ``atlas.training.run.run_training`` (Lightning, data loader, checkpointing
and logging included) with a callback that timestamps every step; a run's result is the median step
time over its last ``steps`` steps. Both versions read the same generated rooms.

The baseline must have the package's current layout (``atlas.training.run.run_training`` and
``atlas.runtime.threads.prepare_openmp``: commit ``5dd7b9b`` and later) and know every override of the
variants it runs. Older commits are not supported: ``a1daaea``, the baseline of the first speed-up
tables in docs/performance.md, had ``atlas/training.py`` and no thread policy, and timing it took shims
for that layout and a second table of overrides for its recipe. That mode was dropped; the numbers
measured with it stay in docs/performance.md.

Shared machines drift: the same code runs up to 2x slower an hour later (other virtual machines on
the host; the CPU time they take, the *steal* of ``/proc/stat``, is recorded for every run, but most
of the drift does not show there). So by default the two versions run in **lockstep**: both processes
start together and take turns of 4 steps; after its turn a process stops its whole process group
(itself and its loader workers) with ``SIGSTOP`` and the benchmark resumes the other. Every step has
the machine to itself, and the two versions' steps are never more than a second or two apart, so a
slow spell of the host hits both alike. The first step of each turn starts on caches the other version
filled and is not counted; 40 steps are. Torch threads are fixed to the cores on both sides (what a
quiet machine gives; an adaptive count would take the other version's turns for a neighbour). A
version's time is the median of its ``repeats`` lockstep runs; each run's ratio is reported too.
With ``lockstep=false`` the runs are taken one after the other instead, alternating (baseline,
current, baseline, ...), each alone, with the versions' own thread policy.

Variants (``trees.RECIPE_VARIANTS``: overrides of ``experiment=synthetic_cpu``, the same for both versions):

* ``recipe``: the recipe as each version defines it;
* ``recipe_fp32``: ``trainer.precision=32``;
* ``img320_var``: ``image_size=[320,240]``;
* ``frames50``: ``num_frames=50``;
* ``light_fpn``: learned ``light_fpn`` features at stride 4 and the plain mean
  (``backbone=light_fpn accumulator=mean``);
* ``plain_layout``: ``decoder.channels_last=false``;
* ``recipe_passive``: ``omp_wait_policy=passive`` (OpenMP threads sleep at once instead of spinning
  briefly);
* ``recipe_one_worker``: one data loader process (``data.num_workers=1``; ``auto``, the default, loads
  in the training process on a machine of at most 2 cores);
* ``recipe_one_thread``: one torch thread (``torch_threads=1``); run with ``baseline=HEAD``, its ratio
  is what a second core buys the step alone, which bounds how little a neighbour that takes a core can
  slow it down.

With ``neighbour=true`` the recipe is also timed beside a process that keeps one core busy (a
plain Python loop), for both versions: the ratio to the time alone is the slowdown a busy machine
causes. In lockstep each version runs against itself: alone (threads fixed to the cores), and with
its own thread policy beside a neighbour that lives in its process group, so it is busy in that
run's turns only. Writes ``train_speed.json`` and ``train_speed.md``.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Dict, List, Optional

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from atlas.runtime.cli import tool_args  # noqa: E402
from atlas.runtime.io import write_json_atomic, write_text_atomic  # noqa: E402
from trees import Neighbour, baseline_worktree, run_tagged, tagged_result, tree_env, variant_overrides  # noqa: E402

_RUNNER = r"""
import json, os, signal, statistics, sys, time
root, data_dir, out_dir, steps, warmup = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4]), int(sys.argv[5])
overrides = json.loads(sys.argv[6])
sys.path.insert(0, root)
from atlas.runtime.threads import prepare_openmp
prepare_openmp(overrides)
import pytorch_lightning as pl
from hydra import compose, initialize_config_dir
from atlas.training.run import run_training
with initialize_config_dir(config_dir=os.path.join(root, "conf"), version_base="1.3"):
    cfg = compose("train", overrides=["experiment=synthetic_cpu", f"paths.data_dir={data_dir}", f"out_dir={out_dir}",
                                      f"trainer.max_steps={steps + warmup}", "trainer.enable_progress_bar=false",
                                      "checkpoint_every_n_steps=100000"] + overrides)
if os.environ.get("ATLAS_BENCH_NEIGHBOUR") == "1":  # a busy neighbour in this run's process group (lockstep)
    import atexit, subprocess as sp
    # started by a shell that exits at once: in this process group (stopped with it), but not this
    # process's child, so a thread policy that leaves out its own children's CPU time sees it as a neighbour
    started = sp.run(["sh", "-c", f"'{sys.executable}' -c 'while True: pass' >/dev/null 2>&1 & echo $!"],
                     capture_output=True, text=True, check=True)
    busy_pid = int(started.stdout.split()[-1])
    def _stop_busy():
        try:
            os.kill(busy_pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    atexit.register(_stop_busy)
import resource
stamps, resumed, faults = [], [], []
turn = int(os.environ.get("ATLAS_BENCH_TURN", "0"))  # lockstep: steps per turn (0: a run alone)
class Stamp(pl.Callback):
    def on_train_batch_start(self, *a, **k):
        faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt)
    def on_train_batch_end(self, *a, **k):
        stamps.append(time.perf_counter())
        faults[-1] = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults[-1]  # this step's page faults
        if turn and len(stamps) % turn == 0:  # freeze this process and its loader workers until resumed
            os.killpg(os.getpgrp(), signal.SIGSTOP)
        resumed.append(time.perf_counter())
run_training(cfg, callbacks=[Stamp()])
import torch
# in lockstep the first step of each turn starts on caches the other version filled: only the others count
counted = [i for i in range(warmup, len(stamps)) if not (turn and i % turn == 0)][:steps]
d = [stamps[i] - resumed[i - 1] for i in counted]
print("RESULT " + json.dumps({"s_per_step": statistics.median(d), "mean_s_per_step": sum(d) / len(d),
                              "minor_faults_per_step": statistics.median(faults[i] for i in counted),
                              "steps": len(d), "threads_end": torch.get_num_threads(),
                              "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "unset")}))
"""


def _cpu_times() -> Optional[List[int]]:
    try:
        with open("/proc/stat") as f:
            return [int(v) for v in f.readline().split()[1:]]
    except (OSError, ValueError):
        return None


def _with_host_times(res: Dict, t0: float, cpu0: Optional[List[int]]) -> Dict:
    """``res`` with the run's wall time since ``t0`` and the share of CPU time the host gave to other machines
    (steal) since the ``/proc/stat`` counters ``cpu0``."""
    cpu1 = _cpu_times()
    res["wall_s"] = time.perf_counter() - t0
    if cpu0 and cpu1 and len(cpu0) > 7:
        d = [b - a for a, b in zip(cpu0, cpu1)]
        res["steal_share"] = d[7] / max(1, sum(d))
    return res


def _measure(root: Path, data_dir: Path, overrides: List[str], steps: int, warmup: int, log: Path) -> Dict:
    work = Path(tempfile.mkdtemp(prefix="atlas_speed_"))
    t0, cpu0 = time.perf_counter(), _cpu_times()
    try:
        res = run_tagged(root, _RUNNER, [root, data_dir, work, steps, warmup, json.dumps(overrides)], "RESULT", log,
                         f"{root} {overrides}")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return _with_host_times(res, t0, cpu0)


def _measure_lockstep(sides: List[tuple], data_dir: Path, steps: int, warmup: int, log: Path, turn: int = 4
                      ) -> List[Dict]:
    """Both versions' runs at once, taking turns of ``turn`` steps: each process stops its process group (itself
    and its loader workers) after every turn and the benchmark resumes the other, so each step runs alone on the
    machine and the two versions' turns alternate about a second apart; a slow spell of the host hits both alike.
    The first step of a turn (caches filled by the other version) is not counted. ``sides``: ``(root,
    overrides)`` per version, or ``(root, overrides, True)`` for a run with a busy neighbour process in its
    own process group (busy in its turns only). Each side's result as :func:`_measure` gives it (``steps``
    counted steps)."""
    total = steps + -(-steps // (turn - 1))  # every turn-th step is not counted
    procs, works, outs = [], [], []
    cpu0 = _cpu_times()
    t0 = time.perf_counter()
    for root, overrides, *rest in sides:
        side_env = tree_env(root, ATLAS_BENCH_TURN=str(turn), ATLAS_BENCH_NEIGHBOUR="1" if rest and rest[0] else "0")
        work = Path(tempfile.mkdtemp(prefix="atlas_speed_"))
        out_f = open(work.with_suffix(".out"), "w+")
        procs.append(subprocess.Popen([sys.executable, "-c", _RUNNER, str(root), str(data_dir), str(work), str(total),
                                       str(warmup), json.dumps(overrides)], cwd=str(root),
                                      env=side_env, stdout=out_f, stderr=subprocess.STDOUT,
                                      start_new_session=True))
        works.append(work)
        outs.append(out_f)
    codes: Dict[int, int] = {}

    def wait_stop(pid: int) -> None:
        _, status = os.waitpid(pid, os.WUNTRACED)
        if not os.WIFSTOPPED(status):
            codes[pid] = os.waitstatus_to_exitcode(status)

    try:
        for p in procs:  # setup runs concurrently; each stops after its first step
            wait_stop(p.pid)
        while len(codes) < len(procs):
            for p in procs:
                if p.pid not in codes:
                    os.killpg(p.pid, signal.SIGCONT)
                    wait_stop(p.pid)
    finally:
        for p in procs:
            if p.pid not in codes:
                try:
                    os.killpg(p.pid, signal.SIGKILL)
                    os.killpg(p.pid, signal.SIGCONT)
                except ProcessLookupError:
                    pass
    results = []
    for (root, overrides, *_), p, work, out_f in zip(sides, procs, works, outs):
        out_f.seek(0)
        text = out_f.read()
        out_f.close()
        Path(out_f.name).unlink(missing_ok=True)
        shutil.rmtree(work, ignore_errors=True)
        res = tagged_result(text, "RESULT", codes.get(p.pid), log, f"lockstep {root} {overrides}")
        results.append(_with_host_times(res, t0, cpu0))
    return results


def lockstep_repeats(args: Dict, name: str, sides: Dict[str, tuple]) -> tuple:
    """The current code's ``sides`` (name -> a :func:`_measure_lockstep` side) run in lockstep ``args["repeats"]``
    times (``args``: ``repeats``, ``steps``, ``warmup``, ``data``, ``out``), for a benchmark called ``name``.
    Returns (the output folder, name -> each run's result); each repeat prints its s/step per side."""
    out = ROOT / str(args["out"])
    out.mkdir(parents=True, exist_ok=True)
    log = out / f"{name}.log"
    log.write_text("")
    data_dir = _data(args["data"])
    runs: Dict[str, List[Dict]] = {n: [] for n in sides}
    for _ in range(max(1, int(args["repeats"]))):
        results = _measure_lockstep(list(sides.values()), data_dir, int(args["steps"]), int(args["warmup"]), log)
        for n, r in zip(sides, results):
            runs[n].append(r)
        print({n: round(v[-1]["s_per_step"], 4) for n, v in runs.items()}, flush=True)
    return out, runs


def _pinned(overrides: List[str]) -> List[str]:
    """``overrides`` with torch threads fixed to this machine's cores (what a quiet machine gives), unless they
    set a count: in lockstep an adaptive count would take the other run's turns for a busy neighbour."""
    if any(o.startswith("torch_threads=") for o in overrides):
        return overrides
    return overrides + [f"torch_threads={len(os.sched_getaffinity(0))}"]


def _repeated(runs: List[Dict]) -> Dict:
    """One version's result over its repeated runs: the median run time, and every run."""
    times = [r["s_per_step"] for r in runs]
    steal = [r["steal_share"] for r in runs if "steal_share" in r]
    return {"s_per_step": statistics.median(times), "runs_s_per_step": times,
            "steal_share": max(steal) if steal else None, "runs": runs}


def _data(arg: Optional[str]) -> Path:
    if arg:
        return Path(arg)
    tmp = Path(tempfile.mkdtemp(prefix="atlas_speed_data_"))
    # every room of the recipe (60, seed 0): the runs start at once and must not generate missing rooms side by side
    subprocess.run([sys.executable, "-m", "atlas.data.synthetic", f"out={tmp / 'synthetic'}", "num_scenes=60", "seed=0"],
                   cwd=str(ROOT), check=True, capture_output=True)
    return tmp


def main(argv=None) -> None:
    args = tool_args(argv, {"baseline": "26e138f", "steps": 40, "warmup": 12, "repeats": 2, "neighbour": True,
                           "lockstep": True, "data": None,
                           "variants": ["recipe", "light_fpn", "img320_var", "frames50", "recipe_passive",
                                        "plain_layout", "recipe_one_worker"],
                           "out": "benchmarks/results"}, __doc__)
    variant_overrides(args["variants"])  # unknown names stop here, before a worktree is made
    out = ROOT / args["out"]
    out.mkdir(parents=True, exist_ok=True)
    log = out / "train_speed.log"
    log.write_text("")
    with baseline_worktree(args["baseline"]) as base_dir:
        rows, busy = _run(args, base_dir, log)
    _report(args, out, rows, busy)


def _settings(args: Dict) -> tuple:
    """``(steps, warmup, repeats, lockstep)`` from the command line's arguments."""
    return (int(args["steps"]), int(args["warmup"]), max(1, int(args["repeats"])),
            str(args["lockstep"]).lower() in ("1", "true", "yes"))


def _run(args: Dict, base_dir: Path, log: Path) -> tuple:
    """Every variant's rows and the neighbour runs (``(rows, busy)``) against the baseline tree ``base_dir``."""
    data_dir = _data(args["data"])
    steps, warmup, repeats, lockstep = _settings(args)
    rows = []
    variants = variant_overrides(args["variants"])
    for name, ov in variants.items():
        base_runs, new_runs = [], []
        for _ in range(repeats):
            if lockstep:  # both at once, in turns, threads fixed to the cores
                b, c = _measure_lockstep([(base_dir, _pinned(ov)), (ROOT, _pinned(ov))], data_dir, steps, warmup, log)
                base_runs.append(b)
                new_runs.append(c)
                continue
            # alternating, so that a slow spell of the machine hits both sides
            base_runs.append(_measure(base_dir, data_dir, ov, steps, warmup, log))
            new_runs.append(_measure(ROOT, data_dir, ov, steps, warmup, log))
        base, new = _repeated(base_runs), _repeated(new_runs)
        rows.append({"variant": name, "baseline": base, "current": new,
                     "speedup": base["s_per_step"] / new["s_per_step"]})
        if lockstep:
            pairs = [a / b for a, b in zip(base["runs_s_per_step"], new["runs_s_per_step"])]
            rows[-1]["pair_speedups"] = pairs
        print(json.dumps({"variant": name, "baseline": base["runs_s_per_step"], "current": new["runs_s_per_step"],
                          "speedup": rows[-1]["speedup"]}), flush=True)
    busy = {}
    if args["neighbour"]:
        sides = [("baseline", base_dir, [], "recipe"), ("current", ROOT, [], "recipe")]
        if "recipe_passive" in variants:
            sides.append(("current_passive", ROOT, variants["recipe_passive"], "recipe_passive"))
        runs: Dict[str, List[Dict]] = {side: [] for side, *_ in sides}
        alone_runs: Dict[str, List[Dict]] = {side: [] for side, *_ in sides}
        for _ in range(repeats):
            for side, root, ov, _alone in sides:
                if lockstep:  # in turns: the version alone (threads fixed to the cores) and the version beside a
                    # neighbour that is busy in its turns (its own thread policy)
                    a, b = _measure_lockstep([(root, _pinned(ov)), (root, ov, True)], data_dir, steps, warmup, log)
                    alone_runs[side].append(a)
                    runs[side].append(b)
                    continue
                with Neighbour():
                    runs[side].append(_measure(root, data_dir, ov, steps, warmup, log))
        for side, root, ov, alone_variant in sides:
            m = _repeated(runs[side])
            if lockstep:
                alone = _repeated(alone_runs[side])["s_per_step"]
            else:
                alone_row = next(r for r in rows if r["variant"] == alone_variant)
                alone = alone_row["baseline" if side == "baseline" else "current"]["s_per_step"]
            busy[side] = {"with_neighbour": m, "alone_s_per_step": alone, "slowdown": m["s_per_step"] / alone}
            if lockstep:
                busy[side]["alone"] = _repeated(alone_runs[side])
                busy[side]["pair_slowdowns"] = [b["s_per_step"] / a["s_per_step"]
                                                for a, b in zip(alone_runs[side], runs[side])]
            print(side, json.dumps({"runs": m["runs_s_per_step"], "slowdown": busy[side]["slowdown"]}), flush=True)
    return rows, busy


def _report(args: Dict, out: Path, rows: List[Dict], busy: Dict) -> None:
    """Write ``train_speed.json`` and ``train_speed.md`` under ``out``."""
    steps, warmup, repeats, lockstep = _settings(args)
    report = {"baseline_commit": str(args["baseline"]), "steps": steps, "warmup": warmup, "repeats": repeats,
              "rows": rows, "neighbour": busy, "cores": os.cpu_count()}
    write_json_atomic(out / "train_speed.json", report)
    steal = [r.get("steal_share") for row in rows for side in ("baseline", "current") for r in row[side]["runs"]]
    steal = [v for v in steal if v is not None]
    how = (f"{repeats} lockstep runs (both versions at once, taking turns of 4 steps, each step alone on the "
           f"machine; torch threads fixed to the {len(os.sched_getaffinity(0))} cores on both sides) per variant, their median"
           if lockstep else f"{repeats} alternating runs per version (their median)")
    md = [f"Training speed, `experiment=synthetic_cpu` variants: commit `{args['baseline']}` against the current code, "
          f"median of {steps} steps after {warmup} warm-up steps per run, {how}; every run in the json; one "
          f"benchmark run on {os.cpu_count()} cores."
          + (f" CPU time taken by the host (steal) during the runs: {100 * min(steal):.0f}-{100 * max(steal):.0f}%."
             if steal else ""), "",
          "| variant | baseline s/step | current s/step | steps/min baseline | steps/min current | speed-up |",
          "|---|---|---|---|---|---|"]
    for r in rows:
        b, c = r["baseline"]["s_per_step"], r["current"]["s_per_step"]
        pairs = " (runs: " + ", ".join(f"{v:.2f}x" for v in r["pair_speedups"]) + ")" if r.get("pair_speedups") else ""
        md.append(f"| {r['variant']} | {b:.3f} | {c:.3f} | {60 / b:.0f} | {60 / c:.0f} | {r['speedup']:.2f}x{pairs} |")
    if busy:
        md += ["", "Beside one busy neighbour process (the recipe"
               + ("; lockstep runs of each version alone and beside a neighbour that is busy in its turns)"
                  if lockstep else ")") + ":", "",
               "| code | alone s/step | with neighbour s/step | slowdown |", "|---|---|---|---|"]
        for side, b in busy.items():
            # a run in which the host took over 10 % of the CPU (steal) says it: its ratio is the host's noise
            stolen = [max(a.get("steal_share") or 0.0, n.get("steal_share") or 0.0)
                      for a, n in zip(b.get("alone", {}).get("runs", []), b["with_neighbour"]["runs"])]
            pairs = (" (runs: " + ", ".join(f"{v:.2f}x" + (f" [host steal {100 * st:.0f}%]" if st > 0.1 else "")
                                            for v, st in zip(b["pair_slowdowns"], stolen)) + ")"
                     if b.get("pair_slowdowns") else "")
            md.append(f"| {side} | {b['alone_s_per_step']:.3f} | {b['with_neighbour']['s_per_step']:.3f} | "
                      f"{b['slowdown']:.2f}x{pairs} |")
    write_text_atomic(out / "train_speed.md", "\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    main()
