"""Keep freed memory for reuse in a training process (glibc's allocator).

A training step allocates and frees the same large tensors every step (activations of a few MB to a few
tens of MB). With glibc's defaults, many of these blocks are handed back to the kernel when freed (blocks
above the mmap threshold are unmapped, and the heap's free top is trimmed), so the next step gets fresh
pages that the kernel must zero and fault in one 4 KiB page at a time. :func:`keep_freed_memory` raises
glibc's thresholds so that those blocks stay in the heap and are reused: in the CPU recipe the training
process's page faults per step fall from 949 to 346 alone and from 2,944 to 88 beside a busy neighbour
(``benchmarks/keep_memory.py``). Values and numerics are untouched: only where the bytes
live changes. The process keeps its peak heap instead of shrinking after it, which a training run reaches
every step anyway.

``malloc_keep=false`` in the training config turns it off; on a C library other than glibc it does
nothing. Loader processes forked after it inherit the setting.
"""

from __future__ import annotations

import ctypes
import ctypes.util
from typing import Callable, Optional

__all__ = ["keep_freed_memory", "MMAP_THRESHOLD", "TRIM_THRESHOLD", "TOP_PAD"]

# glibc's mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD = -1, -2, -3

#: blocks below this come from the heap (glibc's largest allowed threshold on 64-bit: 32 MiB)
MMAP_THRESHOLD = 32 * 1024 * 1024
#: the heap's free top is returned to the kernel only beyond this (1 GiB)
TRIM_THRESHOLD = 1024 * 1024 * 1024
#: extra the heap grows by when it must grow (address space; pages are touched only when used)
TOP_PAD = 64 * 1024 * 1024

_applied: Optional[bool] = None


def _mallopt() -> Optional[Callable[[int, int], int]]:
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        fn = libc.mallopt
        libc.gnu_get_libc_version  # glibc only: another C library's mallopt takes other parameters
    except (OSError, AttributeError):
        return None
    fn.argtypes = [ctypes.c_int, ctypes.c_int]
    fn.restype = ctypes.c_int
    return fn


def keep_freed_memory(enabled: bool = True) -> bool:
    """Raise glibc's mmap and trim thresholds for this process (once); True when they are in force.

    False where the C library is not glibc or ``enabled`` is false (nothing changed then)."""
    global _applied
    if not enabled:
        return bool(_applied)
    if _applied is not None:
        return _applied
    fn = _mallopt()
    if fn is None:
        _applied = False
        return False
    # mallopt returns 1 on success, 0 on error
    ok = all(fn(p, v) == 1 for p, v in ((_M_MMAP_THRESHOLD, MMAP_THRESHOLD), (_M_TRIM_THRESHOLD, TRIM_THRESHOLD),
                                         (_M_TOP_PAD, TOP_PAD)))
    _applied = ok
    return ok
