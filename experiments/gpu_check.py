"""One prepared GPU check (about 5 minutes on one H100): the paper's timing table, a few paper training steps, peak memory.

    bash experiments/gpu_check.sh [out=experiments/results] [steps=6] [frames=50]
    python experiments/gpu_check.py dry_run=true       # tiny sizes on the CPU: checks the script end to end

Parts (each timed with CUDA synchronisation, peak memory from
``torch.cuda.max_memory_allocated`` after a reset; a part that fails records its
error and the others still run):

1. ``per_frame``: the paper's first column: ``resnet50_fpn`` (random weights)
   on a 640x480 frame + back-projection of its 160x120, 32-channel features
   into the 400 x 400 x 104 test grid, 16-mixed (fp16 autocast); frames in
   chunks of 16, median over ``frames`` frames.
2. ``per_sequence``: the paper's second column: the 3D CNN + TSDF head over the
   test grid, dense (as the release) and tiled (memory-bounded), 16-mixed.
3. ``train``: ``steps`` optimizer steps of ``experiment=paper`` (50 frames of
   640x480, 160 x 160 x 64 grid at 4 cm, batch 1, one GPU, fp16 autocast with
   a gradient scaler, Adam) on one generated synthetic room; seconds per step.

Target on an H100: at least 3x faster than the paper's Titan RTX figures,
0.071 s per frame and 0.84 s per sequence. Writes ``gpu_check.json`` and
``gpu_check.md`` under ``out``.
"""

from __future__ import annotations

import math
import shutil
import statistics
import sys
import tempfile
import time
import traceback
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))  # common.py: the test grid, the cameras

import torch  # noqa: E402
from common import K_640, ROOT, TEST_GRID, machine_info, room_cameras, write_result  # noqa: E402

from atlas.runtime.cli import tool_args  # noqa: E402
from atlas.geometry.grid import VoxelGrid  # noqa: E402

PAPER_S_PER_FRAME = 0.071
PAPER_S_PER_SEQUENCE = 0.84


class Timer:
    """Wall seconds of a block, synchronising the device before and after."""

    def __init__(self, device: torch.device) -> None:
        self.device = device
        self.seconds = 0.0

    def _sync(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    def __enter__(self) -> "Timer":
        self._sync()
        self._t = time.perf_counter()
        return self

    def __exit__(self, *exc) -> None:
        self._sync()
        self.seconds = time.perf_counter() - self._t


def reset_peak(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)


def peak_gib(device: torch.device) -> float:
    return torch.cuda.max_memory_allocated(device) / 2**30 if device.type == "cuda" else float("nan")


def autocast(device: torch.device):
    dtype = torch.float16 if device.type == "cuda" else torch.bfloat16
    return torch.autocast(device_type=device.type, dtype=dtype)


def build_model(device: torch.device, tiny: bool):
    from atlas.model.module import AtlasModel

    torch.manual_seed(0)
    dec = {"name": "encoder_decoder"}
    if tiny:
        dec.update(channels=[8, 16, 32, 64], encoder_blocks=[1, 1, 1, 1], decoder_blocks=[1, 1, 1])
    cfg = {"backbone": {"name": "light_fpn" if tiny else "resnet50_fpn"}, "accumulator": {"name": "mean"},
           "decoder": dec, "heads": {"tsdf": {}}, "voxel_size_m": 0.04}
    return AtlasModel(cfg).to(device).eval()


@torch.no_grad()
def part_timing(device: torch.device, frames: int, tiny: bool) -> dict:
    """Parts 1 and 2: per-frame and per-sequence seconds of the paper's table."""
    from atlas.geometry.projection import scale_intrinsics

    grid = VoxelGrid(TEST_GRID.origin_m, TEST_GRID.voxel_size_m, (48, 48, 24)) if tiny else TEST_GRID
    W, H = (160, 120) if tiny else (640, 480)
    model = build_model(device, tiny)
    poses = torch.tensor(room_cameras(frames, grid), dtype=torch.float32, device=device)
    K = scale_intrinsics(torch.tensor(K_640, dtype=torch.float32), W / 640, H / 480).to(device)
    images = torch.rand(16, 3, H, W, device=device)
    chunk = 16
    out: dict = {"grid_dims": list(grid.dims), "image_size": [W, H]}
    # warm-up
    model.accumulator.reset(grid, device=device)
    with autocast(device):
        feats, Kf = model.extract_features(images[:2], K[None].repeat(2, 1, 1))
    model.accumulator.add(feats.float(), Kf, poses[:2])
    reset_peak(device)
    model.accumulator.reset(grid, device=device)
    times = []
    for start in range(0, frames, chunk):
        n = min(chunk, frames - start)
        with Timer(device) as t:
            with autocast(device):
                feats, Kf = model.extract_features(images[:n], K[None].repeat(n, 1, 1))
            model.accumulator.add(feats.float(), Kf, poses[start:start + n])
        times.append(t.seconds / n)
    volume, weight = model.accumulator.result()
    model.accumulator.reset(grid, device=device)
    out["per_frame_s"] = statistics.median(times)
    out["per_frame_peak_gib"] = peak_gib(device)
    for name, tiled in (("dense", False), ("tiled", True)):
        try:
            reset_peak(device)
            for rep in range(2):  # the first pass warms up the kernels
                with Timer(device) as t, autocast(device):
                    if tiled:
                        outputs, _ = model.decode_tiled(volume[None], [grid], weight[None])
                    else:
                        outputs, _ = model.decode(volume[None], [grid], weight[None])
                del outputs
            out[f"per_sequence_{name}_s"] = t.seconds
            out[f"per_sequence_{name}_peak_gib"] = peak_gib(device)
        except Exception as e:  # noqa: BLE001 -- e.g. out of memory: recorded, the check goes on
            out[f"per_sequence_{name}_error"] = f"{type(e).__name__}: {e}"[:500]
    return out


def part_train(device: torch.device, steps: int, tiny: bool) -> dict:
    """Part 3: optimizer steps of experiment=paper on one generated room."""
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from atlas.data.scenes import collate_samples
    from atlas.data.synthetic import generate_scenes
    from atlas.model.module import AtlasModel
    from atlas.training.run import build_datamodule

    tmp = Path(tempfile.mkdtemp(prefix="atlas_gpu_check_"))
    overrides = ["experiment=paper", f"paths.data_dir={tmp}", "data.dataset.num_scenes=2", "data.dataset.val_scenes=1",
                 f"out_dir={tmp}"]
    if tiny:
        overrides += ["backbone=light_fpn", "grid_dims=[16,16,8]", "num_frames=4", "image_size=[64,48]",
                      "decoder.channels=[8,16,32,64]"]
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("train", overrides=overrides)
    torch.manual_seed(0)
    model = AtlasModel(OmegaConf.to_container(cfg, resolve=True))
    gen = {"width": 96, "height": 72, "num_frames": 12} if tiny else {}
    generate_scenes(tmp / "synthetic", 2, seed=int(cfg.data.dataset.seed), gt_voxel_sizes_m=model.gt_voxel_sizes_m, **gen)
    dm = build_datamodule(cfg, model)
    dm.setup()
    batch = collate_samples([dm.train_set[0]])
    shutil.rmtree(tmp, ignore_errors=True)  # the batch is in memory
    batch = model.transfer_batch_to_device(batch, device, 0)
    model = model.to(device).train()
    opt = torch.optim.Adam(model.parameters(), lr=float(cfg.optim.lr))
    scaler = torch.amp.GradScaler(device.type, enabled=device.type == "cuda")

    def step() -> float:
        opt.zero_grad(set_to_none=True)
        with autocast(device):
            outputs, context = model(batch)
            losses = model.losses(outputs, batch, context)
            loss = torch.stack([v.float() for v in losses.values()]).sum()
        scaler.scale(loss).backward()
        scaler.step(opt)
        scaler.update()
        return float(loss.detach())

    step()  # warm-up
    reset_peak(device)
    times, losses = [], []
    for _ in range(steps):
        with Timer(device) as t:
            losses.append(step())
        times.append(t.seconds)
    return {"grid_dims": list(cfg.grid_dims), "num_frames": int(cfg.num_frames), "image_size": list(cfg.image_size),
            "steps": steps, "median_step_s": statistics.median(times), "peak_gib": peak_gib(device),
            "losses": losses, "finite": all(math.isfinite(x) for x in losses)}


def main(argv=None) -> dict:
    args = tool_args(argv, {"out": "experiments/results", "steps": 6, "frames": 50, "dry_run": False, "device": None}, __doc__)
    tiny = bool(args["dry_run"])
    device = torch.device(args["device"] or ("cuda" if torch.cuda.is_available() else "cpu"))
    if device.type != "cuda" and not tiny:
        raise SystemExit("gpu_check: no CUDA device; run with dry_run=true to check the script on the CPU")
    frames = 4 if tiny else int(args["frames"])
    steps = 2 if tiny else int(args["steps"])
    info = machine_info()
    if device.type == "cuda":
        info["gpu"] = torch.cuda.get_device_name(device)
    report: dict = {"device": str(device), "dry_run": tiny, "machine": info,
                    "paper_titan_rtx": {"per_frame_s": PAPER_S_PER_FRAME, "per_sequence_s": PAPER_S_PER_SEQUENCE}}
    t0 = time.perf_counter()
    for name, fn in (("timing", lambda: part_timing(device, frames, tiny)), ("train", lambda: part_train(device, steps, tiny))):
        try:
            report[name] = fn()
        except Exception as e:  # noqa: BLE001 -- recorded; the other part still runs
            report[name] = {"error": f"{type(e).__name__}: {e}"[:1000], "traceback": traceback.format_exc()[-3000:]}
        print(name, report[name], flush=True)
    report["total_s"] = time.perf_counter() - t0
    tm, tr = report.get("timing", {}), report.get("train", {})
    seq = tm.get("per_sequence_dense_s", tm.get("per_sequence_tiled_s"))

    def fmt(v, spec=".3f"):
        return "-" if v is None else format(v, spec)

    md = [f"GPU check on {info.get('gpu', str(device))}{' (dry run, tiny sizes)' if tiny else ''}, 16-mixed:", "",
          "| measure | this run | paper (Titan RTX) | speed-up | peak GPU GiB |", "|---|---|---|---|---|",
          (f"| s per frame (resnet50_fpn + back-projection) | {fmt(tm.get('per_frame_s'))} | {PAPER_S_PER_FRAME} | "
          f"{fmt(PAPER_S_PER_FRAME / tm['per_frame_s'] if tm.get('per_frame_s') else None, '.1f')}x | "
          f"{fmt(tm.get('per_frame_peak_gib'), '.1f')} |"),
          (f"| s per sequence, dense 3D CNN | {fmt(tm.get('per_sequence_dense_s'))} | {PAPER_S_PER_SEQUENCE} | "
          f"{fmt(PAPER_S_PER_SEQUENCE / seq if seq else None, '.1f')}x | {fmt(tm.get('per_sequence_dense_peak_gib'), '.1f')} |"),
          (f"| s per sequence, tiled 3D CNN | {fmt(tm.get('per_sequence_tiled_s'))} | - | - | "
          f"{fmt(tm.get('per_sequence_tiled_peak_gib'), '.1f')} |"),
          f"| s per training step, experiment=paper | {fmt(tr.get('median_step_s'))} | - | - | {fmt(tr.get('peak_gib'), '.1f')} |",
          "", f"Grid {tm.get('grid_dims')}, images {tm.get('image_size')}; total {report['total_s']:.0f} s."]
    for k in ("per_sequence_dense_error", "per_sequence_tiled_error"):
        if k in tm:
            md.append(f"{k}: {tm[k]}")
    if "error" in tr:
        md.append(f"training: {tr['error']}")
    write_result(ROOT / args["out"], "gpu_check", report, "\n".join(md))
    return report


if __name__ == "__main__":
    main()
