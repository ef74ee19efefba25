"""A soft census transform as 2D features (``census``): no weights, robust to each frame's photometry.

For every pixel ``p`` of the grey image ``I`` (BT.601 luma of the RGB input
in [0, 1]) and each of ``points`` neighbours ``p + o`` on a ring of
``radius`` pixels (8 points: the four axis and four diagonal neighbours at
that distance), one channel::

    tanh((I(p + o) - I(p)) / softness)

the census bit "is the neighbour brighter", made soft so that a flat patch
reads 0 instead of a coin flip of the sensor noise. A monotonic change of the
image (exposure, gain, gamma, a colour cast) keeps every clear bit, so the
variance of these channels over the frames that see a voxel
(``accumulator=ray_cue``) compares local structure, as the census cost of the
plane-sweep baseline (:mod:`atlas.baselines.mvs`) does, instead of raw
colour. Borders replicate the edge pixels.

``colour=True`` appends the ImageNet-normalised image (``colour``'s 3
channels) after the census channels.
"""

from __future__ import annotations

from typing import List, Tuple

import torch
import torch.nn.functional as F
from torch import nn

from atlas.backbones.base import BACKBONES
from atlas.backbones.resnet_fpn import IMAGENET_MEAN, IMAGENET_STD, check_and_normalise

__all__ = ["Census", "census_offsets", "shifted_copies", "LUMA"]

#: BT.601 luma weights of R, G, B
LUMA = (0.299, 0.587, 0.114)


def shifted_copies(grey: torch.Tensor, offsets: List[Tuple[int, int]]) -> torch.Tensor:
    """``grey (N, 1, H, W)`` -> ``(N, len(offsets), H, W)``: channel ``k`` holds ``grey(p + offsets[k])`` at ``p``
    (``(dy, dx)`` offsets, borders replicating the edge pixels)."""
    r = max(max(abs(dy), abs(dx)) for dy, dx in offsets)
    padded = F.pad(grey, (r, r, r, r), mode="replicate")
    H, W = grey.shape[-2:]
    return torch.cat([padded[..., r + dy:r + dy + H, r + dx:r + dx + W] for dy, dx in offsets], 1)


def census_offsets(radius: int, points: int) -> List[Tuple[int, int]]:
    """``(dy, dx)`` of the neighbours: 4 (axis) or 8 (axis and diagonal) points at ``radius`` pixels."""
    r = int(radius)
    axis = [(0, r), (r, 0), (0, -r), (-r, 0)]
    diagonal = [(r, r), (r, -r), (-r, -r), (-r, r)]
    if int(points) == 4:
        return axis
    if int(points) == 8:
        return axis + diagonal
    raise ValueError(f"census: points must be 4 or 8, got {points!r}")


@BACKBONES.register("census")
class Census(nn.Module):
    """Soft census bits of the grey image (module docstring), at full resolution.

    ``forward(images (N, 3, H, W) RGB in [0, 1]) -> (N, points [+ 3], H, W)``.

    Args:
        radius: distance of the neighbours in pixels (at least 1).
        points: 4 or 8 neighbours.
        softness: grey-level difference at which a bit reaches tanh(1) = 0.76.
        colour: also return the normalised image (3 more channels).
    """

    fixed = True  # no weights, no state: the feature volume may be computed in the data loader
    stride = 1
    input_multiple = 1

    def __init__(self, radius: int = 2, points: int = 8, softness: float = 0.01, colour: bool = False) -> None:
        super().__init__()
        if int(radius) < 1 or int(radius) != radius:
            raise ValueError(f"census: radius must be an integer >= 1, got {radius!r}")
        if not float(softness) > 0:
            raise ValueError(f"census: softness must be > 0, got {softness!r}")
        self.radius = int(radius)
        self.offsets = census_offsets(self.radius, points)
        self.softness = float(softness)
        self.colour = bool(colour)
        self.out_channels = len(self.offsets) + 3 * int(self.colour)
        self.register_buffer("luma", torch.tensor(LUMA).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        normalised = check_and_normalise(images, 1, self.mean, self.std)
        x = images.float()
        grey = (x * self.luma).sum(1, keepdim=True)
        out = torch.tanh((shifted_copies(grey, self.offsets) - grey) / self.softness).to(images.dtype)
        return torch.cat([out, normalised], 1) if self.colour else out

    def extra_repr(self) -> str:
        return f"radius={self.radius}, points={len(self.offsets)}, softness={self.softness}, colour={self.colour}"
