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
"""

from __future__ import annotations

from ..registry import Registry

BACKBONES = Registry("backbones")
