"""The one mapping from a precision setting (``precision=auto``, ``bf16``, ``trainer.precision=16-mixed``) to an autocast dtype.

Every command that turns a precision string into a dtype goes through :func:`resolve_precision`
(or :func:`autocast_dtype`, its dtype), so all of them accept the same spellings and reject the same
typos (none falls back to fp32).

``auto`` (the default of every command that picks a precision) means bf16 only where this machine
runs it natively and fp32 everywhere else:

* on a CPU: the CPU has AVX-512 BF16 or AMX (``avx512_bf16`` / ``amx_bf16`` in its feature flags),
  torch's oneDNN agrees (``torch.ops.mkldnn._is_mkldnn_bf16_supported()``), and neither
  ``ATEN_CPU_CAPABILITY`` nor ``ONEDNN_MAX_CPU_ISA`` caps the kernels below AVX-512. On a CPU with only
  AVX2 the same bf16 convolution is two orders of magnitude slower than in fp32 (264x for one 3D conv: ``benchmarks/precision.py``);
* on a CUDA GPU: ``torch.cuda.is_bf16_supported()``.

The decision reads flags only (no timing), is made once per process and device type, and is said in
one log line. An explicit ``bf16`` on a CPU without native bf16 still runs, with a warning naming the
expected slowdown.
"""

from __future__ import annotations

import functools
import os
import warnings
from pathlib import Path
from typing import Any, Callable, Dict, Optional, Tuple

import torch

AUTO = "auto"

#: accepted spellings (Lightning's and the short ones) and the autocast dtype of each; None = full fp32
PRECISIONS: Dict[str, Optional[torch.dtype]] = {
    "bf16": torch.bfloat16,
    "bf16-mixed": torch.bfloat16,
    "16": torch.float16,
    "16-mixed": torch.float16,
    "fp16": torch.float16,
    "32": None,
    "fp32": None,
    "32-true": None,
}

#: the slowdown of a bf16 convolution against fp32 on a CPU without native bf16, as measured by
#: ``benchmarks/precision.py`` (one Conv3d(32, 32, 3) on 64x64x32: 264x on an AMD EPYC with AVX2 only)
NON_NATIVE_BF16_SLOWDOWN = "about 250x"

# oneDNN ISA caps (ONEDNN_MAX_CPU_ISA) that still allow its native bf16 kernels
_ONEDNN_BF16_ISAS = ("AVX512_CORE_BF16", "AVX512_CORE_FP16", "AVX512_CORE_AMX", "AVX10", "ALL", "DEFAULT")


def _cpu_flags(cpuinfo: str = "/proc/cpuinfo") -> set:
    try:
        for line in Path(cpuinfo).read_text(errors="replace").splitlines():
            if line.startswith("flags") or line.startswith("Features"):
                return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def cpu_bf16_support(flags: Optional[set] = None, capability: Optional[str] = None,
                     onednn_isa: Optional[str] = None, mkldnn_bf16: Optional[bool] = None) -> Tuple[bool, str]:
    """Whether this CPU runs bf16 natively, and why (the arguments override what the machine says; for tests).

    All of: a bf16 instruction set in the feature flags (``avx512_bf16``, ``amx_bf16``), torch's own
    check, torch's kernel capability at AVX-512 or above (``ATEN_CPU_CAPABILITY`` lowers it) and
    oneDNN's ISA cap (``ONEDNN_MAX_CPU_ISA``) not below AVX512_CORE_BF16.
    """
    flags = _cpu_flags() if flags is None else set(flags)
    if capability is None:
        capability = str(torch.backends.cpu.get_cpu_capability())
    if onednn_isa is None:
        onednn_isa = os.environ.get("ONEDNN_MAX_CPU_ISA", os.environ.get("DNNL_MAX_CPU_ISA", ""))
    if mkldnn_bf16 is None:
        try:
            mkldnn_bf16 = bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
        except (AttributeError, RuntimeError):
            mkldnn_bf16 = False
    native = sorted(f for f in flags if f in ("avx512_bf16", "amx_bf16"))
    if not native:
        isa = "AVX-512" if "avx512f" in flags else ("AVX2" if "avx2" in flags else "no AVX2")
        return False, f"this CPU has no native bf16: {isa}, no avx512_bf16 or amx_bf16"
    if not mkldnn_bf16:
        return False, "torch's oneDNN reports no native bf16 on this CPU"
    if not capability.upper().startswith(("AVX512", "AMX")):
        return False, f"torch's CPU kernels are capped at {capability} (ATEN_CPU_CAPABILITY)"
    isa = onednn_isa.strip().upper()
    if isa and not isa.startswith(_ONEDNN_BF16_ISAS):
        return False, f"oneDNN is capped at {isa} (ONEDNN_MAX_CPU_ISA)"
    return True, f"this CPU runs bf16 natively: {', '.join(native)}"


def native_bf16(device_type: str = "cpu") -> Tuple[bool, str]:
    """``(native, why)`` for ``device_type`` (``cpu`` or ``cuda``), decided once per process (cached)."""
    return _native_bf16_cached(str(device_type).split(":")[0])


@functools.lru_cache(maxsize=None)
def _native_bf16_cached(device_type: str) -> Tuple[bool, str]:
    if device_type == "cuda":
        if torch.cuda.is_available() and torch.cuda.is_bf16_supported():
            return True, f"{torch.cuda.get_device_name()} supports bf16"
        return False, "this GPU has no bf16 support"
    if device_type == "cpu":
        return cpu_bf16_support()
    return False, f"no bf16 check for device type {device_type!r}"


def _canonical(precision: Any) -> str:
    if precision is None:
        return "32"
    key = str(precision).strip().lower()
    if key != AUTO and key not in PRECISIONS:
        raise ValueError(f"unknown precision {precision!r}; accepted: auto, {', '.join(PRECISIONS)} (or null for fp32)")
    return key


_SAID: set = set()


def resolve_precision(precision: Any, device_type: str = "cpu", lightning: bool = False,
                      log: Optional[Callable[[str], None]] = print) -> str:
    """The concrete spelling of ``precision`` on ``device_type``: ``auto`` decided, a bad value refused.

    ``lightning=True`` gives Lightning's trainer spellings for ``auto`` (``bf16-mixed`` / ``32-true``),
    else the short ones (``bf16`` / ``32``). Explicit values come back as given (lower case).
    The choice of ``auto`` is logged once per process; an explicit bf16 where bf16 is not native warns.
    """
    key = _canonical(precision)
    device_type = str(device_type).split(":")[0]
    native, why = native_bf16(device_type)
    if key == AUTO:
        chosen = ("bf16-mixed" if lightning else "bf16") if native else ("32-true" if lightning else "32")
        line = f"precision=auto: {'bf16' if native else 'fp32'} ({why})"
        if log is not None and (line, device_type) not in _SAID:
            _SAID.add((line, device_type))
            log(f"atlas: {line}")
        return chosen
    if PRECISIONS[key] is torch.bfloat16 and not native and device_type == "cpu":
        warnings.warn(f"precision={key}: {why}; bf16 convolutions run {NON_NATIVE_BF16_SLOWDOWN} slower than fp32 "
                      f"here (benchmarks/precision.py). precision=auto picks fp32 on this machine.",
                      RuntimeWarning, stacklevel=2)
    return key


def autocast_dtype(precision: Any, device_type: str = "cpu") -> Optional[torch.dtype]:
    """The autocast dtype of ``precision`` (``auto`` or a spelling of :data:`PRECISIONS`, any case), None for fp32.

    ``None`` means fp32 (no autocast). Anything else raises a ``ValueError`` naming the value
    and the accepted spellings.
    """
    if precision is None:
        return None
    return PRECISIONS[resolve_precision(precision, device_type)]


def precision_name(dtype: Optional[torch.dtype]) -> str:
    """The short name recorded in metric files and checkpoints: ``bf16``, ``16`` or ``32``."""
    return {torch.bfloat16: "bf16", torch.float16: "16", None: "32"}[dtype]
