"""The one mapping from a precision setting (``precision=bf16``, ``trainer.precision=16-mixed``) to an autocast dtype.

Every command that turns a precision string into a dtype goes through :func:`autocast_dtype`,
so all of them accept the same spellings and reject the same typos (none falls back to fp32).
"""

from __future__ import annotations

from typing import Any, Dict, Optional

import torch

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


def autocast_dtype(precision: Any) -> Optional[torch.dtype]:
    """The autocast dtype of ``precision`` (a spelling of :data:`PRECISIONS`, any case; ints 16/32 too), None for fp32.

    ``None`` means fp32 (no autocast). Anything else raises a ``ValueError`` naming the value
    and the accepted spellings.
    """
    if precision is None:
        return None
    key = str(precision).strip().lower()
    if key not in PRECISIONS:
        raise ValueError(f"unknown precision {precision!r}; accepted: {', '.join(PRECISIONS)} (or null for fp32)")
    return PRECISIONS[key]
