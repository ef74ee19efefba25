"""The paper's 3D encoder-decoder (SPEC section 5).

For ``channels = (c0, c1, ..., c_{n-1})`` (``n`` scales, input grid = scale 1)::

    stem:     3x3x3 conv in_channels -> c0 + BN + ReLU
    encoder:  scale s: encoder_blocks[s] residual blocks at c_s;
              between scales a 3x3x3 stride-2 conv c_{s-1} -> c_s + BN + ReLU
    decoder:  from the bottleneck (scale n-1, no output), for s = n-2 .. 0:
              x2 trilinear upsampling + 1x1x1 conv c_{s+1} -> c_s + BN + ReLU,
              + encoder skip of scale s, then decoder_blocks[n-2-s] residual blocks
              -> output at voxel factor 2**s

Residual block: 3x3x3 conv-BN-ReLU-3x3x3 conv-BN + identity, ReLU.

Grid alignment: a stride-2, padding-1 3x3x3 conv puts coarse voxel ``k`` at
fine voxel ``2k`` (the :class:`~atlas.geometry.grid.VoxelGrid` convention,
coarse dims = ``ceil(fine / 2)``). The upsampling respects that: fine voxel
``j`` reads coarse coordinate ``j / 2`` (linear interpolation between
neighbours, the last coarse voxel replicated past the end), then is cropped to
the skip's size. ``align="half_pixel"`` uses torch's ``align_corners=False``
x2 instead (a quarter-coarse-voxel shift). The 1x1x1 conv is applied *before*
the (linear, weights summing to one) interpolation, which gives exactly the
same result as after it, at an eighth of the cost.
"""

from __future__ import annotations

from typing import List, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from .base import DECODERS

_NORMS = ("bn", "gn", "none")


def _norm3d(norm: str, channels: int) -> nn.Module:
    if norm == "bn":
        return nn.BatchNorm3d(channels)
    if norm == "gn":
        groups = max(1, min(8, channels))
        while channels % groups:
            groups -= 1
        return nn.GroupNorm(groups, channels)
    if norm == "none":
        return nn.Identity()
    raise ValueError(f"unknown norm {norm!r}; expected one of {_NORMS}")


def _conv_norm_relu(cin: int, cout: int, kernel: int, stride: int, norm: str) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv3d(cin, cout, kernel, stride=stride, padding=kernel // 2, bias=norm == "none"),
        _norm3d(norm, cout),
        nn.ReLU(inplace=True),
    )


class ResBlock3d(nn.Module):
    """3x3x3 conv-norm-ReLU-3x3x3 conv-norm + identity, ReLU; ``(B, C, X, Y, Z) -> same``."""

    def __init__(self, channels: int, norm: str = "bn") -> None:
        super().__init__()
        bias = norm == "none"
        self.conv1 = nn.Conv3d(channels, channels, 3, padding=1, bias=bias)
        self.norm1 = _norm3d(norm, channels)
        self.conv2 = nn.Conv3d(channels, channels, 3, padding=1, bias=bias)
        self.norm2 = _norm3d(norm, channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.norm1(self.conv1(x)), inplace=True)
        return F.relu(self.norm2(self.conv2(y)) + x, inplace=True)


def upsample2_grid_aligned(x: torch.Tensor) -> torch.Tensor:
    """x2 trilinear upsampling with fine voxel ``j`` at coarse coordinate ``j / 2``.

    ``(B, C, X, Y, Z) -> (B, C, 2X, 2Y, 2Z)``: even fine voxels copy their
    coarse voxel, odd ones average it with the next one (the last coarse voxel
    is replicated past the end).
    """
    size = [2 * d - 1 for d in x.shape[-3:]]
    y = F.interpolate(x, size=size, mode="trilinear", align_corners=True)
    return F.pad(y, (0, 1, 0, 1, 0, 1), mode="replicate")


def match_size(x: torch.Tensor, size: Sequence[int]) -> torch.Tensor:
    """Crop (at the end) or zero-pad (at the end) the last three dims of ``x`` to ``size``."""
    x = x[..., : size[0], : size[1], : size[2]]
    pad = [size[2] - x.shape[-1], size[1] - x.shape[-2], size[0] - x.shape[-3]]
    if any(pad):
        x = F.pad(x, (0, pad[0], 0, pad[1], 0, pad[2]))
    return x


class _Up(nn.Module):
    """1x1x1 conv (c_in -> c_out) + x2 upsampling + norm + ReLU, sized like the skip."""

    def __init__(self, cin: int, cout: int, norm: str, align: str) -> None:
        super().__init__()
        self.conv = nn.Conv3d(cin, cout, 1, bias=norm == "none")
        self.norm = _norm3d(norm, cout)
        self.align = align

    def forward(self, x: torch.Tensor, size: Sequence[int]) -> torch.Tensor:
        x = self.conv(x)
        if self.align == "grid":
            x = upsample2_grid_aligned(x)
        else:
            x = F.interpolate(x, scale_factor=2, mode="trilinear", align_corners=False)
        x = match_size(x, size)
        return F.relu(self.norm(x), inplace=True)


@DECODERS.register("encoder_decoder")
class EncoderDecoder3d(nn.Module):
    """Residual 3D U-Net with additive skips; returns decoded volumes coarse to fine.

    ``forward(volume (B, in_channels, X, Y, Z)) -> [ (B, out_channels[i], X_i, Y_i, Z_i) ]``
    with ``X_i = ceil(X / scales[i])`` (same for Y, Z). For the paper's
    4 scales: ``scales == [4, 2, 1]``, ``out_channels == [128, 64, 32]``.
    Any grid size works; sizes divisible by ``2 ** (len(channels) - 1)`` keep
    every scale exact.

    Args:
        in_channels: channels of the accumulated feature volume.
        channels: widths per scale, finest first (the last is the bottleneck).
        encoder_blocks: residual blocks per encoder scale (``len(channels)`` values).
        decoder_blocks: residual blocks per decoded scale, coarse to fine
            (``len(channels) - 1`` values).
        norm: ``"bn"`` (BatchNorm3d; converted to SyncBatchNorm under DDP by
            the trainer), ``"gn"`` or ``"none"``.
        align: ``"grid"`` (default, see module docstring) or ``"half_pixel"``.
    """

    def __init__(
        self,
        in_channels: int,
        channels: Sequence[int] = (32, 64, 128, 256),
        encoder_blocks: Sequence[int] = (1, 2, 3, 4),
        decoder_blocks: Sequence[int] = (3, 2, 1),
        norm: str = "bn",
        align: str = "grid",
    ) -> None:
        super().__init__()
        channels = [int(c) for c in channels]
        encoder_blocks = [int(b) for b in encoder_blocks]
        decoder_blocks = [int(b) for b in decoder_blocks]
        n = len(channels)
        if n < 2:
            raise ValueError(f"encoder_decoder needs at least 2 scales, got channels={channels}")
        if len(encoder_blocks) != n:
            raise ValueError(f"encoder_blocks needs {n} values (one per scale of channels={channels}), got {encoder_blocks}")
        if len(decoder_blocks) != n - 1:
            raise ValueError(f"decoder_blocks needs {n - 1} values (coarse to fine, no bottleneck), got {decoder_blocks}")
        if norm not in _NORMS:
            raise ValueError(f"unknown norm {norm!r}; expected one of {_NORMS}")
        if align not in ("grid", "half_pixel"):
            raise ValueError(f"align must be 'grid' or 'half_pixel', got {align!r}")

        self.in_channels = int(in_channels)
        self.channels = channels
        self.input_multiple = 2 ** (n - 1)  # grid dims must be divisible by this
        self.out_channels: List[int] = [channels[s] for s in range(n - 2, -1, -1)]
        self.scales: List[int] = [2 ** s for s in range(n - 2, -1, -1)]

        self.stem = _conv_norm_relu(self.in_channels, channels[0], 3, 1, norm)
        self.down = nn.ModuleList([_conv_norm_relu(channels[s - 1], channels[s], 3, 2, norm) for s in range(1, n)])
        self.encoder = nn.ModuleList(
            [nn.Sequential(*[ResBlock3d(channels[s], norm) for _ in range(encoder_blocks[s])]) for s in range(n)]
        )
        # decoder modules, coarse to fine: index i decodes scale s = n - 2 - i
        self.up = nn.ModuleList([_Up(channels[s + 1], channels[s], norm, align) for s in range(n - 2, -1, -1)])
        self.decoder = nn.ModuleList(
            [
                nn.Sequential(*[ResBlock3d(channels[s], norm) for _ in range(decoder_blocks[i])])
                for i, s in enumerate(range(n - 2, -1, -1))
            ]
        )

    def forward(self, volume: torch.Tensor) -> List[torch.Tensor]:
        """``(B, in_channels, X, Y, Z)`` -> decoded volumes coarse to fine (see class docstring)."""
        if volume.dim() != 5 or volume.shape[1] != self.in_channels:
            raise ValueError(
                f"expected a volume (B, {self.in_channels}, X, Y, Z), got {tuple(volume.shape)}"
            )
        x = self.encoder[0](self.stem(volume))
        skips = [x]
        for s in range(1, len(self.channels)):
            x = self.encoder[s](self.down[s - 1](x))
            skips.append(x)
        x = skips.pop()  # bottleneck, no output
        outputs: List[torch.Tensor] = []
        for up, blocks in zip(self.up, self.decoder):
            skip = skips.pop()
            x = blocks(up(x, skip.shape[-3:]) + skip)
            outputs.append(x)
        return outputs
