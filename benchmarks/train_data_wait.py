"""Training on the CPU recipe: seconds per step and the share of time spent waiting for data.

    python benchmarks/train_data_wait.py [experiment=synthetic_cpu] [steps=40] [num_scenes=4] [out=benchmarks/results]

Trains the recipe as ``train.py`` does (:func:`atlas.training.run.run_training`,
its loader workers included) on a few freshly generated synthetic rooms in a
temporary folder. A callback stamps every batch: *waiting* is the time from the
end of one training batch to the start of the next (the loader's ``next()``
and the host-to-device transfer: the optimizer step is inside the batch), the
step time is start to end. The first ``warmup`` steps are left out.
"""

from __future__ import annotations

import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import pytorch_lightning as pl  # noqa: E402
from common import ROOT, machine_info, write_result  # noqa: E402

from atlas.runtime.cli import tool_args  # noqa: E402


class BatchClock(pl.Callback):
    """Wall-clock stamps of training batch starts and ends."""

    def __init__(self) -> None:
        self.starts: list = []
        self.ends: list = []

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        self.starts.append(time.perf_counter())

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        self.ends.append(time.perf_counter())

    def summary(self, warmup: int) -> dict:
        n = min(len(self.starts), len(self.ends))
        steps = [self.ends[i] - self.starts[i] for i in range(warmup, n)]
        waits = [self.starts[i] - self.ends[i - 1] for i in range(max(1, warmup), n)]
        busy, idle = sum(steps), sum(waits)
        return {"steps_measured": len(steps), "median_step_s": statistics.median(steps),
                "median_wait_s": statistics.median(waits), "max_wait_s": max(waits),
                "seconds_per_step": (busy + idle) / len(steps), "wait_share": idle / (busy + idle)}


def main(argv=None) -> dict:
    args = tool_args(argv, {"experiment": "synthetic_cpu", "steps": 40, "warmup": 5, "num_scenes": 4, "num_workers": None,
                           "out": "benchmarks/results"}, __doc__)
    from hydra import compose, initialize_config_dir

    from atlas.training.run import run_training

    tmp = Path(tempfile.mkdtemp(prefix="atlas_bench_train_"))
    overrides = [f"experiment={args['experiment']}", f"paths.data_dir={tmp}", f"out_dir={tmp / 'run'}",
                 f"data.dataset.num_scenes={int(args['num_scenes'])}", "data.dataset.val_scenes=1",
                 f"trainer.max_steps={int(args['steps'])}", "trainer.enable_progress_bar=false",
                 "++trainer.enable_model_summary=false", "++trainer.limit_val_batches=0", "logger=[csv]"]
    if args["num_workers"] is not None:
        overrides.append(f"data.num_workers={int(args['num_workers'])}")
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("train", overrides=overrides)
    clock = BatchClock()
    t = time.perf_counter()
    try:
        run_training(cfg, callbacks=[clock])
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    total = time.perf_counter() - t
    s = clock.summary(int(args["warmup"]))
    report = {"experiment": args["experiment"], "num_workers": int(cfg.data.num_workers), "grid_dims": list(cfg.grid_dims),
              "num_frames": int(cfg.num_frames), "image_size": list(cfg.image_size), "precision": str(cfg.trainer.precision),
              "total_s_including_scene_generation": total, **s, "machine": machine_info()}
    md = [(f"Training `experiment={args['experiment']}` ({report['num_frames']} frames "
          f"{report['image_size'][0]}x{report['image_size'][1]}, grid {'x'.join(map(str, report['grid_dims']))}, "
          f"{report['precision']}, {report['num_workers']} loader worker(s)), {s['steps_measured']} steps after "
          f"{args['warmup']} warm-up:"), "",
          "| s/step (all) | median step s | median wait s | max wait s | waiting share |", "|---|---|---|---|---|",
          (f"| {s['seconds_per_step']:.3f} | {s['median_step_s']:.3f} | {s['median_wait_s']:.4f} | {s['max_wait_s']:.3f} | "
          f"{100 * s['wait_share']:.1f} % |")]
    write_result(ROOT / args["out"], "train_data_wait", report, "\n".join(md))
    return report


if __name__ == "__main__":
    main()
