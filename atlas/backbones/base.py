"""Backbone contract and registry.

A backbone is a ``torch.nn.Module`` mapping images to a feature map::

    forward(images: (N, 3, H, W) float in [0, 1], RGB) -> (N, out_channels, H / stride, W / stride)

It declares two attributes: ``stride`` (int, 4 for the paper's model) and
``out_channels`` (int, 32 in the paper). ``H`` and ``W`` must be divisible by
the backbone's input multiple (32 for the ResNet-FPN family). Colour
normalisation (e.g. ImageNet mean / std) happens inside the backbone.

Registered classes are built as ``BACKBONES.build(cfg)`` where ``cfg`` is the
``backbone`` config group without Hydra-specific keys. Pretrained weights are
only ever read from a local file the user names (``weights: PATH``); nothing is
downloaded.

Plugins inherit from :class:`Backbone` (a class that does not must have
``forward``, ``stride`` and ``out_channels``, or building it fails saying so).
One optional capability, declared on :class:`Backbone` with its default:

* ``fixed`` (bool, default False): the backbone is a fixed function of the
  images (no weights, no state, no randomness), like the ``colour``
  backbones. With a ``fixed`` accumulator the feature volume then needs no
  gradient, and CPU training computes it in the data loader
  (``data.volume_in_loader``, :class:`atlas.training.loader_volume.LoaderVolume`).
"""

from __future__ import annotations

from torch import nn

from atlas.runtime.registry import Registry


class Backbone(nn.Module):
    """Base class of backbones: set ``stride`` and ``out_channels`` (ints) in ``__init__``, define ``forward``."""

    #: members every backbone has (checked when it is built)
    required = ("forward", "stride", "out_channels")
    #: optional capabilities with defaults
    optional: tuple = ("fixed",)

    #: a fixed function of the images (no weights, no state, no randomness)
    fixed: bool = False

    stride: int
    out_channels: int


BACKBONES = Registry("backbones", base=Backbone)
