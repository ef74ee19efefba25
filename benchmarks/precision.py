"""fp32 against bf16, plain against channels-last: on the machine at hand and under the AVX2 emulation, in one run.

    python benchmarks/precision.py [steps=4] [threads=2] [timeout_s=150] [out=benchmarks/results]

Three measurements, each in fp32 and bf16 autocast, with the default layout and channels-last:

* ``conv``: one ``Conv3d(32, 32, 3)`` forward on a 32-channel 64x64x32 volume;
* ``decoder``: a full-size inference pass of the CPU recipe's 3D CNN (``experiment=synthetic_cpu``:
  channels 16-128) on a 200x200x52 grid (the SPEC test room at 8 cm), as reconstruction runs it
  (batchnorm folded, ``fused_for_inference``; bf16 means bf16 weights);
* ``step``: seconds per training step of the CPU recipe (forward, losses, backward, Adam), median
  of ``steps`` after one warm-up step (a bf16 step slower than 10 s is measured once).

Each configuration runs in a child process with ``timeout_s``; one that runs out is recorded as
"> timeout_s". The whole set runs twice: as the machine is, and with ``ATEN_CPU_CAPABILITY=avx2
ONEDNN_MAX_CPU_ISA=AVX2`` (the emulation of a CPU without AVX-512). On a machine that has no
AVX-512 itself the two are the same machine, and the emulated run is skipped (the report says so).
Writes ``precision.json`` and ``precision.md``; the CPU is named in both.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from atlas.runtime.cli import tool_args  # noqa: E402
from benchmarks.common import machine_info, recipe_config, recipe_sample, scratch_dir, train_step  # noqa: E402

EMULATION = {"ATEN_CPU_CAPABILITY": "avx2", "ONEDNN_MAX_CPU_ISA": "AVX2"}
KINDS = ("conv", "decoder", "step")
CONFIGS = [(p, cl) for p in ("fp32", "bf16") for cl in (False, True)]


def _time(fn, reps: int, slow_s: float = 10.0) -> float:
    t = time.perf_counter()
    fn()  # warm-up (oneDNN builds its primitives)
    first = time.perf_counter() - t
    if first > slow_s:
        return first
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def child_conv(precision: str, channels_last: bool, reps: int) -> float:
    conv = torch.nn.Conv3d(32, 32, 3, padding=1)
    x = torch.randn(1, 32, 64, 64, 32)
    if channels_last:
        conv = conv.to(memory_format=torch.channels_last_3d)
        x = x.to(memory_format=torch.channels_last_3d)

    def run():
        with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"):
            conv(x)
    return _time(run, reps)


def child_decoder(precision: str, channels_last: bool, reps: int) -> float:
    from omegaconf import OmegaConf

    from atlas.model.module import AtlasModel

    torch.manual_seed(0)
    cfg = recipe_config(scratch_dir("atlas_prec_"), ["experiment=synthetic_cpu",
                                                     f"decoder.channels_last={str(channels_last).lower()}"])
    model = AtlasModel(OmegaConf.to_container(cfg, resolve=True)).eval()  # no rooms needed: random weights
    dtype = torch.bfloat16 if precision == "bf16" else None
    dec = model.decoder.fused_for_inference(dtype=dtype, channels_last=channels_last)
    x = torch.randn(1, dec.in_channels, 200, 200, 52)

    def run():
        with torch.no_grad():
            dec(x)
    return _time(run, reps)


def child_step(precision: str, channels_last: bool, reps: int) -> float:
    model, batch, _, _ = recipe_sample(["experiment=synthetic_cpu", f"decoder.channels_last={str(channels_last).lower()}"],
                                       prefix="atlas_prec_")
    model.train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    return _time(lambda: train_step(model, opt, batch, precision == "bf16"), reps)


def _run_child(kind: str, precision: str, channels_last: bool, reps: int, env: dict, timeout_s: float):
    cmd = [sys.executable, __file__, "child=" + kind, f"precision={precision}",
           f"channels_last={str(channels_last).lower()}", f"steps={reps}"]
    t = time.perf_counter()
    try:
        done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return {"seconds": None, "timed_out": True, "wall_s": time.perf_counter() - t}
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{done.stderr[-3000:]}")
    out = json.loads(done.stdout.strip().splitlines()[-1])
    return {"seconds": out["seconds"], "timed_out": False, "wall_s": time.perf_counter() - t,
            "capability": out["capability"], "native_bf16": out["native_bf16"]}


def _fmt(row) -> str:
    return f"> {row['limit_s']:.0f}" if row["timed_out"] else f"{row['seconds']:.3f}"


def main(argv=None) -> None:
    args = tool_args(argv, {"steps": 4, "threads": 2, "timeout_s": 150, "out": "benchmarks/results", "child": None,
                           "precision": "fp32", "channels_last": False}, __doc__)
    if args["child"]:
        from atlas.runtime.precision import native_bf16

        torch.set_num_threads(int(os.environ.get("ATLAS_BENCH_THREADS", "2")))
        fn = {"conv": child_conv, "decoder": child_decoder, "step": child_step}[args["child"]]
        s = fn(str(args["precision"]), bool(args["channels_last"]), int(args["steps"]))
        print(json.dumps({"seconds": s, "capability": str(torch.backends.cpu.get_cpu_capability()),
                          "native_bf16": native_bf16("cpu")[1]}))
        return

    from atlas.runtime.precision import native_bf16

    info = machine_info()
    native, why = native_bf16("cpu")
    has_avx512 = "avx512f" in Path("/proc/cpuinfo").read_text()
    threads = {"ATLAS_BENCH_THREADS": str(int(args["threads"]))}
    machines = {"as is": dict(os.environ, **threads)}
    if has_avx512:
        machines["AVX2 emulation"] = dict(os.environ, **threads, **EMULATION)
    timeout = float(args["timeout_s"])
    rows = []
    for mname, env in machines.items():
        for kind in KINDS:
            reps = int(args["steps"]) if kind == "step" else 5
            for precision, cl in CONFIGS:
                r = _run_child(kind, precision, cl, reps, env, timeout)
                r.update(machine=mname, kind=kind, precision=precision, channels_last=cl, limit_s=timeout)
                rows.append(r)
                print(f"{mname:15s} {kind:8s} {precision} channels_last={cl}: {_fmt(r)} s", flush=True)
    report = {"machine": info, "threads": int(args["threads"]), "timeout_s": timeout, "native_bf16": native, "why": why, "cpu_has_avx512": has_avx512,
              "emulation": EMULATION, "rows": rows}
    if not has_avx512:
        report["note"] = "this CPU has no AVX-512: the AVX2 emulation would be the same machine, so it was not run twice"
    out = ROOT / args["out"]
    out.mkdir(parents=True, exist_ok=True)
    from atlas.runtime.io import write_json_atomic, write_text_atomic

    write_json_atomic(out / "precision.json", report)
    md = [f"fp32 against bf16 autocast, default layout against channels-last, on {info['cpu']} "
          f"({info['cores']} cores, {int(args['threads'])} torch threads, 1-min load average {info['load_avg_1min']:.1f} at the "
          f"start; torch {info['torch']}): `python benchmarks/precision.py threads={int(args['threads'])} "
          f"timeout_s={timeout:.0f}`.",
          f"`precision=auto` on this machine: {'bf16' if native else 'fp32'} ({why}).", ""]
    if not has_avx512:
        md += [report["note"] + ".", ""]
    md += ["| machine | measurement | fp32 | fp32 channels-last | bf16 | bf16 channels-last | bf16 / fp32 |",
           "|---|---|---|---|---|---|---|"]
    names = {"conv": "one Conv3d(32, 32, 3), 64x64x32 (s)", "decoder": "decoder pass, 200x200x52 (s)",
             "step": "training step, synthetic_cpu (s)"}
    for mname in machines:
        for kind in KINDS:
            cells = {(r["precision"], r["channels_last"]): r for r in rows if r["machine"] == mname and r["kind"] == kind}
            f32, b16 = cells[("fp32", False)], cells[("bf16", False)]
            ratio = (f"{b16['seconds'] / f32['seconds']:.0f}x" if not b16["timed_out"]
                     else f"> {b16['limit_s'] / f32['seconds']:.0f}x")
            md.append(f"| {mname} | {names[kind]} | " + " | ".join(_fmt(cells[c]) for c in CONFIGS) + f" | {ratio} |")
    write_text_atomic(out / "precision.md", "\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    main()
