"""The ``normals`` head: per-voxel unit surface normals at every decoded scale.

Outputs ``normals_XX`` of shape ``(B, 3, X, Y, Z)``: unit vectors in world
axes (x, y, z), pointing from the surface into free space (towards the
cameras). The target is ``-grad(tsdf*) / |grad(tsdf*)|`` of the ground-truth
TSDF (negative in front of surfaces, positive behind, so its gradient points
into the objects), by central differences, on voxels where the voxel and its
six neighbours are inside the truncation band (``|tsdf*| < 1``). The loss is
``loss_weight * mean(1 - cos(n, n*))`` over those voxels (restricted to the
TSDF head's coarse-to-fine mask when it publishes one).

Saved: the finest scale as ``normals`` (3, X, Y, Z) in the reconstruction's
``.npz``, and per mesh vertex ``normal_x``, ``normal_y``, ``normal_z`` (the
nearest voxel's normal) as PLY vertex properties.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from atlas.geometry.grid import scale_key
from atlas.heads import HEADS, Head


def tsdf_normals(tsdf: Tensor) -> tuple[Tensor, Tensor]:
    """Target normals ``(B, 3, X, Y, Z)`` and validity ``(B, 1, X, Y, Z)`` bool of a ``(B, 1, X, Y, Z)`` TSDF.

    Central differences along x, y, z (voxel units; the scale cancels in the
    normalisation); valid where the voxel and its 6 neighbours have ``|t| < 1``
    and the gradient is not ~0. Border voxels are never valid.
    """
    t = tsdf.float()
    band = t.abs() < 1
    grads, ok = [], band.clone()
    for axis in (2, 3, 4):
        fwd = torch.roll(t, -1, axis)
        bwd = torch.roll(t, 1, axis)
        grads.append((fwd - bwd) * 0.5)
        ok &= torch.roll(band, -1, axis) & torch.roll(band, 1, axis)
        border = torch.zeros_like(ok)
        idx = [slice(None)] * 5
        idx[axis] = 0
        border[tuple(idx)] = True
        idx[axis] = -1
        border[tuple(idx)] = True
        ok &= ~border
    g = -torch.cat(grads, dim=1)
    norm = g.norm(dim=1, keepdim=True)
    ok &= norm > 1e-3
    return g / norm.clamp(min=1e-6), ok


@HEADS.register("normals")
class NormalsHead(Head):
    """Unit normals per scale from a 1x1x1 conv on each decoded volume."""

    order = 60  # after the TSDF head (0), so its coarse-to-fine masks exist

    def __init__(self, in_channels, scales, loss_weight: float = 0.1, color_mesh: bool = False) -> None:
        super().__init__(in_channels, scales)
        self.loss_weight = float(loss_weight)
        self.color_mesh = bool(color_mesh)
        self.convs = nn.ModuleList(nn.Conv3d(c, 3, 1) for c in self.in_channels)

    def _key(self, context: dict[str, Any], scale: int) -> str:
        return scale_key("normals", context["voxel_size_m"] * scale)

    def forward(self, decoded: list[Tensor], context: dict[str, Any]) -> dict[str, Tensor]:
        out = {}
        for conv, x, s in zip(self.convs, decoded, self.scales):
            out[self._key(context, s)] = F.normalize(conv(x).float(), dim=1, eps=1e-6)
        return out

    def loss(self, outputs: dict[str, Tensor], targets: dict[str, Tensor], context: dict[str, Any]) -> dict[str, Tensor]:
        vs = context["voxel_size_m"]
        losses = {}
        for s in self.scales:
            key = self._key(context, s)
            tkey = scale_key("tsdf", vs * s)
            if tkey not in targets:
                continue
            target, valid = tsdf_normals(targets[tkey])
            mask = context.get("c2f_mask", {}).get(tkey)
            if mask is not None:
                valid = valid & mask
            cos = (outputs[key] * target).sum(1, keepdim=True)
            n = valid.sum()
            err = (1 - cos)[valid].sum() / n.clamp(min=1)
            losses[f"normals/{round(vs * s * 100):02d}"] = self.loss_weight * err
        return losses

    @staticmethod
    def _finest(outputs: dict[str, Tensor]) -> Tensor:
        """The ``normals_XX`` output with the most voxels (the finest scale)."""
        mine = [v for k, v in outputs.items() if k.startswith("normals_")]
        return max(mine, key=lambda v: v[0, 0].numel())

    def volumes_to_save(self, outputs: dict[str, Tensor]) -> dict[str, Tensor]:
        return {"normals": self._finest(outputs)}

    def vertex_attributes(self, outputs: dict[str, Tensor], vertices_m: np.ndarray, grid, index: int) -> dict[str, np.ndarray]:
        vol = self._finest(outputs)[index].float().cpu().numpy()  # (3, X, Y, Z) on ``grid``
        if len(vertices_m) == 0:
            return {}
        ijk = np.rint((np.asarray(vertices_m) - np.asarray(grid.origin_m)) / grid.voxel_size_m).astype(np.int64)
        ijk = np.clip(ijk, 0, np.asarray(vol.shape[1:]) - 1)
        n = vol[:, ijk[:, 0], ijk[:, 1], ijk[:, 2]].T.astype(np.float32)  # (V, 3)
        attrs = {"normal_x": n[:, 0], "normal_y": n[:, 1], "normal_z": n[:, 2]}
        if self.color_mesh:
            attrs["colors"] = np.clip((n + 1) * 127.5, 0, 255).astype(np.uint8)
        return attrs
