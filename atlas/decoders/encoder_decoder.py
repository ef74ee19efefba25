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
the skip's size. The 1x1x1 conv is applied *before*
the (linear, weights summing to one) interpolation, which gives exactly the
same result as after it, at an eighth of the cost.
"""

from __future__ import annotations

import copy
from typing import Iterator, List, Optional, Sequence, Tuple

import torch
import torch.nn.functional as F
from torch import nn

from atlas.decoders.base import DECODERS, Decoder, decode_heads_tiled, heads_are_pointwise  # noqa: F401  (re-exported)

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


class Conv3d(nn.Conv3d):
    """``nn.Conv3d`` that runs in float32 under CPU autocast when the input is at most 2 voxels deep on an axis.

    oneDNN's bf16 weight gradient of a 3x3x3 convolution over an input 2 voxels deep (first spatial
    axis) with 32 or more input channels, on more than one thread, comes out wrong on some CPUs
    (seen with PyTorch 2.14 on AMD EPYC: values differing from run to run by up to 1e34, then NaN;
    ``tests/decoders/test_decoder.py`` checks the fix). Such volumes are a few voxels (the
    bottleneck of a small grid), so float32 there costs nothing; the recipe's volumes are never that
    thin and are unchanged. Same parameters and state dict as ``nn.Conv3d``.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.device.type == "cpu" and min(x.shape[2:]) <= 2 and torch.is_autocast_enabled("cpu"):
            with torch.autocast("cpu", enabled=False):
                return self._conv_forward(x.float(), self.weight, self.bias)
        return super().forward(x)


def _conv_norm_relu(cin: int, cout: int, kernel: int, stride: int, norm: str) -> nn.Sequential:
    return nn.Sequential(
        Conv3d(cin, cout, kernel, stride=stride, padding=kernel // 2, bias=norm == "none"),
        _norm3d(norm, cout),
        nn.ReLU(inplace=True),
    )


class ResBlock3d(nn.Module):
    """3x3x3 conv-norm-ReLU-3x3x3 conv-norm + identity, ReLU; ``(B, C, X, Y, Z) -> same``."""

    def __init__(self, channels: int, norm: str = "bn") -> None:
        super().__init__()
        bias = norm == "none"
        self.conv1 = Conv3d(channels, channels, 3, padding=1, bias=bias)
        self.norm1 = _norm3d(norm, channels)
        self.conv2 = Conv3d(channels, channels, 3, padding=1, bias=bias)
        self.norm2 = _norm3d(norm, channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.norm1(self.conv1(x)), inplace=True)
        y = self.norm2(self.conv2(y))
        if torch.is_grad_enabled():
            return F.relu(y + x, inplace=True)
        return F.relu(y.add_(x), inplace=True)  # inference: no extra full-size temporary


def upsample2_grid_aligned(x: torch.Tensor) -> torch.Tensor:
    """x2 trilinear upsampling with fine voxel ``j`` at coarse coordinate ``j / 2``.

    ``(B, C, X, Y, Z) -> (B, C, 2X, 2Y, 2Z)``: even fine voxels copy their
    coarse voxel, odd ones average it with the next one (the last coarse voxel
    is replicated past the end).
    """
    size = [2 * d - 1 for d in x.shape[-3:]]
    y = F.interpolate(x, size=size, mode="trilinear", align_corners=True)
    # the padding copies values, so it keeps their dtype: under autocast the replication pad is on the float32
    # list, and a widened bf16 input made the decoder's norms, ReLUs and skip sums run in float32 at every scale
    with torch.autocast(y.device.type, enabled=False):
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

    def __init__(self, cin: int, cout: int, norm: str) -> None:
        super().__init__()
        self.conv = Conv3d(cin, cout, 1, bias=norm == "none")
        self.norm = _norm3d(norm, cout)

    def forward(self, x: torch.Tensor, size: Sequence[int]) -> torch.Tensor:
        x = match_size(upsample2_grid_aligned(self.conv(x)), size)
        return F.relu(self.norm(x), inplace=True)


@DECODERS.register("encoder_decoder")
class EncoderDecoder3d(Decoder):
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
        channels_last: keep the conv weights and activations channels-last (``channels_last_3d``); the same
            results as the default layout up to rounding, faster in training on CPUs (oneDNN's bf16 convs,
            ``benchmarks/train_step_parts.py``) and for tensor-core convs on GPUs.
    """

    def __init__(
        self,
        in_channels: int,
        channels: Sequence[int] = (32, 64, 128, 256),
        encoder_blocks: Sequence[int] = (1, 2, 3, 4),
        decoder_blocks: Sequence[int] = (3, 2, 1),
        norm: str = "bn",
        channels_last: bool = False,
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

        self.in_channels = int(in_channels)
        self.norm_kind = norm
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
        self.up = nn.ModuleList([_Up(channels[s + 1], channels[s], norm) for s in range(n - 2, -1, -1)])
        self.decoder = nn.ModuleList(
            [
                nn.Sequential(*[ResBlock3d(channels[s], norm) for _ in range(decoder_blocks[i])])
                for i, s in enumerate(range(n - 2, -1, -1))
            ]
        )
        self.channels_last = bool(channels_last)  # inputs are converted on entry (_fine_encoder)
        self.compute_dtype: Optional[torch.dtype] = None  # the weights' dtype in a fused_for_inference copy
        if self.channels_last:
            self.to(memory_format=torch.channels_last_3d)

    def _check(self, volume: torch.Tensor) -> None:
        if volume.dim() != 5 or volume.shape[1] != self.in_channels:
            raise ValueError(
                f"expected a volume (B, {self.in_channels}, X, Y, Z), got {tuple(volume.shape)}"
            )

    def _fine_encoder(self, x: torch.Tensor) -> torch.Tensor:
        """Stem + finest encoder stage (the finest skip)."""
        dtype = self.compute_dtype
        if dtype is not None or self.channels_last:
            fmt = torch.channels_last_3d if self.channels_last else torch.contiguous_format
            x = x.to(dtype=dtype or x.dtype, memory_format=fmt)
        return self.encoder[0](self.stem(x))

    def fused_for_inference(self, dtype: Optional[torch.dtype] = None, channels_last: bool = True) -> "EncoderDecoder3d":
        """A copy for inference: batchnorm folded into the convs, weights in ``dtype``, channels-last layout.

        Eval-mode batchnorm is a per-channel affine map, so it folds into the
        conv before it (``w' = w g / sqrt(v + eps)``, ``b' = (b - m) g /
        sqrt(v + eps) + beta``). In the up-sampling step the norm follows the
        (linear, weights summing to one) interpolation and a crop, which it
        commutes with. ``dtype=torch.bfloat16`` runs the convs natively in
        bf16 (several times faster than fp32 on CPUs with AMX / AVX512-BF16,
        and no per-call casts as under autocast); inputs are converted on
        entry, outputs are in ``dtype``. Same results as the eval-mode
        original up to the rounding of ``dtype``; GroupNorm is kept as it is.
        """
        from torch.nn.utils.fusion import fuse_conv_bn_eval

        dec = copy.deepcopy(self).eval()

        def fold(parent: nn.Module, conv_name: str, norm_name: str) -> None:
            conv, norm = getattr(parent, conv_name), getattr(parent, norm_name)
            if isinstance(norm, nn.BatchNorm3d):
                setattr(parent, conv_name, fuse_conv_bn_eval(conv, norm))
                setattr(parent, norm_name, nn.Identity())

        for m in list(dec.modules()):
            if isinstance(m, ResBlock3d):
                fold(m, "conv1", "norm1")
                fold(m, "conv2", "norm2")
            elif isinstance(m, _Up):
                fold(m, "conv", "norm")
            elif (isinstance(m, nn.Sequential) and len(m) == 3 and isinstance(m[0], nn.Conv3d)
                  and isinstance(m[1], nn.BatchNorm3d)):
                m[0] = fuse_conv_bn_eval(m[0], m[1])
                m[1] = nn.Identity()
        if dtype is not None:
            dec = dec.to(dtype)
        if channels_last:
            dec = dec.to(memory_format=torch.channels_last_3d)
        dec.compute_dtype = dtype
        dec.channels_last = bool(channels_last)
        return dec

    def _coarse(self, x1: torch.Tensor) -> Tuple[List[torch.Tensor], torch.Tensor]:
        """Everything between the finest scale's down-sampling and its up-sampling.

        ``x1`` = ``down[0]`` of the finest skip. Returns the decoded volumes of
        the coarser scales (coarse to fine, without the finest) and the tensor
        the last up-sampling reads.
        """
        x = self.encoder[1](x1)
        skips = [x]
        for s in range(2, len(self.channels)):
            x = self.encoder[s](self.down[s - 1](x))
            skips.append(x)
        x = skips.pop()
        outputs: List[torch.Tensor] = []
        for up, blocks in zip(self.up[:-1], self.decoder[:-1]):
            skip = skips.pop()
            x = blocks(up(x, skip.shape[-3:]) + skip)
            outputs.append(x)
        return outputs, x

    def _fine_decoder(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        return self.decoder[-1](self.up[-1](x, skip.shape[-3:]) + skip)

    def forward(self, volume: torch.Tensor) -> List[torch.Tensor]:
        """``(B, in_channels, X, Y, Z)`` -> decoded volumes coarse to fine (see class docstring)."""
        self._check(volume)
        skip0 = self._fine_encoder(volume)
        outputs, x = self._coarse(self.down[0](skip0))
        outputs.append(self._fine_decoder(x, skip0))
        return outputs

    # -- memory-bounded inference ------------------------------------------
    @property
    def tile_halos(self) -> Tuple[int, int]:
        """Finest-scale halos (voxels) of the two tiled passes, see :meth:`iter_tiles`.

        Every 3x3x3 conv reads one voxel around; a residual block has two.
        Encoder pass: stem + finest encoder blocks + the stride-2 conv.
        Decoder pass: the finest decoder blocks + the recomputed finest skip
        (stem + encoder blocks). Rounded up to even so that tiles stay aligned
        with the stride-2 grid.
        """
        enc = 1 + 2 * len(self.encoder[0])
        dec = 2 * len(self.decoder[-1]) + enc
        return enc + 1 + (enc + 1) % 2, dec + dec % 2

    @property
    def supports_tiling(self) -> bool:
        """Tiles give the whole volume's result only where the norm is per voxel in eval mode (``bn``, ``none``):
        GroupNorm normalises by the statistics of what it sees, so a tile would be normalised by its own."""
        return self.norm_kind != "gn"

    def iter_tiles(self, volume: torch.Tensor, tile_size: Sequence[int] = (64, 64, 128)
                   ) -> Iterator[Tuple[Tuple[slice, slice, slice], List[torch.Tensor]]]:
        """Decode ``volume`` without any full-grid finest-scale activation; yields one tile at a time.

        Inference only (eval mode: batchnorm uses its running statistics, so
        every layer but the convs is pointwise). Three passes:

        1. finest encoder in overlapping tiles (halo ``tile_halos[0]``): only
           its stride-2 output (1/8 of the voxels) is kept;
        2. the coarser scales dense, as in :meth:`forward`;
        3. the finest decoder in tiles, recomputing the finest skip (halo
           ``tile_halos[1]``).

        A halo covers the receptive field of the tiled layers, and tiles
        clipped at the grid boundary see the same zero padding as the dense
        pass, so the result equals :meth:`forward` up to float rounding.

        Yields ``(region, decoded)``: ``region`` = slices of the finest grid
        (``X, Y, Z`` axes) of this tile, ``decoded`` = the decoded volumes
        coarse to fine restricted to it (scale ``s`` covers voxels
        ``region.start // s .. ceil(region.stop / s)``; tile starts are
        multiples of ``input_multiple``). Peak memory is the input volume,
        the 1/8-size scales and one tile's activations.
        """
        coarse, x = self._tiled_coarse(volume, tile_size)
        scales = self.scales[:-1]
        for region, y in self._iter_fine_tiles(volume, x, tile_size):
            decoded = [c[(Ellipsis,) + tuple(slice(r.start // s, -(-r.stop // s)) for r in region)]
                       for c, s in zip(coarse, scales)]
            yield region, decoded + [y]

    def forward_tiled(self, volume: torch.Tensor, tile_size: Sequence[int] = (64, 64, 128)) -> List[torch.Tensor]:
        """The result of :meth:`forward` (eval mode) computed as :meth:`iter_tiles` does.

        The finest output is assembled whole (for tests, and for callers that
        need it); :meth:`atlas.model.module.AtlasModel.decode_tiled` applies the
        heads tile by tile instead.
        """
        coarse, x = self._tiled_coarse(volume, tile_size)
        fine: Optional[torch.Tensor] = None
        for region, y in self._iter_fine_tiles(volume, x, tile_size):
            if fine is None:
                fine = y.new_empty(y.shape[:2] + tuple(volume.shape[-3:]))
            fine[(Ellipsis,) + region] = y
        assert fine is not None
        return coarse + [fine]

    def _tiled_coarse(self, volume: torch.Tensor, tile_size: Sequence[int]) -> Tuple[List[torch.Tensor], torch.Tensor]:
        """Passes 1 and 2 of :meth:`iter_tiles`: the coarser decoded volumes and the last up-sampling's input."""
        self._check(volume)
        if self.training:
            raise RuntimeError("tiled decoding is for inference: call .eval() first (batchnorm must use running statistics)")
        dims = tuple(int(d) for d in volume.shape[-3:])
        h_enc = self.tile_halos[0]
        x1: Optional[torch.Tensor] = None
        for t0, t1 in _tiles(dims, tile_size, self.input_multiple):
            lo = [max(0, a - h_enc) for a in t0]
            hi = [min(d, b + h_enc) for d, b in zip(dims, t1)]
            y = self.down[0](self._fine_encoder(volume[..., lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]))
            c0 = [a // 2 for a in t0]
            c1 = [(b + 1) // 2 for b in t1]
            off = [c - a // 2 for c, a in zip(c0, lo)]
            y = y[..., off[0]:off[0] + c1[0] - c0[0], off[1]:off[1] + c1[1] - c0[1], off[2]:off[2] + c1[2] - c0[2]]
            if x1 is None:
                fmt = torch.channels_last_3d if self.channels_last else torch.contiguous_format
                x1 = torch.empty(y.shape[:2] + tuple((d + 1) // 2 for d in dims), dtype=y.dtype, device=y.device,
                                 memory_format=fmt)
            x1[..., c0[0]:c1[0], c0[1]:c1[1], c0[2]:c1[2]] = y
            del y
        assert x1 is not None
        return self._coarse(x1)

    def _iter_fine_tiles(self, volume: torch.Tensor, x: torch.Tensor, tile_size: Sequence[int]
                         ) -> Iterator[Tuple[Tuple[slice, slice, slice], torch.Tensor]]:
        """Pass 3 of :meth:`iter_tiles`: ``(region, finest decoded tile)``."""
        dims = tuple(int(d) for d in volume.shape[-3:])
        h_dec = self.tile_halos[1]
        cd = x.shape[-3:]
        for t0, t1 in _tiles(dims, tile_size, self.input_multiple):
            lo = [max(0, a - h_dec) for a in t0]
            hi = [min(d, b + h_dec) for d, b in zip(dims, t1)]
            skip = self._fine_encoder(volume[..., lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]])
            c0 = [a // 2 for a in lo]  # lo is even: fine lo + 2 m reads coarse c0 + m
            c1 = [min(c, (b + 1) // 2 + 1) for c, b in zip(cd, hi)]
            y = self._fine_decoder(x[..., c0[0]:c1[0], c0[1]:c1[1], c0[2]:c1[2]], skip)
            del skip
            off = [a - b for a, b in zip(t0, lo)]
            y = y[..., off[0]:off[0] + t1[0] - t0[0], off[1]:off[1] + t1[1] - t0[1], off[2]:off[2] + t1[2] - t0[2]]
            yield tuple(slice(a, b) for a, b in zip(t0, t1)), y  # type: ignore[misc]


def _tiles(dims: Sequence[int], tile_size: Sequence[int], multiple: int) -> List[Tuple[List[int], List[int]]]:
    """``(start, stop)`` index triples of tiles covering ``dims``; starts are multiples of ``multiple``.

    ``tile_size`` (one int or three) is rounded up to a multiple of ``multiple``.
    """
    if isinstance(tile_size, int):
        tile_size = (tile_size,) * 3
    if len(tile_size) != 3 or any(int(t) < 1 for t in tile_size):
        raise ValueError(f"tile_size must be one or three positive ints, got {tile_size}")
    size = [-(-int(t) // multiple) * multiple for t in tile_size]
    axes = [[(a, min(d, a + t)) for a in range(0, d, t)] for d, t in zip(dims, size)]
    return [([a[0], b[0], c[0]], [a[1], b[1], c[1]]) for a in axes[0] for b in axes[1] for c in axes[2]]


