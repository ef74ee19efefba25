"""Training-step time of a recipe on this machine: fp32 vs bf16 autocast, 1 vs 2 torch threads.

    python benchmarks/train_step.py [experiment=synthetic_cpu] [steps=6] [out=benchmarks/results]

Uses one generated synthetic room (made in a temporary folder) and the recipe's
real sample size. Prints the median seconds per step (forward + loss +
backward + Adam), the bf16 / fp32 speed ratio measured in the same run, and
the relative difference of the loss between the two precisions at identical
weights and batch. Writes ``train_step.json`` and ``train_step.md``.
"""

from __future__ import annotations

import copy
import json
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from atlas.runtime.cli import tool_args  # noqa: E402
from benchmarks.common import recipe_sample, train_step  # noqa: E402


def main(argv=None) -> None:
    args = tool_args(argv, {"experiment": "synthetic_cpu", "steps": 6, "out": "benchmarks/results"}, __doc__)
    model, batch, cfg, dm = recipe_sample([f"experiment={args['experiment']}"])
    t0 = time.perf_counter()
    for _ in range(3):
        dm.train_set[0]
    load_s = (time.perf_counter() - t0) / 3

    def step(m, opt, dtype):
        return train_step(m, opt, batch, dtype == "bf16")

    results = {}
    state = copy.deepcopy(model.state_dict())
    for threads in (1, 2):
        torch.set_num_threads(threads)
        for dtype in ("fp32", "bf16"):
            model.load_state_dict(state)
            model.train()
            opt = torch.optim.Adam(model.parameters(), lr=1e-3)
            step(model, opt, dtype)  # warm-up
            times = []
            for _ in range(int(args["steps"])):
                t = time.perf_counter()
                step(model, opt, dtype)
                times.append(time.perf_counter() - t)
            results[f"{dtype}_threads{threads}"] = statistics.median(times)
    # loss agreement at identical weights / batch (eval-mode batchnorm so the two passes see the same statistics)
    model.load_state_dict(state)
    model.eval()
    with torch.no_grad():
        ref = _loss(model, batch, False)
        low = _loss(model, batch, True)
    report = {
        "experiment": args["experiment"], "grid_dims": list(cfg.grid_dims), "num_frames": int(cfg.num_frames),
        "image_size": list(cfg.image_size), "seconds_per_step": results,
        "bf16_speedup_threads1": results["fp32_threads1"] / results["bf16_threads1"],
        "bf16_speedup_threads2": results["fp32_threads2"] / results["bf16_threads2"],
        "loss_fp32": ref, "loss_bf16": low, "loss_rel_diff": abs(low - ref) / max(abs(ref), 1e-12),
        "sample_load_seconds": load_s, "torch": torch.__version__,
    }
    out = ROOT / args["out"]
    out.mkdir(parents=True, exist_ok=True)
    (out / "train_step.json").write_text(json.dumps(report, indent=2) + "\n")
    md = [f"Training step, `experiment={args['experiment']}` ({report['num_frames']} frames "
          f"{report['image_size'][0]}x{report['image_size'][1]}, grid {'x'.join(map(str, report['grid_dims']))}):", "",
          "| threads | fp32 s/step | bf16 s/step | bf16 speed-up |", "|---|---|---|---|"]
    for t in (1, 2):
        md.append(f"| {t} | {results[f'fp32_threads{t}']:.3f} | {results[f'bf16_threads{t}']:.3f} | "
                  f"{report[f'bf16_speedup_threads{t}']:.2f}x |")
    md += ["", f"Loss fp32 {ref:.5f} vs bf16 {low:.5f} (relative difference {report['loss_rel_diff']:.2e}); "
               f"loading one sample {load_s:.3f} s."]
    (out / "train_step.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))


def _loss(model, batch, bf16: bool) -> float:
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        outputs, context = model(batch)
        losses = model.losses(outputs, batch, context)
    return float(torch.stack([v.float() for v in losses.values()]).sum())


if __name__ == "__main__":
    main()
