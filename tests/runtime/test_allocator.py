"""keep_freed_memory: glibc's thresholds raised once, so freed blocks are reused (fewer page faults)."""

import subprocess
import sys

import pytest

from atlas.runtime import allocator

# blocks of 1, 2, ..., 20 MiB, each filled and freed: with glibc's defaults each new, larger block is mapped
# afresh (its dynamic mmap threshold only follows the blocks freed so far), about 53,000 page faults; with
# the freed memory kept, each block reuses the last one's pages and faults in only what is new (about 5,000)
_PATTERN = """
import ctypes, resource, sys
from atlas.runtime.allocator import keep_freed_memory
applied = keep_freed_memory(sys.argv[1] == "1")
libc = ctypes.CDLL("libc.so.6")  # malloc itself: numpy would ask for huge pages, which fault 2 MiB at a time
libc.malloc.restype, libc.malloc.argtypes, libc.free.argtypes = ctypes.c_void_p, [ctypes.c_size_t], [ctypes.c_void_p]
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for mib in range(1, 21):
    block = libc.malloc(mib << 20)
    ctypes.memset(block, 1, mib << 20)
    libc.free(block)
print(int(applied), resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""

def _faults(keep: bool):
    out = subprocess.run([sys.executable, "-c", _PATTERN, "1" if keep else "0"], capture_output=True, text=True,
                         check=True).stdout.split()
    return bool(int(out[0])), int(out[1])


def test_keep_freed_memory_reuses_freed_blocks():
    if allocator._mallopt() is None:
        pytest.skip("not glibc")
    applied_off, faults_default = _faults(False)
    applied_on, faults_kept = _faults(True)
    assert not applied_off and applied_on
    pages = sum(range(1, 21)) * 256  # 4 KiB pages in all the blocks
    assert faults_default > pages // 2  # the defaults map most blocks afresh
    assert faults_kept < pages // 5  # kept: about the largest block's pages (20 x 256)


def test_keep_freed_memory_once_and_off(monkeypatch):
    monkeypatch.setattr(allocator, "_applied", None)
    assert allocator.keep_freed_memory(False) is False and allocator._applied is None  # off: nothing done
    calls = []
    monkeypatch.setattr(allocator, "_mallopt", lambda: (lambda p, v: calls.append((p, v)) or 1))
    assert allocator.keep_freed_memory() is True and allocator.keep_freed_memory() is True
    assert len(calls) == 3  # the three thresholds, set once
    assert (allocator._M_MMAP_THRESHOLD, allocator.MMAP_THRESHOLD) in calls


def test_keep_freed_memory_without_glibc_does_nothing(monkeypatch):
    monkeypatch.setattr(allocator, "_applied", None)
    monkeypatch.setattr(allocator, "_mallopt", lambda: None)
    assert allocator.keep_freed_memory() is False
