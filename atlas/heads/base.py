"""Head contract and registry.

A head owns one kind of output: its module, its loss and how its outputs are
saved. Heads are built as ``HEADS.build(cfg, in_channels=decoder.out_channels,
scales=decoder.scales)``; ``cfg`` comes from ``conf/heads/<name>.yaml``.

Shapes: ``B`` scenes per batch; decoded volumes are coarse to fine, volume
``i`` has shape ``(B, in_channels[i], X_i, Y_i, Z_i)`` on the grid
``context["grids"][b].downsample(scales[i])`` (its voxel size is
``context["voxel_size_m"] * scales[i]``).

Methods:

* ``forward(decoded, context) -> dict[str, Tensor]``: outputs named per scale
  with :func:`atlas.geometry.grid.scale_key` (e.g. ``"tsdf_04"``), each
  ``(B, C, X_i, Y_i, Z_i)``. Heads run in increasing ``order``; a head may
  read and add entries of ``context`` (the TSDF head publishes
  ``context["c2f_mask"][key]``: bool ``(B, 1, X_i, Y_i, Z_i)``, True where the
  voxel was *not* clamped by a coarser scale, so other heads can restrict
  their loss to the same voxels).
* ``loss(outputs, targets, context) -> dict[str, Tensor]``: weighted scalar
  losses, named ``"<head>/<what>"``; the model sums all of them.
  ``targets`` holds the ground truth volumes with the same keys as the outputs
  (``tsdf_04``: float ``(B, 1, X, Y, Z)``, ``labels_04``: long ``(B, X, Y, Z)``).
* ``volumes_to_save(outputs) -> dict[str, Tensor]``: finest-scale volumes for
  the reconstruction's ``.npz`` (batch dimension kept).
* ``vertex_attributes(outputs, vertices_m, grid, index) -> dict[str, np.ndarray]``:
  per-vertex attributes of the mesh of scene ``index`` (``vertices_m`` (V, 3)
  world metres); the key ``"colors"`` (V, 3) uint8 colours the mesh.
"""

from __future__ import annotations

from typing import Any, Dict, List, Sequence

import numpy as np
import torch
from torch import nn

from ..registry import Registry

HEADS = Registry("heads")


class Head(nn.Module):
    """Base class with no-op defaults for the optional parts of the contract."""

    #: heads run in increasing order; the TSDF head is 0
    order: int = 100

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
