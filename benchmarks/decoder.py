"""The 3D CNN over the test grid: dense fp32, dense bf16, tiled (memory-bounded) fp32 and bf16.

    python benchmarks/decoder.py [dims=400,400,104] [dense_dims=200,200,104] [threads=2] [out=benchmarks/results]

The paper's decoder (channels 32-64-128-256, blocks (1,2,3,4) / (3,2,1),
batchnorm in eval mode with non-trivial statistics) on a random 32-channel
volume, under ``torch.no_grad``. Each variant runs once after a warm-up on a
small grid; the peak resident memory *added* by the variant is sampled while
it runs (:class:`common.PeakMemory`).

* ``dims``: the grid of the tiled variants (the test grid by default).
* ``dense_dims``: the grid on which all four variants run, for the ratios
  (dense fp32 on the full test grid needs more memory than a shared 24 GB
  machine should give one process; pass ``dense_dims=400,400,104`` to run it
  anyway).

The tiled and dense outputs are compared (max abs difference of the finest
decoded features, fp32).
"""

from __future__ import annotations

import gc
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import torch  # noqa: E402
from common import ROOT, PeakMemory, gib, int_tuple, machine_info, write_result  # noqa: E402

from atlas.runtime.cli import tool_args  # noqa: E402
from atlas.decoders import EncoderDecoder3d  # noqa: E402


def build_decoder(seed: int = 0) -> EncoderDecoder3d:
    """The paper's decoder in eval mode, with random weights and batchnorm statistics."""
    torch.manual_seed(seed)
    dec = EncoderDecoder3d(32)
    gen = torch.Generator().manual_seed(seed)
    for m in dec.modules():
        if isinstance(m, torch.nn.BatchNorm3d):
            m.running_mean.copy_(torch.randn(m.num_features, generator=gen) * 0.1)
            m.running_var.copy_(torch.rand(m.num_features, generator=gen) + 0.5)
    return dec.eval()


def run_variant(fn, volume: torch.Tensor, bf16_autocast: bool = False):
    """Seconds, peak added memory (bytes) and the result of ``fn(volume)`` under no_grad."""
    gc.collect()
    with PeakMemory() as pm, torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16_autocast):
        t = time.perf_counter()
        out = fn(volume)
        seconds = time.perf_counter() - t
    return seconds, pm.growth_bytes, out


def consume_tiles(dec: EncoderDecoder3d, tile_size):
    """Decode tile by tile and keep only a 1-channel reduction of the finest tiles (what the TSDF head keeps)."""
    def fn(volume: torch.Tensor) -> torch.Tensor:
        out = torch.empty(volume.shape[-3:], dtype=torch.float32)
        for region, decoded in dec.iter_tiles(volume, tile_size):
            out[region] = decoded[-1][0, 0].float()
        return out
    return fn


VARIANTS = ("dense fp32", "dense bf16 (autocast)", "tiled fp32 (folded bn)", "tiled bf16 (folded bn, native bf16)")


def main(argv=None) -> dict:
    args = tool_args(argv, {"dims": "400,400,104", "dense_dims": "200,200,104", "threads": 2, "tile": "64,64,128",
                           "full_fp32": False, "out": "benchmarks/results"}, __doc__)
    torch.set_num_threads(int(args["threads"]))
    dims = int_tuple(args["dims"])
    dense_dims = int_tuple(args["dense_dims"])
    tile = int_tuple(args["tile"])
    dec = build_decoder()
    fused32 = dec.fused_for_inference()
    fused16 = dec.fused_for_inference(torch.bfloat16)
    gen = torch.Generator().manual_seed(0)
    fns = {
        VARIANTS[0]: (lambda v: dec(v)[-1], False),
        VARIANTS[1]: (lambda v: dec(v)[-1], True),
        VARIANTS[2]: (lambda v: fused32.forward_tiled(v, tile)[-1], False),
        VARIANTS[3]: (lambda v: fused16.forward_tiled(v, tile)[-1], False),
    }
    with torch.no_grad():  # warm-up (oneDNN kernels) on a small grid
        for fn, ac in fns.values():
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=ac):
                fn(torch.randn(1, 32, 32, 32, 16))
    rows = []
    vol = torch.randn(1, 32, *dense_dims, generator=gen)
    ref = None
    for name, (fn, ac) in fns.items():
        s, mem, fine = run_variant(fn, vol, ac)
        fine = fine.float()
        if ref is None:
            ref = fine
        err = float((fine - ref).abs().max())
        rows.append({"variant": name, "dims": list(dense_dims), "seconds": s, "peak_added_bytes": mem,
                     "max_abs_diff_vs_dense_fp32": err, "ref_abs_max": float(ref.abs().max())})
        del fine
        print(rows[-1], flush=True)
    del vol, ref
    if dims != dense_dims:  # the memory-bounded path on the full grid, as reconstruct.py runs it
        vol = torch.randn(1, 32, *dims, generator=gen)
        full = [(VARIANTS[3], fused16)] + ([(VARIANTS[2], fused32)] if args["full_fp32"] else [])
        for name, d in full:
            s, mem, _ = run_variant(consume_tiles(d, tile), vol)
            rows.append({"variant": name, "dims": list(dims), "seconds": s, "peak_added_bytes": mem,
                         "max_abs_diff_vs_dense_fp32": None})
            print(rows[-1], flush=True)
        del vol
    by = {r["variant"]: r for r in rows[:4]}
    report = {
        "rows": rows, "tile_size": list(tile), "tile_halos": list(dec.tile_halos),
        "speedup_tiled_bf16_vs_dense_fp32": by[VARIANTS[0]]["seconds"] / by[VARIANTS[3]]["seconds"],
        "speedup_tiled_bf16_vs_dense_bf16": by[VARIANTS[1]]["seconds"] / by[VARIANTS[3]]["seconds"],
        "memory_tiled_bf16_over_dense_fp32": by[VARIANTS[3]]["peak_added_bytes"] / max(1, by[VARIANTS[0]]["peak_added_bytes"]),
        "full_grid_bf16_seconds": next((r["seconds"] for r in rows[4:] if r["variant"] == VARIANTS[3]), None),
        "machine": machine_info(),
    }
    md = [(f"3D CNN (paper decoder, random weights, eval, no grad), {torch.get_num_threads()} threads, tiles "
          f"{'x'.join(map(str, tile))} with halos {tuple(dec.tile_halos)}:"), "",
          "| variant | grid | s | peak added memory (GiB) | max abs diff vs dense fp32 |", "|---|---|---|---|---|"]
    for r in rows:
        d = r["max_abs_diff_vs_dense_fp32"]
        md.append(f"| {r['variant']} | {'x'.join(map(str, r['dims']))} | {r['seconds']:.1f} | "
                  f"{gib(r['peak_added_bytes']):.2f} | {'-' if d is None else f'{d:.1e}'} |")
    md += ["", (f"Same run, grid {'x'.join(map(str, dense_dims))}: tiled bf16 is "
                f"{report['speedup_tiled_bf16_vs_dense_fp32']:.1f}x faster than dense fp32 and "
                f"{report['speedup_tiled_bf16_vs_dense_bf16']:.1f}x faster than dense bf16 autocast, with "
                f"{report['memory_tiled_bf16_over_dense_fp32']:.2f}x its added memory "
                f"(finest output of the comparison runs assembled whole; the full-grid run keeps one channel).")]
    write_result(ROOT / args["out"], "decoder", report, "\n".join(md))
    return report


if __name__ == "__main__":
    main()
