"""Normalised grey patches as 2D features (``ncc``): no weights, their variance is the NCC cost.

For every pixel ``p`` of the grey image ``I`` (BT.601 luma of the RGB input
in [0, 1]) the ``size x size`` samples ``I(p + step * (i, j))``, ``i, j`` in
``-size // 2 .. size // 2``, minus their mean and divided by their norm::

    v(p) = (s - mean(s)) / sqrt(|s - mean(s)|^2 + size^2 * eps^2)

one channel per sample. Two unit vectors ``a``, ``b`` of zero mean have
``|a - b|^2 / 2 = 1 - a . b``, one minus their normalised cross-correlation,
so the variance of these channels over the frames that see a voxel
(``accumulator=ray_cue``) is the multi-view NCC cost of plane-sweep stereo:
one minus the squared norm of the mean vector. An affine change of a frame's
grey levels (exposure, gain, offset) leaves ``v`` unchanged; ``eps`` keeps a
flat patch (sensor noise only) near zero instead of a random unit vector.
Borders replicate the edge pixels.
"""

from __future__ import annotations

from typing import List, Tuple

import torch
from torch import nn

from atlas.backbones.base import BACKBONES
from atlas.backbones.census import LUMA, shifted_copies

__all__ = ["NormalisedPatches", "patch_offsets"]


def patch_offsets(size: int, step: int) -> List[Tuple[int, int]]:
    """``(dy, dx)`` of the ``size x size`` samples ``step`` pixels apart, centred on the pixel, row-major."""
    half = int(size) // 2
    return [(step * i, step * j) for i in range(-half, half + 1) for j in range(-half, half + 1)]


@BACKBONES.register("ncc")
class NormalisedPatches(nn.Module):
    """Zero-mean, unit-norm grey patches (module docstring), at full resolution.

    ``forward(images (N, 3, H, W) RGB in [0, 1]) -> (N, size * size, H, W)``.

    Args:
        size: samples per side of the patch (odd, at least 3).
        step: pixels between neighbouring samples (at least 1).
        eps: grey-level spread per sample below which a patch counts as flat (> 0).
    """

    fixed = True  # no weights, no state: the feature volume may be computed in the data loader
    stride = 1
    input_multiple = 1

    def __init__(self, size: int = 3, step: int = 2, eps: float = 0.002) -> None:
        super().__init__()
        if int(size) != size or int(size) < 3 or int(size) % 2 == 0:
            raise ValueError(f"ncc: size must be an odd integer >= 3, got {size!r}")
        if int(step) != step or int(step) < 1:
            raise ValueError(f"ncc: step must be an integer >= 1, got {step!r}")
        if not float(eps) > 0:
            raise ValueError(f"ncc: eps must be > 0, got {eps!r}")
        self.size, self.step, self.eps = int(size), int(step), float(eps)
        self.offsets = patch_offsets(self.size, self.step)
        self.out_channels = len(self.offsets)
        self.register_buffer("luma", torch.tensor(LUMA).view(1, 3, 1, 1), persistent=False)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        if images.dim() != 4 or images.shape[1] != 3:
            raise ValueError(f"expected images of shape (N, 3, H, W), got {tuple(images.shape)}")
        grey = (images.float() * self.luma).sum(1, keepdim=True)
        samples = shifted_copies(grey, self.offsets)
        centred = samples - samples.mean(1, keepdim=True)
        norm = (centred.square().sum(1, keepdim=True) + len(self.offsets) * self.eps ** 2).sqrt()
        return (centred / norm).to(images.dtype)

    def extra_repr(self) -> str:
        return f"size={self.size}, step={self.step}, eps={self.eps}"
