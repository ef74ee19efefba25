"""A small, fast 2D CNN for the CPU recipe (``light_fpn``).

Layout (``w = width``)::

    stride 2:  conv3x3/2 (3 -> w)                        + BN + ReLU
    stride 4:  conv3x3/2 (w -> 2w), residual block (2w)
    stride 8:  conv3x3/2 (2w -> 4w), residual block (4w)
    stride 16: conv3x3/2 (4w -> 6w), residual block (6w)

followed by an FPN-style top-down merge: 1x1 lateral convs to ``fpn_channels``
at strides 4, 8 and 16, each coarser level bilinearly upsampled to the size
of the next finer one and added, then a 3x3 conv + BN + ReLU and a 1x1
projection to ``out_channels`` at stride 4.
"""

from __future__ import annotations

import os
from typing import List, Optional

import torch
import torch.nn.functional as F
from torch import nn

from atlas.backbones.base import BACKBONES
from atlas.backbones.resnet_fpn import IMAGENET_MEAN, IMAGENET_STD, check_and_normalise
from atlas.backbones.weights import read_weights_file


def _conv_bn_relu(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


class _BasicBlock(nn.Module):
    """3x3 conv-BN-ReLU-3x3 conv-BN + identity, ReLU; ``(N, C, H, W) -> (N, C, H, W)``."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(channels)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.bn1(self.conv1(x)), inplace=True)
        return F.relu(self.bn2(self.conv2(y)) + x, inplace=True)


@BACKBONES.register("light_fpn")
class LightFPN(nn.Module):
    """Small CNN with FPN-style context from strides 8 and 16, output at stride 4.

    ``forward(images (N, 3, H, W) float RGB in [0, 1]) -> (N, out_channels, H/4, W/4)``;
    ``H`` and ``W`` must be multiples of 4 (any multiple: levels are merged by
    resizing to the finer level's size, so e.g. 160x120 works).

    Args:
        out_channels: channels of the output (32 by default).
        width: channels at stride 2; strides 4, 8, 16 use 2, 4 and 6 times it.
        fpn_channels: channels of the top-down merge.
        weights: optional local file with a state dict of this module
            (e.g. saved from an earlier run); loaded strictly.
    """

    stride: int = 4
    input_multiple: int = 4

    def __init__(
        self,
        out_channels: int = 32,
        width: int = 16,
        fpn_channels: int = 48,
        weights: Optional[str] = None,
    ) -> None:
        super().__init__()
        w = int(width)
        self.out_channels = int(out_channels)
        self.stem = _conv_bn_relu(3, w, stride=2)
        self.s4 = nn.Sequential(_conv_bn_relu(w, 2 * w, stride=2), _BasicBlock(2 * w))
        self.s8 = nn.Sequential(_conv_bn_relu(2 * w, 4 * w, stride=2), _BasicBlock(4 * w))
        self.s16 = nn.Sequential(_conv_bn_relu(4 * w, 6 * w, stride=2), _BasicBlock(6 * w))
        f = int(fpn_channels)
        self.lateral = nn.ModuleList([nn.Conv2d(c, f, 1) for c in (2 * w, 4 * w, 6 * w)])
        self.smooth = _conv_bn_relu(f, f)
        self.project = nn.Conv2d(f, self.out_channels, 1)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        if weights is not None:
            self._load(os.fspath(weights))

    def _load(self, path: str) -> None:
        state = read_weights_file(path, "light_fpn")
        try:
            self.load_state_dict(state, strict=True)
        except Exception as err:
            raise ValueError(f"light_fpn weights file {path!r} does not match this model: {err}") from err

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """``images (N, 3, H, W)`` RGB in [0, 1] -> features ``(N, out_channels, H/4, W/4)``."""
        x = check_and_normalise(images, self.stride, self.mean, self.std)
        c4 = self.s4(self.stem(x))
        c8 = self.s8(c4)
        c16 = self.s16(c8)
        levels: List[torch.Tensor] = [lat(c) for lat, c in zip(self.lateral, (c4, c8, c16))]
        top = levels[-1]
        for finer in reversed(levels[:-1]):
            top = finer + F.interpolate(top, size=finer.shape[-2:], mode="bilinear", align_corners=False)
        return self.project(self.smooth(top))



@BACKBONES.register("colour_pool")
class ColourPool(nn.Module):
    """No learned 2D weights: the ImageNet-normalised image, average-pooled by ``stride``.

    ``forward(images (N, 3, H, W) RGB in [0, 1]) -> (N, 3, H/stride, W/stride)``;
    ``stride=1`` gives the normalised image itself (features as fine as the
    pixels). An ablation of what the 2D CNN contributes: with
    ``accumulator=ray_cue`` the 3D CNN sees the classic photo-consistency
    cue (the colour variance over the frames that see a voxel) and nothing
    learned in 2D.
    """

    out_channels: int = 3
    fixed = True  # no weights, no state: the feature volume may be computed in the data loader

    def __init__(self, stride: int = 4) -> None:
        super().__init__()
        stride = int(stride)
        if stride < 1:
            raise ValueError(f"colour_pool: stride must be >= 1, got {stride}")
        self.stride = stride
        self.input_multiple = stride
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = check_and_normalise(images, self.stride, self.mean, self.std)
        return x if self.stride == 1 else F.avg_pool2d(x, self.stride)

    def extra_repr(self) -> str:
        return f"stride={self.stride}"


@BACKBONES.register("colour")
class Colour(ColourPool):
    """``colour_pool`` at stride 1: the ImageNet-normalised image itself, features as fine as the pixels.

    ``forward(images (N, 3, H, W)) -> (N, 3, H, W)``. With ``accumulator=ray_cue`` the 3D CNN sees
    the per-voxel photo-consistency at full image resolution (the CPU recipe's backbone).
    """

    def __init__(self, stride: int = 1) -> None:
        super().__init__(stride=stride)
