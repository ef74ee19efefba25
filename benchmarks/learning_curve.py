"""Learning curves: train a recipe over several seeds, score every kept checkpoint on held-out rooms.

    python benchmarks/learning_curve.py name=NAME [overrides="backbone=colour_pool ..."] [steps=1200]
        [every=400] [seeds=[0,1,2]] [data=data/synthetic] [scenes=[synth_0056,...]] [protocol=atlas_fixed]
        [threads=2|auto] [work=outputs/learning_curve] [out=benchmarks/results/learning_curve] [reuse=true]
        [score_every=N]   # score only the checkpoints at multiples of N steps (and the last); default every
    python benchmarks/learning_curve.py table=true [out=...]     # only re-draw the table / plot of every variant

For each seed:

1. ``python train.py <overrides> seed=S trainer.max_steps=steps checkpoint_every_n_steps=every
   keep_checkpoints=true`` (the recipe is ``experiment=synthetic_cpu`` unless the overrides
   say otherwise), logging its wall time;
2. ``python evaluate.py ckpt=<step checkpoint> data=... scenes=... protocol=atlas_fixed`` for
   every kept checkpoint (every ``every`` steps and the last), reading F, TSDF L1 and, with a
   semantic head, mIoU (ScanNet-20 and NYU40; mean over the held-out rooms) from ``metrics_<protocol>.json``.

Writes ``<out>/<name>.json`` (per seed, per step: F, L1, mIoU, per-room scores, wall time, the exact
commands) and then re-draws ``<out>/curves.png`` (F, L1 and mIoU against steps, mean and spread over
seeds, one line per variant, matplotlib) and ``<out>/table.md`` (each variant at each step:
mean +- std over seeds and the number of seeds) from every ``<out>/*.json``. With
``reuse=true`` a seed whose checkpoints and scores already exist under ``work`` is not redone.
The held-out rooms default to the last ``val_scenes`` of ``conf/data/synthetic.yaml``.
"""

from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Dict, List

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from atlas.evaluation.invoke import display_command, read_metrics, run_evaluate, scenes_override  # noqa: E402
from atlas.runtime.cli import tool_args  # noqa: E402
from atlas.runtime.io import write_json_atomic, write_text_atomic  # noqa: E402


def held_out_scenes() -> List[str]:
    """The held-out rooms of the default dataset (conf/data/synthetic.yaml), as training splits them."""
    from omegaconf import OmegaConf

    from atlas.data.synthetic_dataset import synthetic_split

    ds = OmegaConf.load(ROOT / "conf" / "data" / "synthetic.yaml").dataset
    return synthetic_split(int(ds.num_scenes), int(ds.val_scenes))[1]


def _thread_env(threads) -> Dict[str, str]:
    env = dict(os.environ)
    if str(threads).lower() == "auto":  # torch_threads=auto: the run chooses (and follows the load)
        env.pop("OMP_NUM_THREADS", None)
    else:
        env["OMP_NUM_THREADS"] = str(threads)
    return env


def _run(cmd: List[str], log: Path, threads: int) -> float:
    env = _thread_env(threads)
    t0 = time.time()
    with open(log, "a") as fh:
        fh.write("$ " + " ".join(shlex.quote(c) for c in cmd) + "\n")
        fh.flush()
        proc = subprocess.run(cmd, cwd=str(ROOT), stdout=fh, stderr=subprocess.STDOUT, env=env)
    if proc.returncode:
        raise SystemExit(f"learning_curve: command failed (exit {proc.returncode}), see {log}:\n  {' '.join(cmd)}")
    return time.time() - t0


def _step_checkpoints(ckpt_dir: Path, steps: int) -> Dict[int, Path]:
    found = {int(p.stem.split("_")[1]): p for p in ckpt_dir.glob("step_*.ckpt")}
    if steps not in found and (ckpt_dir / "last.ckpt").is_file():
        found[steps] = ckpt_dir / "last.ckpt"
    return dict(sorted(found.items()))


#: what a step records from the evaluation's mean, and under which name (mIoU only with a semantic head)
SCORES = {"F": "fscore", "L1": "l1", "mIoU": "miou_scannet20", "mIoU_nyu40": "miou_nyu40"}


def score(ckpt: Path, data: str, scenes: List[str], out: Path, protocol: str, threads: int, log: Path) -> Dict[str, Any]:
    """F, L1 and (with a semantic head) mIoU of one checkpoint on ``scenes``, evaluated once into ``out``."""
    if (out / f"metrics_{protocol}.json").is_file():
        rec = read_metrics(out, protocol)
    else:
        overrides = [f"ckpt={ckpt}", f"pred={out}", f"data={data}", scenes_override(scenes), "pictures=false",
                     "depth_metrics=false", f"torch_threads={threads}"]
        with open(log, "a") as fh:
            fh.write("$ " + display_command(overrides + [f"protocol={protocol}"]) + "\n")
            fh.flush()
            _, rec = run_evaluate(overrides, out, protocol=protocol, cwd=ROOT, stdout=fh, env=_thread_env(threads))
    method = "atlas"

    def pick(r: Dict[str, Any]) -> Dict[str, Any]:
        return {name: r[key] for name, key in SCORES.items() if key in r}

    per_scene = {s: pick(r) for s, r in rec["per_scene"][method].items()}
    return dict(pick(rec["mean"][method]), scenes=per_scene)


def run_variant(args: Dict[str, Any]) -> Path:
    name = str(args["name"])
    overrides = shlex.split(str(args["overrides"] or ""))
    seeds = [int(s) for s in (args["seeds"] if isinstance(args["seeds"], list) else [args["seeds"]])]
    steps, every = int(args["steps"]), int(args["every"])
    threads = "auto" if str(args["threads"]).lower() == "auto" else int(args["threads"])
    scenes = list(args["scenes"] or held_out_scenes())
    work = Path(args["work"]) / name
    out = Path(args["out"])
    out.mkdir(parents=True, exist_ok=True)
    result_path = out / f"{name}.json"
    result: Dict[str, Any] = json.loads(result_path.read_text()) if result_path.is_file() else {}
    result.update({"name": name, "overrides": overrides, "steps": steps, "every": every, "scenes": scenes,
                   "protocol": args["protocol"], "data": str(args["data"]), "threads": threads})
    result.setdefault("seeds", {})
    for seed in seeds:
        run_dir = work / f"seed{seed}"
        log = run_dir / "log.txt"
        run_dir.mkdir(parents=True, exist_ok=True)
        entry = result["seeds"].get(str(seed), {}) if args["reuse"] else {}
        train_cmd = [sys.executable, "train.py", *overrides, f"seed={seed}", f"trainer.max_steps={steps}",
                     f"checkpoint_every_n_steps={every}", "keep_checkpoints=true", f"torch_threads={threads}",
                     f"hydra.run.dir={run_dir / 'train'}", "trainer.enable_progress_bar=false"]
        ckpts = _step_checkpoints(run_dir / "train" / "checkpoints", steps)
        if not (args["reuse"] and steps in ckpts and "train_wall_s" in entry):
            print(f"learning_curve {name}: training seed {seed} ({steps} steps)", flush=True)
            entry = {"train_cmd": train_cmd, "train_wall_s": _run(train_cmd, log, threads)}
            ckpts = _step_checkpoints(run_dir / "train" / "checkpoints", steps)
        entry.setdefault("steps", {})
        score_every = int(args["score_every"] or every)
        for step, ckpt in ckpts.items():
            if str(step) in entry["steps"] and args["reuse"]:
                continue
            if step % score_every and step != steps:
                continue
            t0 = time.time()
            s = score(ckpt, str(args["data"]), scenes, run_dir / f"eval_{step:06d}", str(args["protocol"]), threads, log)
            s["eval_wall_s"] = time.time() - t0
            entry["steps"][str(step)] = s
            miou = f", mIoU {s['mIoU']:.3f}" if s.get("mIoU") is not None else ""
            print(f"learning_curve {name}: seed {seed} step {step}: F {s['F']:.3f}, L1 {s['L1']:.3f}{miou}", flush=True)
        result["seeds"][str(seed)] = entry
        write_json_atomic(result_path, result)
    return result_path


def _stats(values: List[float]) -> Dict[str, float]:
    import numpy as np

    a = np.asarray(values, dtype=np.float64)
    return {"mean": float(a.mean()), "std": float(a.std(ddof=1)) if len(a) > 1 else 0.0,
            "min": float(a.min()), "max": float(a.max()), "n": int(len(a))}


def summarise(out: Path) -> None:
    """``table.md`` and ``curves.png`` from every variant's json in ``out``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    variants = []
    for p in sorted(out.glob("*.json")):
        rec = json.loads(p.read_text())
        if "seeds" in rec:
            variants.append(rec)
    if not variants:
        return
    lines = ["# Learning curves", "",
             f"Held-out rooms, protocol `{variants[0]['protocol']}`; mean ± std over seeds (n = seeds). "
             "Made by `python benchmarks/learning_curve.py`.", "",
             "| variant | step | F | L1 | mIoU (ScanNet-20) | n | train min / seed | overrides |",
             "|---|---|---|---|---|---|---|---|"]
    fig, axes = plt.subplots(1, 3, figsize=(16, 4))
    for rec in variants:
        by_step: Dict[int, Dict[str, List[float]]] = {}
        walls = [e["train_wall_s"] for e in rec["seeds"].values() if "train_wall_s" in e]
        for e in rec["seeds"].values():
            for step, s in e.get("steps", {}).items():
                d = by_step.setdefault(int(step), {"F": [], "L1": [], "mIoU": []})
                for metric in d:
                    if s.get(metric) is not None:  # mIoU: only runs with a semantic head
                        d[metric].append(s[metric])
        steps = sorted(by_step)
        for i, (metric, ax) in enumerate(zip(("F", "L1", "mIoU"), axes)):
            if not all(by_step[k][metric] for k in steps):
                continue
            st = [_stats(by_step[k][metric]) for k in steps]
            m = [s["mean"] for s in st]
            ax.plot(steps, m, marker="o", label=rec["name"])
            ax.fill_between(steps, [s["min"] for s in st], [s["max"] for s in st], alpha=0.15)
        wall = f"{sum(walls) / len(walls) / 60:.1f}" if walls else "-"
        for k in steps:
            f, l1 = _stats(by_step[k]["F"]), _stats(by_step[k]["L1"])
            miou = by_step[k]["mIoU"]
            m = _stats(miou) if miou else None
            mtxt = f"{m['mean']:.3f} ± {m['std']:.3f}" if m else "—"
            lines.append(f"| {rec['name']} | {k} | {f['mean']:.3f} ± {f['std']:.3f} | {l1['mean']:.3f} ± {l1['std']:.3f} "
                         f"| {mtxt} | {f['n']} | {wall if k == steps[-1] else ''} | `{' '.join(rec['overrides'])}` |")
    for ax, metric in zip(axes, ("F-score (higher is better)", "TSDF L1 (lower is better)",
                                 "mIoU, ScanNet-20 (higher is better)")):
        ax.set_xlabel("training steps")
        ax.set_title(metric)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    if not axes[2].lines:
        axes[2].text(0.5, 0.5, "no run with a semantic head", ha="center", va="center", transform=axes[2].transAxes)
    fig.suptitle(f"held-out rooms, protocol {variants[0]['protocol']}; shaded = min..max over seeds")
    fig.tight_layout()
    tmp = out / ".curves.png.tmp"
    fig.savefig(tmp, dpi=110, format="png")
    os.replace(tmp, out / "curves.png")
    plt.close(fig)
    write_text_atomic(out / "table.md", "\n".join(lines) + "\n")
    print(f"learning_curve: {out / 'table.md'}, {out / 'curves.png'}")


def main(argv=None) -> None:
    args = tool_args(argv, {"name": None, "overrides": "", "steps": 1200, "every": 400, "seeds": [0, 1, 2],
                           "data": "data/synthetic", "scenes": None, "protocol": "atlas_fixed", "threads": 2,
                           "work": "outputs/learning_curve", "out": "benchmarks/results/learning_curve",
                           "reuse": True, "table": False, "score_every": None}, __doc__)
    if not args["table"]:
        if not args["name"]:
            raise SystemExit("learning_curve: name=NAME is required (or table=true)")
        run_variant(args)
    summarise(Path(args["out"]))


if __name__ == "__main__":
    main()
