"""Accumulator contract and registry.

An accumulator turns per-frame 2D feature maps into one feature volume on a
:class:`~atlas.geometry.grid.VoxelGrid`. It is stateful so that the same
object serves training (a batch of ~50 frames, differentiable) and inference
(thousands of frames streamed in chunks, memory independent of the count)::

    acc.reset(grid)                                   # start a new volume
    acc.add(features, intrinsics, cam_to_world)       # any number of times
        features:     (T, C, h, w) feature maps of T frames
        intrinsics:   (T, 3, 3) pinhole K *of the feature map* (already scaled by 1 / stride)
        cam_to_world: (T, 4, 4) OpenCV camera (x right, y down, z forward) to world, metres
    volume, weight = acc.result()
        volume: (out_channels, X, Y, Z)  accumulated features (0 where never seen)
        weight: (1, X, Y, Z)             how many frames saw each voxel

``out_channels`` is declared as a function of the input channels:
``acc.out_channels(in_channels) -> int`` (``mean`` returns ``in_channels``).
"""

from __future__ import annotations

from ..registry import Registry

ACCUMULATORS = Registry("accumulators")
