"""``torch.compile`` of the recipe's 3D CNN on the CPU: is it worth it for training?

    python benchmarks/decoder_compile.py [threads=2] [reps=8] [out=benchmarks/results]

The 3D CNN of ``experiment=synthetic_cpu`` (16-32-64-128 channels, one block per stage, channels-last) on
a (1, 10, 64, 64, 32) volume: forward + a loss + backward under bf16 autocast, in training mode, eager
and compiled (the default inductor backend). Median seconds per step after warm-up, and the time the
first compiled call took (the compile). Writes ``decoder_compile.json`` and ``decoder_compile.md``.
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from atlas.runtime.cli import tool_args  # noqa: E402
from atlas.runtime.io import write_json_atomic, write_text_atomic  # noqa: E402


def _step(model, x) -> None:
    with torch.autocast("cpu", dtype=torch.bfloat16):
        loss = sum(o.float().square().mean() for o in model(x))
    loss.backward()


def _median_step(model, x, reps: int) -> float:
    times = []
    for i in range(reps + 2):
        s = time.perf_counter()
        _step(model, x)
        if i >= 2:  # warm-up
            times.append(time.perf_counter() - s)
    return statistics.median(times)


def main(argv=None) -> None:
    args = tool_args(argv, {"threads": 2, "reps": 8, "out": "benchmarks/results"}, __doc__)
    from atlas.decoders.encoder_decoder import EncoderDecoder3d

    torch.set_num_threads(int(args["threads"]))
    torch.manual_seed(0)
    model = EncoderDecoder3d(10, [16, 32, 64, 128], [1, 1, 1, 1], [1, 1, 1], channels_last=True).train()
    x = torch.randn(1, 10, 64, 64, 32).to(memory_format=torch.channels_last_3d)
    eager = _median_step(model, x, int(args["reps"]))
    compiled = torch.compile(model)
    s = time.perf_counter()
    _step(compiled, x)
    compile_s = time.perf_counter() - s
    fast = _median_step(compiled, x, int(args["reps"]))
    report = {"threads": int(args["threads"]), "reps": int(args["reps"]), "eager_s": eager, "compiled_s": fast,
              "first_compiled_call_s": compile_s, "torch": torch.__version__}
    out = ROOT / args["out"]
    write_json_atomic(out / "decoder_compile.json", report)
    md = [f"The recipe's 3D CNN, forward + backward under bf16 autocast ({args['threads']} threads, median of "
          f"{args['reps']} steps):", "", "| | s/step |", "|---|---|", f"| eager | {eager:.3f} |",
          f"| torch.compile | {fast:.3f} |", f"| first compiled call (the compile) | {compile_s:.1f} |"]
    write_text_atomic(out / "decoder_compile.md", "\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    main()
