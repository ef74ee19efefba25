"""Head contract and registry.

A head owns one kind of output: its module, its loss and how its outputs are
saved. Heads are built as ``HEADS.build(cfg, in_channels=decoder.out_channels,
scales=decoder.scales)``; ``cfg`` comes from ``conf/heads/<name>.yaml``.

Shapes: ``B`` scenes per batch; decoded volumes are coarse to fine, volume
``i`` has shape ``(B, in_channels[i], X_i, Y_i, Z_i)`` on the grid
``context["pyramids"][b].grid(scales[i])`` (=
``context["grids"][b].downsample(scales[i])``; its voxel size is
``context["voxel_size_m"] * scales[i]``). The grids carry the scale.

Methods:

* ``forward(decoded, context) -> dict[str, Tensor]``: outputs named per scale
  with :func:`atlas.geometry.grid.scale_key` (e.g. ``"tsdf_04"``;
  ``context["pyramids"][0].key(name, s)`` or
  :func:`atlas.geometry.grid.context_keys`), each
  ``(B, C, X_i, Y_i, Z_i)``. Heads run in increasing ``order``; a head may
  read and add entries of ``context`` (the TSDF head publishes
  ``context["c2f_mask"][key]``: bool ``(B, 1, X_i, Y_i, Z_i)``, True where the
  voxel was *not* clamped by a coarser scale, so other heads can restrict
  their loss to the same voxels).

  The model's context: ``grids`` (list of B :class:`~atlas.geometry.grid.VoxelGrid`,
  the finest grid of each scene), ``pyramids`` (list of B
  :class:`~atlas.geometry.grid.GridPyramid`: each scene's grid of every
  decoded scale, ``.grid(s)``, ``.key(name, s)``, ``.scale_of(key)``),
  ``voxel_size_m`` (float, finest; derived from the grids and checked
  against the model's, kept for heads that read it),
  ``weight`` (float ``(B, 1, X, Y, Z)`` on the finest grid: how many frames
  saw each voxel, or None), ``observed`` (bool ``(B, 1, X, Y, Z)`` on the
  finest grid: ``weight > 0``, the voxels some frame saw; all True when no
  weight is known), ``prior`` (float ``(B, 2, X, Y, Z)`` on the finest grid:
  the accumulator's TSDF prior and its confidence, or None; a head that reads
  it declares ``uses_prior = True``) and ``c2f_mask`` (above). At a coarser scale ``s``, a
  voxel ``k`` covers the finest voxels ``s * k .. s * k + s - 1`` (e.g.
  ``F.max_pool3d(observed.float(), s, s, ceil_mode=True) > 0``: seen at all).
* ``loss(outputs, targets, context) -> dict[str, Tensor]``: weighted scalar
  losses (0-d tensors, or one element), named ``"<head>/<what>"``; the model
  sums all of them. Anything else (a Python float, an unreduced tensor) is an
  error naming the head and the key.
  ``targets`` holds the ground truth volumes with the same keys as the outputs
  (``tsdf_04``: float ``(B, 1, X, Y, Z)``, ``labels_04``: long ``(B, X, Y, Z)``).
* ``volumes_to_save(outputs) -> dict[str, Tensor]``: finest-scale volumes for
  the reconstruction's ``.npz`` (batch dimension kept).
* ``vertex_attributes(outputs, vertices_m, grid, index) -> dict[str, np.ndarray]``:
  per-vertex attributes of the mesh of scene ``index`` (``vertices_m`` (V, 3)
  world metres); the key ``"colors"`` (V, 3) uint8 colours the mesh.

Declared attributes, with their defaults on :class:`Head`:

* ``order`` (int, 100): heads run in increasing order; the TSDF head is 0.
* ``pointwise`` (bool, False): True when the head maps each voxel of a
  decoded volume on its own (1x1x1 convs; coarse-to-fine reads of the coarser
  voxel ``j // factor``), so reconstruction may run it tile by tile on large
  grids. A head that is not pointwise makes inference decode the whole grid
  at once (correct, more memory).
* ``out_channels`` (int, 1): channels per voxel of its finest output; used to
  estimate the memory a reconstruction needs.

Plugins inherit from :class:`Head`; a class that does not is still built when
it is a ``torch.nn.Module`` with ``forward``, and gets these defaults.
"""

from __future__ import annotations

from typing import Any, Dict, List, Optional, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from atlas.runtime.registry import Registry



def pointwise_conv3d(conv: nn.Conv3d, x: torch.Tensor, extra: Optional[torch.Tensor] = None) -> torch.Tensor:
    """``conv(cat([x, extra], dim=1))`` for a 1x1x1 ``conv``, computed as one matrix product over the voxels.

    ``x (B, C, X, Y, Z)`` (and ``extra (B, E, X, Y, Z)``, cast to ``x``'s dtype, as a concatenation
    would) -> ``(B, conv.out_channels, X, Y, Z)``. A 1x1x1 convolution is a linear map of each voxel's
    channels, so this is ``F.linear`` on the channels-last view ``(B, X, Y, Z, C)``: the same products
    and the same dtypes (bf16 under autocast, like the convolution), summed in the matrix product's
    order. oneDNN runs a convolution with a handful of output channels over a large volume far
    slower than the matrix product (the CPU recipe's heads and loss: 0.025 against 0.009 s per step,
    ``benchmarks/train_step_parts.py``; ``tests/heads/test_pointwise.py`` compares the two). The output
    has channels-last strides.
    """
    if tuple(conv.kernel_size) != (1, 1, 1) or tuple(conv.stride) != (1, 1, 1) or conv.groups != 1:
        raise ValueError(f"pointwise_conv3d needs a 1x1x1 convolution with stride 1 and one group, got {conv}")
    xs = x.movedim(1, -1)
    if extra is not None:
        xs = torch.cat([xs, extra.to(x.dtype).movedim(1, -1)], dim=-1)
    if xs.shape[-1] != conv.in_channels:
        raise ValueError(f"pointwise_conv3d: {xs.shape[-1]} input channels for a convolution of {conv.in_channels}")
    y = F.linear(xs, conv.weight.flatten(1), conv.bias)
    return y.movedim(-1, 1)


class Head(nn.Module):
    """Base class with no-op defaults for the optional parts of the contract."""

    #: members every head has (checked when it is built)
    required = ("forward",)
    #: optional capabilities with defaults (set on a class that does not inherit when it is built)
    optional = ("order", "pointwise", "out_channels", "uses_prior", "loss", "volumes_to_save", "vertex_attributes")

    #: heads run in increasing order; the TSDF head is 0
    order: int = 100
    #: True when the head acts voxel by voxel (it may then run tile by tile at inference)
    pointwise: bool = False
    #: channels per voxel of the finest output (for memory estimates)
    out_channels: int = 1
    #: True when the head reads ``context["prior"]`` (the model then checks that its accumulator gives one)
    uses_prior: bool = False

    def __init__(self, in_channels: Sequence[int], scales: Sequence[int]) -> None:
        super().__init__()
        self.in_channels = list(in_channels)
        self.scales = list(scales)

    def forward(self, decoded: List[torch.Tensor], context: Dict[str, Any]) -> Dict[str, torch.Tensor]:
        raise NotImplementedError

    def loss(self, outputs: Dict[str, torch.Tensor], targets: Dict[str, torch.Tensor], context: Dict[str, Any]) -> Dict[str, torch.Tensor]:
        return {}

    def volumes_to_save(self, outputs: Dict[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
        return {}

    def vertex_attributes(self, outputs: Dict[str, torch.Tensor], vertices_m: np.ndarray, grid, index: int) -> Dict[str, np.ndarray]:
        return {}


HEADS = Registry("heads", base=Head)
