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

Optional capabilities, declared on :class:`Accumulator` with their defaults
(override them in a subclass):

* ``batch_keys`` (tuple of str, default ``()``): per-frame batch entries the
  model passes to ``add`` as keyword arguments, sliced like the frames
  (``ray_placement`` asks for ``("depths",)``);
* ``aux_losses() -> dict[str, Tensor]`` (default ``{}``): scalar loss terms
  the model adds to the heads' losses after each forward pass;
* ``prior_channels(in_channels) -> slice | None`` (default None): the
  volume channels that hold a TSDF prior, ``(tsdf, confidence)`` (``ray_cue``'s
  ray channels); the model hands them to the heads as
  ``context["prior"]`` (a TSDF head with ``use_prior`` reads them);
* ``take_result() -> (volume, weight)`` (default ``result()``): the result
  when the accumulator is not used again before the next ``reset``, so it may
  hand over its own storage (``mean`` divides the sum in place: no second
  volume in memory); used by reconstruction;
* ``bind_backbone(learned: bool) -> None`` (default: nothing): called by the
  model once, after both parts are built and before ``out_channels``, with
  whether the backbone has weights that train. ``ray_cue`` keeps the feature
  channels (mean, variance) only then, unless told otherwise: fixed features
  give the 3D CNN the ray cue alone, learned ones must reach the volume to
  get a gradient;
* ``fixed`` (bool, default False): the accumulator is a fixed function of
  its inputs (no weights, no state kept between volumes, no randomness), like
  ``mean``. With a ``fixed`` backbone the feature volume then needs no
  gradient, and CPU training computes it in the data loader
  (``data.volume_in_loader``, :class:`atlas.training.loader_volume.LoaderVolume`).
"""

from __future__ import annotations

from typing import Dict, Optional, Tuple

from torch import Tensor, nn

from atlas.runtime.registry import Registry


class Accumulator(nn.Module):
    """Base class of accumulators: the contract above, with the defaults of the optional capabilities."""

    #: members every accumulator has (checked when it is built)
    required = ("reset", "add", "result", "out_channels")
    #: optional capabilities with defaults (set on a class that does not inherit when it is built)
    optional = ("batch_keys", "aux_losses", "take_result", "prior_channels", "bind_backbone", "fixed")

    #: per-frame batch entries passed to ``add`` as keyword arguments
    batch_keys: Tuple[str, ...] = ()
    #: a fixed function of its inputs (no weights, no state between volumes, no randomness)
    fixed: bool = False

    def out_channels(self, in_channels: int) -> int:
        raise NotImplementedError

    def reset(self, grid, device=None) -> None:
        raise NotImplementedError

    def add(self, features: Tensor, intrinsics: Tensor, cam_to_world: Tensor, **batch_entries: Tensor) -> None:
        raise NotImplementedError

    def result(self) -> Tuple[Tensor, Tensor]:
        raise NotImplementedError

    def aux_losses(self) -> Dict[str, Tensor]:
        """Scalar loss terms of the last forward pass (default: none)."""
        return {}

    def take_result(self) -> Tuple[Tensor, Tensor]:
        """``result()`` when the accumulator will be reset next (default: ``result()`` itself)."""
        return self.result()

    def prior_channels(self, in_channels: int) -> Optional[slice]:
        """The channels ``(tsdf, confidence)`` of the volume that are a TSDF prior (default: none)."""
        return None

    def bind_backbone(self, learned: bool) -> None:
        """Told once by the model whether the backbone's weights train (default: ignored)."""


ACCUMULATORS = Registry("accumulators", base=Accumulator)
