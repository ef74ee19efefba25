"""CPU threads that suit the machine: how many torch threads, and how OpenMP threads wait.

Two decisions, both overridable:

* **Wait policy** (``omp_wait_policy=auto|passive|active``, or the
  ``OMP_WAIT_POLICY`` environment variable, which wins). OpenMP reads it once,
  when torch loads its runtime, so :func:`prepare_openmp` must run before
  ``import torch``; the entry scripts call it first thing. ``auto`` (the
  default) keeps OpenMP's own policy: a waiting thread spins briefly, then
  sleeps. ``passive`` sleeps at once, which frees the core for a neighbour
  but costs every parallel region a wake-up: measured slower alone
  (``benchmarks/train_speed.py``, docs/performance.md), so it is not the default; the
  thread count below is what keeps a run steady beside a neighbour.
* **Thread count** (``torch_threads=auto|N``). ``N`` fixes it. ``auto`` uses
  the cores this process may run on (affinity and cgroup quota), less the
  cores other processes keep busy, measured from ``/proc/stat``; during
  training :class:`atlas.runtime.adaptive.AdaptiveThreads` re-measures every few seconds and follows
  the machine's load, so a neighbour that starts or stops mid-run is noticed.

Why fewer threads beside a busy neighbour: torch splits each operation into
equal parts, one per thread, and the operation ends when the slowest part
does. A thread that shares its core with another process runs at half speed,
so every operation waits for it; one thread fewer runs at full speed.
"""

from __future__ import annotations

import math
import os
import sys
import time
from pathlib import Path
from typing import List, Optional, Sequence, Set, Tuple

# nothing here imports torch: prepare_openmp must run before it loads

__all__ = ["prepare_openmp", "available_cores", "CpuSampler", "choose_threads", "resolve_threads",
           "apply_torch_threads", "resolve_num_workers"]

_POLICIES = ("auto", "passive", "active")


def prepare_openmp(argv: Optional[Sequence[str]] = None, default: str = "auto") -> str:
    """Set ``OMP_WAIT_POLICY`` before torch loads OpenMP; returns the policy in effect.

    The user's choice wins: the ``OMP_WAIT_POLICY`` environment variable if set,
    else an ``omp_wait_policy=VALUE`` command-line override in ``argv``
    (default ``sys.argv``), else ``default``. ``auto`` leaves the variable
    unset: OpenMP's own default, which spins briefly and then sleeps (measured
    fastest alone; beside a busy neighbour ``torch_threads=auto`` drops to
    fewer threads, and a single thread never waits). If torch is already
    imported the variable can no longer take effect; the policy already in
    force is returned.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    if "OMP_WAIT_POLICY" in os.environ:
        return os.environ["OMP_WAIT_POLICY"].lower()
    chosen = default
    for a in argv:
        key, sep, value = a.lstrip("+").partition("=")
        if sep and key == "omp_wait_policy":
            chosen = value.strip().lower()
    if chosen not in _POLICIES:
        raise ValueError(f"omp_wait_policy must be one of {_POLICIES}, got {chosen!r}")
    if chosen == "auto":
        return "auto"
    if "torch" in sys.modules:  # too late for this process; say what is in force
        return "auto"
    os.environ["OMP_WAIT_POLICY"] = chosen.upper()
    return chosen


def _cgroup_quota_cores(root: Path = Path("/sys/fs/cgroup")) -> Optional[float]:
    """Cores allowed by a cgroup CPU quota (v2 ``cpu.max`` or v1 ``cfs_quota_us``), None when unlimited."""
    try:
        text = (root / "cpu.max").read_text().split()
        if text and text[0] != "max":
            return float(text[0]) / float(text[1])
        return None
    except (OSError, ValueError, IndexError):
        pass
    try:
        quota = int((root / "cpu" / "cpu.cfs_quota_us").read_text())
        period = int((root / "cpu" / "cpu.cfs_period_us").read_text())
        return quota / period if quota > 0 and period > 0 else None
    except (OSError, ValueError):
        return None


def _affinity() -> Set[int]:
    try:
        return set(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return set(range(os.cpu_count() or 1))


def available_cores() -> int:
    """Cores this process may use: its CPU affinity, capped by a cgroup quota; at least 1."""
    n = len(_affinity())
    quota = _cgroup_quota_cores()
    if quota is not None:
        n = min(n, max(1, int(math.floor(quota + 0.5))))
    return max(1, n)


def _read_cpu_busy(cpus: Set[int], stat: Path = Path("/proc/stat"), count_nice: bool = False) -> Optional[float]:
    """Busy seconds so far summed over ``cpus``; None without /proc.

    Busy is all time but idle and iowait, and (unless ``count_nice``) but the
    time of niced processes: they yield their core to a process of normal
    priority, so they are no neighbour to make room for.
    """
    try:
        lines = stat.read_text().splitlines()
    except OSError:
        return None
    tick = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
    busy = 0
    found = False
    for line in lines:
        name, *fields = line.split()
        if not name.startswith("cpu") or name == "cpu":
            continue
        try:
            idx = int(name[3:])
        except ValueError:
            continue
        if idx not in cpus:
            continue
        vals = [int(v) for v in fields[:8]]
        busy += sum(vals) - vals[3] - vals[4] - (0 if count_nice else vals[1])  # less idle, iowait (and nice)
        found = True
    return busy / tick if found else None


def _children(pid: int) -> List[int]:
    """Direct and indirect child processes of ``pid`` (data-loader workers count as this job)."""
    out: List[int] = []
    todo = [pid]
    while todo:
        p = todo.pop()
        kids: List[int] = []
        try:
            for task in Path(f"/proc/{p}/task").iterdir():
                kids += [int(c) for c in (task / "children").read_text().split()]
        except (OSError, ValueError):
            pass
        out += kids
        todo += kids
    return out


def _process_cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of one process (all its threads); 0 when it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        tick = os.sysconf("SC_CLK_TCK")
        return (int(fields[11]) + int(fields[12])) / tick  # utime, stime (fields 14, 15 of stat(5))
    except (OSError, ValueError, IndexError):
        return 0.0


class CpuSampler:
    """How many cores other processes kept busy between two calls of :meth:`others_busy`.

    Machine-wide busy time over this process's CPUs (``/proc/stat``) less the
    CPU time of this process and its children; niced processes do not count
    (they give way), unless this process is niced itself. Where ``/proc`` is missing the
    answer is always 0 (no neighbour assumed).
    """

    def __init__(self) -> None:
        self.cpus = _affinity()
        self.pid = os.getpid()
        # a niced job's own time is in the "nice" column: count that column then
        self.count_nice = hasattr(os, "nice") and os.nice(0) > 0
        self._last = self._snapshot()

    def _own(self) -> float:
        return _process_cpu_seconds(self.pid) + sum(_process_cpu_seconds(c) for c in _children(self.pid))

    def _snapshot(self) -> Tuple[float, Optional[float], float]:
        return time.monotonic(), _read_cpu_busy(self.cpus, count_nice=self.count_nice), self._own()

    def others_busy(self) -> float:
        """Cores' worth of CPU used by other processes since the last call (or construction)."""
        now = self._snapshot()
        (t0, busy0, own0), (t1, busy1, own1) = self._last, now
        self._last = now
        if busy0 is None or busy1 is None or t1 - t0 <= 0:
            return 0.0
        others = ((busy1 - busy0) - (own1 - own0)) / (t1 - t0)
        return max(0.0, others)


def resolve_num_workers(setting, cores: Optional[int] = None, threads: Optional[int] = None) -> int:
    """``data.num_workers`` config value (``auto`` / int >= 0) -> data loader worker processes.

    ``auto`` on a machine of at most 2 cores: none while training's torch threads (``threads``,
    default ``torch.get_num_threads()``) take every core, because a loader process then only takes
    CPU from them (each operation waits for the thread whose core it shares); one when they leave a
    core to another process, where the loader shares that core and its work overlaps the step (for a
    model without weights before the 3D CNN that work includes the feature volume: ``data.volume_in_loader``).
    Measured on 2 cores: alone, loading in the training process is faster than one worker (variant
    ``recipe_one_worker`` of ``benchmarks/train_speed.py``); beside a busy process (1 torch thread),
    one worker is faster. ``auto`` on 3-4 cores: 1 worker, beyond: 2.
    """
    if setting is None or str(setting).lower() == "auto":
        cores = available_cores() if cores is None else int(cores)
        if cores <= 2:
            if threads is None:
                import torch

                threads = torch.get_num_threads()
            return 0 if int(threads) >= cores else 1
        return 1 if cores <= 4 else 2
    return _count(setting, "data.num_workers", 0)


def _count(setting, option: str, minimum: int) -> int:
    """A user's count for ``option`` (an int or its digits, at least ``minimum``); else a ValueError naming it."""
    what = "a positive integer" if minimum == 1 else f"an integer >= {minimum}"
    try:
        n = int(setting)
    except (TypeError, ValueError):
        raise ValueError(f"{option} must be auto or {what}, got {setting!r}") from None
    if n < minimum:
        raise ValueError(f"{option} must be auto or {what}, got {setting!r}")
    return n


def choose_threads(cores: int, others_busy: float) -> int:
    """Threads for this process: the cores not kept busy by others (a half-busy core counts as busy), >= 1."""
    return int(max(1, min(cores, cores - math.floor(others_busy + 0.5))))


def resolve_threads(setting, sample_s: float = 0.25) -> Tuple[int, str]:
    """``torch_threads`` config value (None / "auto" / int) -> (threads, one-line reason)."""
    cores = available_cores()
    if setting is not None and str(setting).lower() != "auto":
        n = _count(setting, "torch_threads", 1)
        return n, f"torch_threads={n} (set by the user; {cores} cores available)"
    sampler = CpuSampler()
    time.sleep(sample_s)
    others = sampler.others_busy()
    n = choose_threads(cores, others)
    return n, f"torch_threads=auto: {n} of {cores} cores (other processes keep {others:.1f} busy)"


def apply_torch_threads(setting, log=None) -> int:
    """Resolve ``torch_threads`` and apply it with ``torch.set_num_threads``; returns the count."""
    import torch

    n, reason = resolve_threads(setting)
    torch.set_num_threads(n)
    if log is not None:
        log(f"atlas: {reason}; OpenMP wait policy {os.environ.get('OMP_WAIT_POLICY', 'default').lower()}")
    return n
