"""Decoder contract and registry.

A decoder is the 3D CNN that refines the accumulated feature volume::

    forward(volume: (B, in_channels, X, Y, Z)) -> list of B-batched feature volumes, coarse to fine

``X, Y, Z`` are divisible by ``2 ** (num_scales_down)`` (8 for the paper).
The decoder declares:

* ``out_channels``: list of ints, channels of each returned volume (coarse to fine),
* ``scales``: list of ints, the voxel-size factor of each returned volume relative
  to the input grid (``[4, 2, 1]`` for the paper: 16, 8 and 4 cm for a 4 cm grid).
* ``input_multiple``: int, the input grid dims must be divisible by it (8 for the paper).

Built as ``DECODERS.build(cfg, in_channels=...)``.
"""

from __future__ import annotations

from ..registry import Registry

DECODERS = Registry("decoders")
