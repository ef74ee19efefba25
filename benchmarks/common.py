"""Shared helpers of the benchmark scripts: timing, peak memory, copy bandwidth, the test-grid scene.

Every benchmark writes ``<name>.json`` (machine-readable, with the thread
count, torch version and CPU model) and ``<name>.md`` (a short table) under
its ``out`` folder, atomically.
"""

from __future__ import annotations

import atexit
import json
import os
import platform
import resource
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable, Dict, List, Tuple

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from atlas.geometry.grid import VoxelGrid  # noqa: E402
from atlas.geometry.projection import look_at  # noqa: E402
from atlas.runtime.io import write_json_atomic, write_text_atomic  # noqa: E402

#: the SPEC test grid: 400 x 400 x 104 voxels of 4 cm (16 x 16 x 4.16 m)
TEST_GRID = VoxelGrid((0.02, 0.02, 0.02), 0.04, (400, 400, 104))
#: ScanNet-like colour intrinsics of a 640 x 480 image
K_640 = np.array([[577.87, 0.0, 319.5], [0.0, 577.87, 239.5], [0.0, 0.0, 1.0]])


def scratch_dir(prefix: str) -> Path:
    """A new temporary folder, removed when the benchmark's process exits (rooms, checkpoints, logs)."""
    path = Path(tempfile.mkdtemp(prefix=prefix))
    atexit.register(shutil.rmtree, path, ignore_errors=True)
    return path


def machine_info() -> Dict[str, Any]:
    """CPU model, core count, torch threads and versions (stored with every result)."""
    cpu = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return {"cpu": cpu, "cores": os.cpu_count(), "torch_threads": torch.get_num_threads(),
            "torch": torch.__version__, "python": platform.python_version(), "load_avg_1min": load}




def room_cameras(n: int, grid: VoxelGrid = TEST_GRID, seed: int = 0) -> np.ndarray:
    """``(n, 4, 4)`` cam_to_world of cameras inside the grid's room, 1.2-1.8 m high, looking around.

    The cameras walk a loop around the room centre and look roughly
    horizontally (5-25 degrees down), like a hand-held scan.
    """
    rng = np.random.default_rng(seed)
    lo = np.asarray(grid.origin_m)
    ext = np.asarray(grid.extent_m)
    centre = lo + ext / 2
    poses = []
    for t in range(n):
        a = 2 * np.pi * t / max(n, 1)
        eye = centre + np.array([0.3 * ext[0] * np.cos(a), 0.3 * ext[1] * np.sin(a), 0.0])
        eye[2] = lo[2] + rng.uniform(1.2, 1.8)
        yaw = a + np.pi / 2 + rng.normal() * 0.3
        pitch = np.deg2rad(rng.uniform(5, 25))
        d = np.array([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), -np.sin(pitch)])
        poses.append(look_at(eye, eye + d))
    return np.stack(poses)


def timeit(fn: Callable[[], Any], repeats: int, warmup: int = 1) -> Tuple[float, List[float]]:
    """Median wall seconds of ``fn()`` over ``repeats`` runs after ``warmup`` runs, and all the times."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times), times


def copy_bandwidth_bytes_per_s(nbytes: int = 1 << 30, repeats: int = 3) -> float:
    """This machine's memory copy rate now: (bytes read + bytes written) / s of a large ``copy_``."""
    n = nbytes // 4
    src = torch.ones(n)
    dst = torch.empty(n)
    dst.copy_(src)
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        dst.copy_(src)
        best = min(best, time.perf_counter() - t)
    del src, dst
    return 2.0 * n * 4 / best


def peak_rss_bytes() -> int:
    """Peak resident set size of this process so far (Linux ``ru_maxrss``)."""
    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024


def current_rss_bytes() -> int:
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except OSError:
        return 0


class PeakMemory:
    """Peak RSS growth over a block, sampled by a background thread every ``interval_s``.

    ``ru_maxrss`` only ever grows for the whole process, so measuring one
    block after another needs sampling: ``with PeakMemory() as pm: ...`` then
    ``pm.peak_bytes`` (absolute peak RSS during the block) and
    ``pm.growth_bytes`` (peak minus the RSS at entry).
    """

    def __init__(self, interval_s: float = 0.02) -> None:
        self.interval_s = interval_s
        self.start_bytes = 0
        self.peak_bytes = 0

    def __enter__(self) -> "PeakMemory":
        import threading

        self.start_bytes = current_rss_bytes()
        self.peak_bytes = self.start_bytes
        self._stop = threading.Event()

        def run() -> None:
            while not self._stop.is_set():
                self.peak_bytes = max(self.peak_bytes, current_rss_bytes())
                self._stop.wait(self.interval_s)

        self._thread = threading.Thread(target=run, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
        self.peak_bytes = max(self.peak_bytes, current_rss_bytes())

    @property
    def growth_bytes(self) -> int:
        return self.peak_bytes - self.start_bytes


def write_result(out_dir: Path, name: str, report: Dict[str, Any], markdown: str) -> None:
    """Write ``<out>/<name>.json`` and ``<out>/<name>.md`` atomically and print the markdown."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    report = dict(report)
    report.setdefault("machine", machine_info())
    write_json_atomic(out_dir / f"{name}.json", json.loads(json.dumps(report, default=float)))
    write_text_atomic(out_dir / f"{name}.md", markdown.rstrip() + "\n")
    print(markdown)


def gib(n: float) -> float:
    return float(n) / 2**30


def int_tuple(value: Any) -> Tuple[int, ...]:
    """``"400,400,104"``, ``(400, 400, 104)`` or ``64`` -> a tuple of ints (command-line dims)."""
    if isinstance(value, (int, float)):
        return (int(value),)
    if isinstance(value, str):
        return tuple(int(v) for v in value.replace("x", ",").split(",") if v.strip())
    return tuple(int(v) for v in value)


def recipe_config(tmp: Path, overrides=()):
    """The composed ``train`` config with its data and outputs in ``tmp`` (two synthetic rooms) and ``overrides``."""
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return compose("train", overrides=[f"paths.data_dir={tmp}", "data.dataset.num_scenes=2",
                                           "data.dataset.val_scenes=1", f"out_dir={tmp}", *overrides])


def recipe_sample(overrides=(), prefix: str = "atlas_bench_"):
    """``(model, batch, cfg, datamodule)``: a recipe's model (torch seed 0) and one collated training sample of
    two synthetic rooms made in a scratch folder (removed at exit). ``overrides``: Hydra overrides of ``train``."""
    from omegaconf import OmegaConf

    from atlas.data.scenes import collate_samples
    from atlas.data.synthetic import generate_scenes
    from atlas.model.module import AtlasModel
    from atlas.training.run import build_datamodule

    tmp = scratch_dir(prefix)
    cfg = recipe_config(tmp, overrides)
    torch.manual_seed(0)
    model = AtlasModel(OmegaConf.to_container(cfg, resolve=True))
    generate_scenes(tmp / "synthetic", 2, seed=int(cfg.data.dataset.seed), gt_voxel_sizes_m=model.gt_voxel_sizes_m)
    dm = build_datamodule(cfg, model)
    dm.setup()
    return model, collate_samples([dm.train_set[0]]), cfg, dm


def train_step(model, opt, batch, bf16: bool) -> float:
    """One optimiser step of ``model`` on ``batch`` (forward, every loss, backward, ``opt``), under bf16
    autocast or in fp32; returns the loss."""
    opt.zero_grad(set_to_none=True)
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        outputs, context = model(batch)
        losses = model.losses(outputs, batch, context)
        loss = torch.stack([v.float() for v in losses.values()]).sum()
    loss.backward()
    opt.step()
    return float(loss.detach())
