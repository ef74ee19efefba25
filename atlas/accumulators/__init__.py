"""Accumulators: per-frame feature maps -> one feature volume (see :mod:`.base`)."""

from atlas.accumulators import (
    mean,  # noqa: F401  (registers "mean")
    ray_cue,  # noqa: F401  (registers "ray_cue")
    ray_placement,  # noqa: F401  (registers "ray_placement")
)
from atlas.accumulators.base import ACCUMULATORS, Accumulator, VolumeResult, volume_result

__all__ = ["ACCUMULATORS", "Accumulator", "VolumeResult", "volume_result"]
