"""ResNet + FPN backbone with the panoptic-FPN semantic merge (the paper's 2D network).

The trunk is a torchvision ResNet (18, 34 or 50 layers) built with
``weights=None``; ImageNet weights are only read from a local file the user
names (``weights=PATH``, a torchvision ``resnet*`` state dict). An FPN turns
C2..C5 (strides 4, 8, 16, 32) into P2..P5 with ``fpn_channels`` each, and the
semantic merge of Kirillov et al., "Panoptic Feature Pyramid Networks" (2019)
brings every level to stride 4 (3x3 conv + GroupNorm + ReLU, then 2x bilinear
upsampling, repeated until stride 4; P2 gets one conv without upsampling),
sums them and projects to ``out_channels`` with a 1x1 conv.

Registered names: ``resnet18_fpn``, ``resnet34_fpn``, ``resnet50_fpn``.
"""

from __future__ import annotations

import math
import os
from collections import OrderedDict
from typing import Any, Callable, Dict, List, Mapping, Optional

import torch
import torch.nn.functional as F
import torchvision
from torch import nn
from torchvision.ops import FeaturePyramidNetwork, FrozenBatchNorm2d

from atlas.backbones.base import BACKBONES
from atlas.backbones.weights import read_weights_file

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def check_and_normalise(images: torch.Tensor, stride: int, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """Check ``images (N, 3, H, W)`` (``H``, ``W`` multiples of ``stride``) and return ``(images - mean) / std``.

    ``mean`` / ``std`` are ``(1, 3, 1, 1)`` and are cast to the images' dtype.
    """
    if images.dim() != 4 or images.shape[1] != 3:
        raise ValueError(f"expected images of shape (N, 3, H, W), got {tuple(images.shape)}")
    h, w = images.shape[-2:]
    if h % stride or w % stride:
        raise ValueError(f"image size {h}x{w} must be a multiple of the backbone stride {stride}")
    return (images - mean.to(images.dtype)) / std.to(images.dtype)


_RESNETS: Dict[int, Callable[..., nn.Module]] = {
    18: torchvision.models.resnet18,
    34: torchvision.models.resnet34,
    50: torchvision.models.resnet50,
}

_NORMS = ("bn", "gn", "frozen_bn")


def _group_count(channels: int, preferred: int = 32) -> int:
    """Largest group count <= ``preferred`` that divides ``channels``."""
    return math.gcd(int(channels), int(preferred)) or 1


def _trunk_norm_layer(norm: str) -> Callable[[int], nn.Module]:
    if norm == "bn":
        return nn.BatchNorm2d
    if norm == "frozen_bn":
        return FrozenBatchNorm2d
    if norm == "gn":
        return lambda c: nn.GroupNorm(_group_count(c), c)
    raise ValueError(f"unknown norm {norm!r}; expected one of {_NORMS}")


def _extract_state_dict(obj: Any, path: str) -> Mapping[str, torch.Tensor]:
    """Accept a bare state dict or one wrapped as ``{"state_dict": ...}`` / ``{"model": ...}``."""
    if isinstance(obj, Mapping):
        for key in ("state_dict", "model"):
            inner = obj.get(key)
            if isinstance(inner, Mapping) and inner and all(isinstance(v, torch.Tensor) for v in inner.values()):
                obj = inner
                break
        if all(isinstance(v, torch.Tensor) for v in obj.values()):
            return {(k[len("module."):] if k.startswith("module.") else k): v for k, v in obj.items()}
    raise ValueError(f"backbone weights file {path!r} does not hold a state dict (a mapping of names to tensors)")


def load_trunk_weights(trunk: nn.Module, path: str) -> None:
    """Load a torchvision ResNet state dict from the local file ``path`` into ``trunk``.

    ``fc.*`` keys (the ImageNet classifier) are ignored; every other missing,
    unexpected or mis-shaped key is an error naming the file.
    """
    path = os.fspath(path)
    obj = read_weights_file(
        path,
        "backbone",
        " (weights are never downloaded; save a torchvision ResNet state dict there or set weights=null)",
    )
    state = {k: v for k, v in _extract_state_dict(obj, path).items() if not k.startswith("fc.")}
    own = trunk.state_dict()
    missing = sorted(k for k in own if k not in state and not k.endswith("num_batches_tracked"))
    unexpected = sorted(k for k in state if k not in own and not k.endswith("num_batches_tracked"))
    shape_bad = sorted(
        f"{k}: file {tuple(state[k].shape)} vs model {tuple(own[k].shape)}"
        for k in state
        if k in own and tuple(state[k].shape) != tuple(own[k].shape)
    )
    if missing or unexpected or shape_bad:
        def head(items: List[str]) -> str:
            return ", ".join(items[:5]) + (f" ... ({len(items)} in all)" if len(items) > 5 else "")

        parts = []
        if missing:
            parts.append(f"missing keys: {head(missing)}")
        if unexpected:
            parts.append(f"unexpected keys: {head(unexpected)}")
        if shape_bad:
            parts.append(f"shape mismatches: {head(shape_bad)}")
        raise ValueError(
            f"backbone weights file {path!r} does not match the {type(trunk).__name__} trunk "
            f"(wrong depth, or a non-BatchNorm trunk?): " + "; ".join(parts)
        )
    trunk.load_state_dict(state, strict=False)


class _MergeLevel(nn.Sequential):
    """One FPN level to stride 4: ``max(1, n_up)`` x (3x3 conv + GN + ReLU [+ 2x bilinear up])."""

    def __init__(self, in_channels: int, channels: int, n_up: int) -> None:
        layers: List[nn.Module] = []
        for i in range(max(1, n_up)):
            layers += [
                nn.Conv2d(in_channels if i == 0 else channels, channels, 3, padding=1, bias=False),
                nn.GroupNorm(_group_count(channels), channels),
                nn.ReLU(inplace=True),
            ]
            if n_up > 0:
                layers.append(nn.Upsample(scale_factor=2, mode="bilinear", align_corners=False))
        super().__init__(*layers)


class ResNetFPN(nn.Module):
    """ResNet trunk + FPN + panoptic-FPN semantic merge.

    ``forward(images (N, 3, H, W) float RGB in [0, 1]) -> (N, out_channels, H/4, W/4)``.

    ``H`` and ``W`` must be multiples of 4 (the output stride); sizes that are
    not multiples of 32 are zero-padded (after ImageNet normalisation, i.e.
    with the mean colour) at the bottom / right and the output is cropped, so
    feature pixel ``(v, u)`` always covers image pixels ``4v..4v+3, 4u..4u+3``.

    Args:
        depth: 18, 34 or 50.
        out_channels: channels of the output feature map (32 in the paper).
        fpn_channels: channels of P2..P5.
        merge_channels: channels inside the semantic merge branches.
        weights: path of a local torchvision ResNet state dict (ImageNet) for
            the trunk, or ``None`` for random initialisation.
        norm: trunk normalisation: ``"bn"`` (BatchNorm2d), ``"frozen_bn"``
            (fixed affine, torchvision's FrozenBatchNorm2d; what detection
            models do with batch 1) or ``"gn"`` (GroupNorm, cannot load
            BatchNorm weights).
        freeze_at: freeze the stem (1) and also layer1..layer{freeze_at-1}
            (2..5); 0 trains everything.
    """

    stride: int = 4
    input_multiple: int = 32

    def __init__(
        self,
        depth: int = 50,
        out_channels: int = 32,
        fpn_channels: int = 256,
        merge_channels: int = 128,
        weights: Optional[str] = None,
        norm: str = "bn",
        freeze_at: int = 0,
    ) -> None:
        super().__init__()
        depth = int(depth)
        if depth not in _RESNETS:
            raise ValueError(f"ResNetFPN depth must be one of {sorted(_RESNETS)}, got {depth}")
        if norm not in _NORMS:
            raise ValueError(f"unknown norm {norm!r}; expected one of {_NORMS}")
        self.depth = depth
        self.out_channels = int(out_channels)
        self.norm = norm

        trunk = _RESNETS[depth](weights=None, norm_layer=_trunk_norm_layer(norm))
        trunk.fc = nn.Identity()
        trunk.avgpool = nn.Identity()
        if weights is not None:
            load_trunk_weights(trunk, weights)
        self.trunk = trunk

        expansion = 4 if depth >= 50 else 1
        c_in = [64 * expansion, 128 * expansion, 256 * expansion, 512 * expansion]
        self.fpn = FeaturePyramidNetwork(c_in, int(fpn_channels))
        self.merge = nn.ModuleList([_MergeLevel(int(fpn_channels), int(merge_channels), n) for n in range(4)])
        self.project = nn.Conv2d(int(merge_channels), self.out_channels, 1)

        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self._freeze(int(freeze_at))

    def _freeze(self, freeze_at: int) -> None:
        if freeze_at <= 0:
            return
        modules: List[nn.Module] = [self.trunk.conv1, self.trunk.bn1]
        modules += [getattr(self.trunk, f"layer{i}") for i in range(1, min(freeze_at, 5))]
        for m in modules:
            for p in m.parameters():
                p.requires_grad_(False)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """``images (N, 3, H, W)`` RGB in [0, 1] -> features ``(N, out_channels, H/4, W/4)``."""
        x = check_and_normalise(images, self.stride, self.mean, self.std)
        h, w = images.shape[-2:]
        m = self.input_multiple
        pad_h, pad_w = (-h) % m, (-w) % m
        if pad_h or pad_w:
            x = F.pad(x, (0, pad_w, 0, pad_h))

        t = self.trunk
        x = t.maxpool(t.relu(t.bn1(t.conv1(x))))
        c2 = t.layer1(x)
        c3 = t.layer2(c2)
        c4 = t.layer3(c3)
        c5 = t.layer4(c4)
        pyramid = self.fpn(OrderedDict([("p2", c2), ("p3", c3), ("p4", c4), ("p5", c5)]))
        merged = None
        for branch, p in zip(self.merge, pyramid.values()):
            y = branch(p)
            merged = y if merged is None else merged + y
        out = self.project(merged)
        if pad_h or pad_w:
            out = out[..., : h // self.stride, : w // self.stride]
        return out


class _FixedDepth(ResNetFPN):
    """A :class:`ResNetFPN` whose depth is fixed by the registered name."""

    DEPTH: int = 50

    def __init__(
        self,
        out_channels: int = 32,
        fpn_channels: int = 256,
        merge_channels: int = 128,
        weights: Optional[str] = None,
        norm: str = "bn",
        freeze_at: int = 0,
    ) -> None:
        super().__init__(
            depth=self.DEPTH,
            out_channels=out_channels,
            fpn_channels=fpn_channels,
            merge_channels=merge_channels,
            weights=weights,
            norm=norm,
            freeze_at=freeze_at,
        )


@BACKBONES.register("resnet18_fpn")
class ResNet18FPN(_FixedDepth):
    """ResNet-18 + FPN + semantic merge (see :class:`ResNetFPN`)."""

    DEPTH = 18


@BACKBONES.register("resnet34_fpn")
class ResNet34FPN(_FixedDepth):
    """ResNet-34 + FPN + semantic merge (see :class:`ResNetFPN`)."""

    DEPTH = 34


@BACKBONES.register("resnet50_fpn")
class ResNet50FPN(_FixedDepth):
    """ResNet-50 + FPN + semantic merge, the paper's backbone (see :class:`ResNetFPN`)."""

    DEPTH = 50
