"""Reading backbone weights from a local file (nothing is ever downloaded)."""

from __future__ import annotations

import os
from typing import Any

import torch


def read_weights_file(path: str, what: str = "backbone", hint: str = "") -> Any:
    """The object saved with ``torch.save`` at the local file ``path``, loaded on the CPU.

    Only tensors and plain containers are unpickled (``weights_only=True``).
    Errors name the file: :class:`FileNotFoundError` when ``path`` is not a
    file (``"{what} weights file not found: {path!r}{hint}"``) and
    :class:`ValueError` when it cannot be read. Checking that the result is a
    state dict that fits the model is left to the caller.

    Args:
        path: file name (``str`` or path-like).
        what: which weights, for the messages (e.g. ``"backbone"``, ``"light_fpn"``).
        hint: text appended to the not-found message.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{what} weights file not found: {path!r}{hint}")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:
        raise ValueError(f"could not read {what} weights file {path!r}: {type(err).__name__}: {err}") from err
