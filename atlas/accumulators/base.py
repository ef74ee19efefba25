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
    result = acc.result()                             # a VolumeResult
        result.features: (out_channels, X, Y, Z)  accumulated features (0 where never seen): the 3D CNN's input
        result.weight:   (1, X, Y, Z)             how many frames saw each voxel
        result.prior:    (2, X, Y, Z) or None     a TSDF prior and its confidence, where the accumulator gives one

``out_channels`` is declared as a function of the input channels:
``acc.out_channels(in_channels) -> int`` (``mean`` returns ``in_channels``).
:class:`VolumeResult` unpacks as the pair ``(features, weight)`` (``volume, weight = acc.result()``).
An accumulator that returns a plain ``(volume, weight)`` tuple instead is accepted: the model wraps it with
:func:`volume_result` (no prior); anything else is a :class:`TypeError` naming the accumulator.

Optional capabilities, declared on :class:`Accumulator` with their defaults
(override them in a subclass):

* ``batch_keys`` (tuple of str, default ``()``): per-frame batch entries the
  model passes to ``add`` as keyword arguments, sliced like the frames
  (``ray_placement`` asks for ``("depths",)``);
* ``aux_losses() -> dict[str, Tensor]`` (default ``{}``): scalar loss terms
  the model adds to the heads' losses after each forward pass;
* ``provides_prior`` (bool, default False): its results carry a ``prior``
  (``ray_cue`` with ``ray: true``: the TSDF fused from each ray's least-variance
  depth and its confidence). The model hands the prior to the heads as
  ``context["prior"]``, resolves a head's ``use_prior: auto`` with this flag and
  refuses a head that reads a prior (``Head.uses_prior``) when it is False.
  Whether the prior's channels are also among the ``features`` is the
  accumulator's own choice (``ray_cue``'s are: they are its last two);
* ``take_result() -> VolumeResult`` (default ``result()``): the result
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

from dataclasses import dataclass
from typing import Any, Dict, Iterator, Optional, Tuple

from torch import Tensor, nn

from atlas.runtime.registry import Registry

__all__ = ["ACCUMULATORS", "Accumulator", "VolumeResult", "volume_result"]


@dataclass(frozen=True, eq=False)
class VolumeResult:
    """One scene's accumulated volume: what :meth:`Accumulator.result` returns.

    ``features`` (C, X, Y, Z): the volume the 3D CNN reads (``C = out_channels(in_channels)``, 0 where
    never seen); ``weight`` (1, X, Y, Z): how many frames saw each voxel; ``prior`` (2, X, Y, Z) or None:
    a TSDF prior (negative in front of a surface) and its confidence in [0, 1], on the same grid, for the
    heads that read one (``context["prior"]``). Shapes are checked when it is made (:class:`ValueError`).

    It unpacks as the pair ``(features, weight)``, so ``volume, weight = acc.result()`` reads it as
    the plain tuple of earlier accumulators.
    """

    features: Tensor
    weight: Tensor
    prior: Optional[Tensor] = None

    def __post_init__(self) -> None:
        if self.features.dim() != 4:
            raise ValueError(f"VolumeResult: features must be (C, X, Y, Z), got {tuple(self.features.shape)}")
        dims = tuple(self.features.shape[1:])
        if tuple(self.weight.shape) != (1, *dims):
            raise ValueError(f"VolumeResult: weight must be {(1, *dims)} like the features, got "
                             f"{tuple(self.weight.shape)}")
        if self.prior is not None and tuple(self.prior.shape) != (2, *dims):
            raise ValueError(f"VolumeResult: prior must be (tsdf, confidence) {(2, *dims)}, got "
                             f"{tuple(self.prior.shape)}")

    def __iter__(self) -> Iterator[Tensor]:
        """``features, weight`` (the former tuple; the prior is read by name)."""
        return iter((self.features, self.weight))


def volume_result(value: Any, accumulator: Any = None) -> VolumeResult:
    """``value`` as returned by an accumulator's ``result()`` / ``take_result()``, as a :class:`VolumeResult`.

    A :class:`VolumeResult` is returned as it is. A plain ``(volume, weight)`` pair of tensors (what
    accumulators returned before) is wrapped, without a prior; an accumulator that gives a prior
    (``provides_prior``, or the former ``prior_channels`` slice, which nothing reads any more) must return a
    :class:`VolumeResult` with it. Anything else raises :class:`TypeError` naming ``accumulator``.
    """
    if isinstance(value, VolumeResult):
        return value
    owner = f"accumulator {type(accumulator).__name__}" if accumulator is not None else "an accumulator"
    if isinstance(value, (tuple, list)) and len(value) == 2 and all(isinstance(v, Tensor) for v in value):
        if accumulator is not None and (bool(getattr(accumulator, "provides_prior", False))
                                        or hasattr(accumulator, "prior_channels")):
            # prior_channels (a slice of the volume) was the prior's former route; the model no longer reads it
            raise TypeError(f"{owner} gives a TSDF prior (provides_prior, or the former prior_channels) but its "
                            f"result is a plain (volume, weight) tuple; return atlas.accumulators.base."
                            f"VolumeResult(features, weight, prior) with the (2, X, Y, Z) prior and declare "
                            f"provides_prior = True")
        return VolumeResult(value[0], value[1])
    what = type(value).__name__ if not isinstance(value, (tuple, list)) else f"a {type(value).__name__} of {len(value)}"
    raise TypeError(f"{owner}: result() returned {what}; return atlas.accumulators.base.VolumeResult(features "
                    f"(C, X, Y, Z), weight (1, X, Y, Z), prior (2, X, Y, Z) or None), or the pair (volume, weight)")


class Accumulator(nn.Module):
    """Base class of accumulators: the contract above, with the defaults of the optional capabilities."""

    #: members every accumulator has (checked when it is built)
    required = ("reset", "add", "result", "out_channels")
    #: optional capabilities with defaults (set on a class that does not inherit when it is built)
    optional = ("batch_keys", "aux_losses", "take_result", "provides_prior", "bind_backbone", "fixed")

    #: per-frame batch entries passed to ``add`` as keyword arguments
    batch_keys: Tuple[str, ...] = ()
    #: its results carry a TSDF prior (``VolumeResult.prior``), which the model hands to the heads
    provides_prior: bool = False
    #: a fixed function of its inputs (no weights, no state between volumes, no randomness)
    fixed: bool = False

    def out_channels(self, in_channels: int) -> int:
        raise NotImplementedError

    def reset(self, grid, device=None) -> None:
        raise NotImplementedError

    def add(self, features: Tensor, intrinsics: Tensor, cam_to_world: Tensor, **batch_entries: Tensor) -> None:
        raise NotImplementedError

    def result(self) -> VolumeResult:
        raise NotImplementedError

    def aux_losses(self) -> Dict[str, Tensor]:
        """Scalar loss terms of the last forward pass (default: none)."""
        return {}

    def take_result(self) -> VolumeResult:
        """``result()`` when the accumulator will be reset next (default: ``result()`` itself)."""
        return self.result()

    def bind_backbone(self, learned: bool) -> None:
        """Told once by the model whether the backbone's weights train (default: ignored)."""


ACCUMULATORS = Registry("accumulators", base=Accumulator)
