"""The losses of seeded training steps: a baseline commit against the current code, through ``run_training``.

    python benchmarks/seeded_losses.py [baseline=26e138f] [steps=20] [variants=[recipe,recipe_fp32,recipe_one_worker]]
        [out=benchmarks/results]

A speed-up of the training step should not change what is learned. This runs the first ``steps``
steps of ``experiment=synthetic_cpu`` (Lightning, data loader, seeded sampling, the optimiser) with the
code of commit ``baseline`` (a ``git worktree`` of it, the same Python environment) and with the current
code, each in its own process on the same generated rooms, with ``torch_threads=2`` on both sides (the
thread count changes the rounding of parallel sums), and compares the loss of every step: the largest
relative difference, and whether the two sequences are equal to the last bit.

Variants (any of ``trees.RECIPE_VARIANTS``; by default these three): ``recipe`` (bf16 autocast, as trained),
``recipe_fp32`` (``trainer.precision=32``) and ``recipe_one_worker`` (one data loader process,
``data.num_workers=1``: as beside a busy neighbour, where the current code computes the feature volume in
that process). The baseline must have the package's current layout (see ``train_speed.py``).
Writes ``seeded_losses.json`` and ``seeded_losses.md``.
"""

from __future__ import annotations

import json
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Dict, List

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from atlas.runtime.cli import tool_args  # noqa: E402
from atlas.runtime.io import write_json_atomic, write_text_atomic  # noqa: E402
from trees import baseline_worktree, run_tagged, variant_overrides  # noqa: E402

_RUNNER = r"""
import json, os, sys
root, data_dir, out_dir, steps = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
overrides = json.loads(sys.argv[5])
sys.path.insert(0, root)
from atlas.runtime.threads import prepare_openmp
prepare_openmp([])
import pytorch_lightning as pl
from hydra import compose, initialize_config_dir
from atlas.training.run import run_training
with initialize_config_dir(config_dir=os.path.join(root, "conf"), version_base="1.3"):
    cfg = compose("train", overrides=["experiment=synthetic_cpu", f"paths.data_dir={data_dir}", f"out_dir={out_dir}",
                                      f"trainer.max_steps={steps}", "trainer.enable_progress_bar=false",
                                      "torch_threads=2", "checkpoint_every_n_steps=100000"] + overrides)
losses = []
class Losses(pl.Callback):
    def on_train_batch_end(self, trainer, module, outputs, batch, batch_idx):
        losses.append(float(outputs["loss"] if isinstance(outputs, dict) else outputs))
run_training(cfg, callbacks=[Losses()])
print("LOSSES " + json.dumps(losses))
"""


def _losses(root: Path, data_dir: Path, overrides: List[str], steps: int, log: Path) -> List[float]:
    work = Path(tempfile.mkdtemp(prefix="atlas_losses_"))
    try:
        return run_tagged(root, _RUNNER, [root, data_dir, work, steps, json.dumps(overrides)], "LOSSES", log,
                          f"{root} {overrides}")
    finally:
        shutil.rmtree(work, ignore_errors=True)


def main(argv=None) -> None:
    args = tool_args(argv, {"baseline": "26e138f", "steps": 20, "variants": ["recipe", "recipe_fp32", "recipe_one_worker"],
                            "data": None, "out": "benchmarks/results"}, __doc__)
    variants = variant_overrides(args["variants"])
    out = ROOT / args["out"]
    out.mkdir(parents=True, exist_ok=True)
    log = out / "seeded_losses.log"
    log.write_text("")
    data_dir = Path(args["data"]) if args["data"] else Path(tempfile.mkdtemp(prefix="atlas_losses_data_"))
    steps = int(args["steps"])
    rows: List[Dict] = []
    with baseline_worktree(args["baseline"]) as base_dir:
        for name, ov in variants.items():
            base = _losses(base_dir, data_dir, ov, steps, log)
            new = _losses(ROOT, data_dir, ov, steps, log)
            rel = max(abs(a - b) / max(abs(a), 1e-12) for a, b in zip(base, new))
            rows.append({"variant": name, "baseline": base, "current": new, "max_rel_diff": rel,
                         "bitwise_equal": base == new})
            print(json.dumps(rows[-1]), flush=True)
    write_json_atomic(out / "seeded_losses.json", {"baseline_commit": str(args["baseline"]), "steps": steps,
                                                   "rows": rows})
    md = [f"Losses of the first {steps} seeded training steps of `experiment=synthetic_cpu` through `run_training`, "
          f"commit `{args['baseline']}` against the current code, 2 torch threads on both sides:", "",
          "| variant | max relative difference | equal to the last bit | first loss | last loss |", "|---|---|---|---|---|"]
    for r in rows:
        md.append(f"| {r['variant']} | {r['max_rel_diff']:.1e} | {'yes' if r['bitwise_equal'] else 'no'} | "
                  f"{r['current'][0]:.6f} | {r['current'][-1]:.6f} |")
    write_text_atomic(out / "seeded_losses.md", "\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    main()
