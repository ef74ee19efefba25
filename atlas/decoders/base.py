"""Decoder contract and registry.

A decoder is the 3D CNN that refines the accumulated feature volume::

    forward(volume: (B, in_channels, X, Y, Z)) -> list of B-batched feature volumes, coarse to fine

``X, Y, Z`` are divisible by ``2 ** (num_scales_down)`` (8 for the paper).
The decoder declares:

* ``out_channels``: list of ints, channels of each returned volume (coarse to fine),
* ``scales``: list of ints, the voxel-size factor of each returned volume relative
  to the input grid (``[4, 2, 1]`` for the paper: 16, 8 and 4 cm for a 4 cm grid).
* ``input_multiple``: int, the input grid dims must be divisible by it (8 for
  the paper; default 1).

Built as ``DECODERS.build(cfg, in_channels=...)``.

Optional capabilities, declared on :class:`Decoder` with their defaults:

* ``iter_tiles(volume, tile_size)`` and ``supports_tiling`` (True when the
  class defines ``iter_tiles``, False otherwise; a class may set it to turn
  tiling off): ``iter_tiles`` yields
  ``(region, decoded)`` pairs in eval mode, ``region`` a tuple of three
  slices of the finest grid and ``decoded`` the coarse-to-fine volumes of
  that region (each scale's part ``slice(start // s, ceil(stop / s))``), and
  reconstruction then runs decoder and heads tile by tile
  (:meth:`Decoder.decode_heads_tiled`; memory bounded by the tile, same
  outputs as ``forward``). Without it, inference runs ``forward`` on the
  whole grid.
* ``fused_for_inference(dtype=None)`` (default: the decoder itself): a
  copy for inference only, e.g. with batchnorm folded into the convs, in
  ``dtype`` when given (the autocast dtype).
"""

from __future__ import annotations

from typing import Any, Dict, Iterable, Iterator, List, Optional, Sequence, Tuple

import torch
from torch import nn

from atlas.geometry.grid import context_scale_of
from atlas.runtime.registry import Registry


class Decoder(nn.Module):
    """Base class of decoders: the contract above, with the defaults of the optional capabilities."""

    #: members every decoder has (checked when it is built)
    required = ("forward", "out_channels", "scales")
    #: optional capabilities with defaults (set on a class that does not inherit when it is built)
    optional = ("input_multiple", "supports_tiling", "iter_tiles", "fused_for_inference", "decode_heads_tiled")

    out_channels: List[int]
    scales: List[int]
    #: the input grid dims must be divisible by this
    input_multiple: int = 1

    @property
    def supports_tiling(self) -> bool:
        """Whether :meth:`iter_tiles` is implemented: True when the class defines it (a class may set it)."""
        return type(self).iter_tiles is not Decoder.iter_tiles

    def iter_tiles(self, volume: torch.Tensor, tile_size: Sequence[int] = (64, 64, 128)
                   ) -> Iterator[Tuple[Tuple[slice, slice, slice], List[torch.Tensor]]]:
        raise NotImplementedError(f"{type(self).__name__} does not decode tile by tile (supports_tiling is False)")

    def fused_for_inference(self, dtype: Optional[torch.dtype] = None, **kwargs: Any) -> nn.Module:
        """An inference copy of the decoder (default: the decoder itself, unchanged)."""
        return self

    def decode_heads_tiled(self, heads: Iterable[nn.Module], volume: torch.Tensor, context: Dict[str, Any],
                           tile_size: Sequence[int] = (64, 64, 128)) -> Dict[str, torch.Tensor]:
        """This decoder and ``heads`` over ``volume`` tile by tile (inference); the heads' outputs, whole.

        See :func:`decode_heads_tiled`.
        """
        return decode_heads_tiled(self, heads, volume, context, tile_size)


def heads_are_pointwise(heads: Iterable[nn.Module]) -> bool:
    """Whether every head can run tile by tile (each declares ``pointwise = True``, see :class:`atlas.heads.Head`)."""
    return all(bool(h.pointwise) for h in heads)


def decode_heads_tiled(decoder: nn.Module, heads: Iterable[nn.Module], volume: torch.Tensor,
                       context: Dict[str, Any], tile_size: Sequence[int] = (64, 64, 128)) -> Dict[str, torch.Tensor]:
    """Decoder + heads over ``volume`` tile by tile (inference); returns the heads' outputs assembled whole.

    ``decoder`` supports tiling (:meth:`Decoder.iter_tiles`). ``context`` is
    the heads' context for the whole grid (``grids``, ``pyramids``, ``voxel_size_m``,
    ``weight`` and ``observed`` (B, 1, X, Y, Z) or None, ``prior`` (B, 2, X, Y, Z)
    or None); each tile's heads see a copy with ``weight``, ``observed`` and ``prior`` cropped to the tile and their
    own ``c2f_mask``, which is assembled into ``context["c2f_mask"]``. Each
    output ``<name>_<cm>`` is matched to its scale by the context's grids
    (:func:`atlas.geometry.grid.context_scale_of`).
    Needs pointwise heads (:func:`heads_are_pointwise`); the result equals
    running the heads on the decoder's ``forward`` up to float rounding.
    """
    heads = list(heads)
    if not heads_are_pointwise(heads):
        raise ValueError("decode_heads_tiled needs pointwise heads (set `pointwise = True` on a head that is)")
    scales = list(decoder.scales)
    outputs: Dict[str, torch.Tensor] = {}
    masks: Dict[str, torch.Tensor] = context.setdefault("c2f_mask", {})
    dims = volume.shape[-3:]
    cropped = {k: context.get(k) for k in ("weight", "observed", "prior")}

    def put(store: Dict[str, torch.Tensor], key: str, value: torch.Tensor, region) -> None:
        try:
            s = context_scale_of(context, key, scales)
        except (KeyError, ValueError) as err:
            raise KeyError(f"head output {key!r} does not name a decoded scale: {err}") from None
        crop = tuple(slice(r.start // s, -(-r.stop // s)) for r in region)
        if key not in store:
            store[key] = value.new_empty(value.shape[:-3] + tuple(-(-int(d) // s) for d in dims))
        store[key][(Ellipsis,) + crop] = value

    for region, decoded in decoder.iter_tiles(volume, tile_size):
        decoded = [d if d.dtype == volume.dtype else d.to(volume.dtype) for d in decoded]  # a bf16 decoder, fp32 heads
        ctx = dict(context)
        ctx["c2f_mask"] = {}
        for k, v in cropped.items():
            if v is not None:
                ctx[k] = v[(Ellipsis,) + region]
        for head in heads:
            for key, value in head(decoded, ctx).items():
                put(outputs, key, value, region)
        for key, value in ctx["c2f_mask"].items():
            put(masks, key, value, region)
    return outputs


DECODERS = Registry("decoders", base=Decoder)
