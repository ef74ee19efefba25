"""Small compiled kernels for CPU hot loops: back-projection, TSDF fusion, the ray march, GT resampling (optional,
built on first use).

Nearest-pixel back-projection without autograd is one pass over the voxels in
view: project, test, add ``C`` floats. In PyTorch that pass is a dozen
full-size temporaries (candidates, pixel indices, a gathered feature buffer)
and several passes over memory per frame; in C it is one loop that reads and
writes each in-view voxel's sum once, which is what the memory-traffic bound
of ``benchmarks/backproject.py`` counts.

The kernels are plain C99 (no PyTorch headers, no build step at install time):
on first use they are compiled with the system C compiler (``$CC``, else ``cc``
or ``gcc``) into a per-user cache directory and loaded with :mod:`ctypes`.
Where PyTorch runs on libgomp they are built with OpenMP and share their loops
among PyTorch's own OpenMP threads (:func:`_openmp_flags`); elsewhere the calls
release the GIL and :func:`run_loop` splits them among Python threads. The
arithmetic is the same float32 sequence as the PyTorch path
(``-ffp-contract=off``, no fast-math), so both give bit-identical sums,
counts and in-view sets (tested).

When there is no compiler, the compile fails, or ``ATLAS_NATIVE=0`` is set,
:func:`kernel` returns ``None`` once with a warning and the PyTorch path runs
instead. The cache is ``$ATLAS_CACHE_DIR``, else ``$XDG_CACHE_HOME/atlas``,
else ``~/.cache/atlas``; the shared object's name holds a hash of the source,
the flags, the compiler and the CPU's feature flags (``-march=native`` code is
never loaded on a machine it was not built for). It is written to a temporary
name and renamed into place, so concurrent first uses (DDP ranks, loader
workers) cannot load a half-written file.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import threading
import warnings
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import List, Optional

import torch

__all__ = ["kernel", "choose", "cache_dir", "run_loop", "run_parallel"]

#: the kernels' C source, shipped beside this module as package data (atlas/geometry/atlas_native.c)
_SOURCE_FILE = Path(__file__).with_name("atlas_native.c")
_SOURCE = _SOURCE_FILE.read_text()

_FLAGS = ["-O3", "-std=c99", "-ffp-contract=off", "-fPIC", "-shared", "-Wno-unknown-pragmas"]
_ARCH_FLAGS = ["-march=native"]


def _openmp_flags() -> List[str]:
    """``["-fopenmp"]`` when the kernels can share PyTorch's own OpenMP runtime, else ``[]``.

    PyTorch's CPU ops run on OpenMP threads that spin for a while after each op. Kernels on threads
    of their own would compete with those for the cores (on 2 cores, a spinning thread halves a
    kernel's speed). Built with ``-fopenmp``, the library needs ``libgomp.so.1``, which the loader
    resolves to the copy PyTorch has already loaded (same name), so the kernels' parallel loops run
    on PyTorch's threads. That holds when PyTorch's parallel backend is OpenMP and a ``libgomp.so.1``
    is mapped in this process (read from ``/proc/self/maps``); otherwise the kernels are built
    without OpenMP and :func:`run_loop` splits them among Python threads.
    """
    try:
        if "OpenMP" not in torch.__config__.parallel_info().split("ATen parallel backend:", 1)[1].splitlines()[0]:
            return []
        with open("/proc/self/maps") as f:
            maps = f.read()
    except (OSError, IndexError, AttributeError):
        return []
    return ["-fopenmp"] if "/libgomp.so.1" in maps else []

_lock = threading.Lock()
_state: dict = {}


def cache_dir() -> Path:
    """Where compiled kernels are kept (see the module docstring)."""
    env = os.environ.get("ATLAS_CACHE_DIR")
    if env:
        return Path(env).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg).expanduser() if xdg else Path.home() / ".cache") / "atlas"


def _compiler() -> Optional[str]:
    for name in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


def _cpu_flags() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith(("flags", "Features")):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def _compiler_version(cc: str) -> str:
    try:
        return subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=30).stdout
    except (OSError, subprocess.SubprocessError):
        return ""


def _build(cc: str, directory: Path) -> Path:
    omp = _openmp_flags()
    key = hashlib.sha256("\0".join([_SOURCE, " ".join(_FLAGS + _ARCH_FLAGS + omp), _compiler_version(cc),
                                    platform.machine(), _cpu_flags()]).encode()).hexdigest()[:16]
    target = directory / f"atlas_native_{key}.so"
    if target.exists():
        return target
    directory.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=directory, prefix=".build-") as tmp:
        src = Path(tmp) / "atlas_native.c"
        src.write_text(_SOURCE)
        out = Path(tmp) / target.name
        errors = []
        # -march=native is not known to every compiler, nor -fopenmp (or its library) to every installation
        variants = [omp + _ARCH_FLAGS, omp, _ARCH_FLAGS, []] if omp else [_ARCH_FLAGS, []]
        for extra in variants:
            cmd = [cc, *_FLAGS, *extra, str(src), "-o", str(out), "-lm"]
            res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
            if res.returncode == 0:
                break
            errors.append(f"{' '.join(cmd)}: {res.stderr.strip()[-500:]}")
        else:
            raise RuntimeError("; ".join(errors))
        os.replace(out, target)  # atomic: a concurrent loader sees no file or the whole file
    return target


def _load() -> Optional[ctypes.CDLL]:
    if os.environ.get("ATLAS_NATIVE", "1").strip().lower() in ("0", "false", "no", "off"):
        return None
    cc = _compiler()
    if cc is None:
        warnings.warn("atlas: no C compiler found (set $CC); the CPU back-projection uses the PyTorch path",
                      RuntimeWarning, stacklevel=3)
        return None
    try:
        try:
            path = _build(cc, cache_dir())
        except OSError:  # cache not writable: build in a private temporary directory
            path = _build(cc, Path(tempfile.mkdtemp(prefix="atlas-native-")))
        try:
            lib = ctypes.CDLL(str(path))
        except OSError:  # a cached file that does not load here (damaged, other libc): rebuild it once
            path.unlink(missing_ok=True)
            path = _build(cc, path.parent)
            lib = ctypes.CDLL(str(path))
    except (OSError, RuntimeError, subprocess.SubprocessError) as e:
        warnings.warn(f"atlas: building the native back-projection kernel failed ({e}); "
                      "the CPU back-projection uses the PyTorch path", RuntimeWarning, stacklevel=3)
        return None
    fn = lib.atlas_bp_frames_f32
    i64, ptr = ctypes.c_int64, ctypes.c_void_p
    i32 = ctypes.c_int
    # h w T M box ti tj tk X Y Z i0 i1 di threads
    frames_tail = [i64, i64, i64, ptr, ptr, ptr, ptr, ptr, i64, i64, i64, i64, i64, i64, i32]
    fn.argtypes = [ptr, ptr, ptr, i64] + frames_tail
    fn.restype = i64
    fuse = lib.atlas_fuse_frames_f32
    fuse.argtypes = [ptr, ptr, ptr, ctypes.c_float] + frames_tail
    fuse.restype = i64
    march = lib.atlas_ray_march
    f64 = ctypes.c_double
    march.argtypes = [ptr, i64, i64, i64, ptr, f64, ptr, ptr, i64, ptr, ptr, ptr, f64, ptr, ptr, i64, i64, i64, i32]
    march.restype = i64
    resample = lib.atlas_resample_nearest
    resample.argtypes = [ptr, ptr, i64, i64, i64, ptr, ptr, i64, i64, ptr, ptr, i64, i64, i64, i32]
    resample.restype = i64
    lib.atlas_openmp.argtypes = []
    lib.atlas_openmp.restype = i32
    return lib


def kernel() -> Optional[ctypes.CDLL]:
    """The loaded kernel library, or ``None`` when unavailable (built and loaded once per process)."""
    if "lib" not in _state:
        with _lock:
            if "lib" not in _state:
                _state["lib"] = _load()
    return _state["lib"]


def choose(use_native: Optional[bool], device, what: str) -> Optional[ctypes.CDLL]:
    """The kernel library for a function's ``use_native`` argument: ``None`` -- the kernel when ``device`` is the
    CPU and the kernel is available, else ``None`` (the PyTorch path); ``False`` -- ``None``; ``True`` -- the
    kernel, or a RuntimeError naming ``what`` when it is not available."""
    if use_native is False:
        return None
    lib = kernel() if torch.device(device).type == "cpu" else None
    if use_native and lib is None:
        raise RuntimeError(f"{what}(use_native=True): the compiled kernel is not available "
                           "(no C compiler, ATLAS_NATIVE=0, or not on the CPU)")
    return lib


def _pool(workers: int) -> ThreadPoolExecutor:
    pid = os.getpid()
    pool = _state.get("pool")
    if pool is None or _state.get("pool_pid") != pid or _state.get("pool_workers") != workers:
        if pool is not None and _state.get("pool_pid") == pid:
            pool.shutdown(wait=False)  # idle threads of the old size exit
        pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="atlas-native")
        _state.update(pool=pool, pool_pid=pid, pool_workers=workers)  # a forked child makes its own
    return pool


def run_loop(lib: ctypes.CDLL, fn, head: tuple, n: int, threads: Optional[int] = None) -> int:
    """Run a kernel's loop over items ``0..n`` on ``threads`` threads (default ``torch.get_num_threads()``).

    Every kernel ends in ``(start, end, step, threads)`` and visits ``start, start + step, ... < end``.
    Built with OpenMP (:func:`_openmp_flags`), one call shares the items among PyTorch's own OpenMP
    threads; without, thread ``t`` of :func:`run_parallel` takes the items ``t, t + threads, ...``.
    Returns the sum of the kernel's counts.
    """
    threads = max(1, int(threads or torch.get_num_threads()))
    if n <= 0:
        return 0
    if _has_openmp(lib):
        return int(fn(*head, 0, n, 1, threads))
    parts = min(threads, n)
    return run_parallel([(fn, tuple(head) + (t, n, parts, 1)) for t in range(parts)])


def _has_openmp(lib: ctypes.CDLL) -> bool:
    key = ("openmp", id(lib))
    if key not in _state:
        _state[key] = bool(lib.atlas_openmp())
    return _state[key]


def run_parallel(calls: List[tuple]) -> int:
    """Run ``fn(*args)`` for each ``(fn, args)`` on worker threads (ctypes drops the GIL); sum of results."""
    if len(calls) == 1:
        fn, args = calls[0]
        return int(fn(*args))
    futures = [_pool(len(calls)).submit(fn, *args) for fn, args in calls]
    return sum(int(f.result()) for f in futures)
