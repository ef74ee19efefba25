"""Accumulators: per-frame feature maps -> one feature volume (see :mod:`.base`)."""

from .base import ACCUMULATORS
from . import mean  # noqa: F401  (registers "mean")

__all__ = ["ACCUMULATORS"]
