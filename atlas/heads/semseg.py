"""Semantic segmentation head: per-voxel class logits at every decoded scale (SPEC sections 5, 6).

Per decoded scale ``i``: 1x1x1 conv to ``num_classes`` logits, output
``scale_key("semseg", grid of scale i)`` (the context's grids) of shape
``(B, num_classes, X_i, Y_i, Z_i)``. Labels are NYU40 ids with 0 =
unlabelled (:mod:`atlas.semantics.labels`), ignored by the loss.
"""

from __future__ import annotations

from typing import Any, Dict, List, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from atlas.semantics.labels import IGNORE_LABEL, NUM_NYU40_LOGITS, label_colors
from atlas.geometry.grid import context_keys, parse_scale_key
from atlas.heads.base import HEADS, Head, pointwise_conv3d
from atlas.heads.tsdf import finest_key


@HEADS.register("semseg")
class SemSegHead(Head):
    """Semantic logits at every decoded scale; cross-entropy on GT surface voxels.

    Args:
        in_channels: channels of each decoded volume, coarse to fine.
        scales: voxel-size factor of each decoded volume, coarse to fine.
        num_classes: logits per voxel (41 NYU40 ids, 0 = unlabelled).
        loss_weight: factor on every scale's cross-entropy (0.05 in the paper's release).
        ignore_index: label excluded from the loss (0, unlabelled); negative
            labels are ignored as well.
        class_balance: exponent ``p`` of the class weights: each loss voxel weighs ``n_c ** -p``, ``n_c`` the
            loss voxels of its class in the batch at that scale (the weighted mean of the cross-entropy).
            0: every voxel alike (the paper); 1: every class present alike, however few its voxels
            (walls and floors otherwise swamp the furniture).

    Loss voxels at each scale: ``|targets["tsdf_<cm>"]| < 1`` (GT-observed
    surface band) AND label not ignored AND ``context["c2f_mask"]["tsdf_<cm>"]``
    when the TSDF head published it.
    """

    order = 10
    pointwise = True  # 1x1x1 convs; the coarse-to-fine mask reads voxel j // factor

    def __init__(
        self,
        in_channels: Sequence[int],
        scales: Sequence[int],
        num_classes: int = NUM_NYU40_LOGITS,
        loss_weight: float = 0.05,
        ignore_index: int = IGNORE_LABEL,
        class_balance: float = 0.0,
    ) -> None:
        super().__init__(in_channels, scales)
        if len(self.in_channels) != len(self.scales):
            raise ValueError(f"in_channels {self.in_channels} and scales {self.scales} differ in length")
        self.num_classes = int(num_classes)
        self.loss_weight = float(loss_weight)
        self.ignore_index = int(ignore_index)
        if not 0.0 <= float(class_balance) <= 1.0:
            raise ValueError(f"SemSegHead: class_balance must be in [0, 1], got {class_balance!r}")
        self.class_balance = float(class_balance)
        self.out_channels = self.num_classes  # logits per voxel (memory estimates)
        self.convs = nn.ModuleList([nn.Conv3d(c, self.num_classes, 1) for c in self.in_channels])

    def forward(self, decoded: List[torch.Tensor], context: Dict[str, Any]) -> Dict[str, torch.Tensor]:
        """``decoded[i] (B, in_channels[i], X_i, Y_i, Z_i)`` -> ``{semseg_<cm>: (B, num_classes, X_i, Y_i, Z_i)}``."""
        if len(decoded) != len(self.convs):
            raise ValueError(f"SemSegHead expects {len(self.convs)} decoded volumes, got {len(decoded)}")
        keys = context_keys(context, "semseg", self.scales)
        return {key: pointwise_conv3d(conv, x) for conv, x, key in zip(self.convs, decoded, keys)}

    def loss(
        self, outputs: Dict[str, torch.Tensor], targets: Dict[str, torch.Tensor], context: Dict[str, Any]
    ) -> Dict[str, torch.Tensor]:
        """``{"semseg/<cm>": loss_weight * mean cross-entropy}`` over each scale's loss voxels (0 when none)."""
        masks: Dict[str, torch.Tensor] = context.get("c2f_mask", {})
        losses: Dict[str, torch.Tensor] = {}
        for key in context_keys(context, "semseg", self.scales):
            parsed = parse_scale_key(key)
            tsdf_key, label_key = parsed.with_name("tsdf"), parsed.with_name("labels")
            for k in (tsdf_key, label_key):
                if k not in targets:
                    raise KeyError(f"SemSegHead: no target {k!r}; targets hold {sorted(targets)}")
            logits = outputs[key]
            labels = targets[label_key].to(logits.device).long()
            tsdf = targets[tsdf_key].to(logits.device)
            if labels.shape != logits.shape[:1] + logits.shape[2:]:
                raise ValueError(
                    f"SemSegHead: {label_key} has shape {tuple(labels.shape)}, expected "
                    f"{tuple(logits.shape[:1] + logits.shape[2:])}"
                )
            valid = (tsdf[:, 0].abs() < 1) & (labels != self.ignore_index) & (labels >= 0)
            tsdf_mask = masks.get(tsdf_key)
            if tsdf_mask is not None:
                valid = valid & tsdf_mask[:, 0]
            picked_logits = logits.permute(0, 2, 3, 4, 1)[valid].float()  # (M, C)
            picked_labels = labels[valid]  # (M,)
            name = parsed.with_name("semseg", sep="/")
            if picked_labels.numel() == 0:
                losses[name] = logits.sum() * 0.0
                continue
            if int(picked_labels.max()) >= self.num_classes:
                raise ValueError(
                    f"SemSegHead: {label_key} holds label {int(picked_labels.max())} but the head has only "
                    f"{self.num_classes} classes"
                )
            weight = None
            if self.class_balance:
                counts = torch.bincount(picked_labels, minlength=self.num_classes).to(picked_logits.dtype)
                weight = counts.clamp(min=1.0).pow(-self.class_balance)
            losses[name] = self.loss_weight * F.cross_entropy(picked_logits, picked_labels, weight=weight)
        return losses

    def volumes_to_save(self, outputs: Dict[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
        """``{"labels": argmax of the finest logits}``, ``(B, X, Y, Z)`` uint8 (int16 above 256 classes)."""
        logits = outputs[finest_key(outputs, "semseg")]
        dtype = torch.uint8 if self.num_classes <= 256 else torch.int16
        return {"labels": logits.argmax(dim=1).to(dtype)}

    def vertex_attributes(self, outputs: Dict[str, torch.Tensor], vertices_m: np.ndarray, grid, index: int) -> Dict[str, np.ndarray]:
        """Label of each mesh vertex from its nearest voxel of the finest scale.

        Args:
            outputs: this head's outputs (``semseg_<cm>`` logits).
            vertices_m: ``(V, 3)`` world coordinates in metres.
            grid: :class:`~atlas.geometry.grid.VoxelGrid` of the finest scale of scene ``index``.
            index: scene index in the batch.

        Returns:
            ``{"label": (V,) uint16, "colors": (V, 3) uint8}``; the voxel is
            ``round(grid.world_to_voxel(v))`` clipped to the grid.
        """
        logits = outputs[finest_key(outputs, "semseg")][index]  # (C, X, Y, Z)
        dims = tuple(int(d) for d in logits.shape[1:])
        if tuple(grid.dims) != dims:
            raise ValueError(f"SemSegHead: grid dims {tuple(grid.dims)} do not match the finest logits {dims}")
        verts = np.asarray(vertices_m, dtype=np.float64).reshape(-1, 3)
        ijk = np.rint(grid.world_to_voxel(verts)).astype(np.int64)
        ijk = np.clip(ijk, 0, np.asarray(dims, dtype=np.int64) - 1)
        idx = torch.as_tensor(ijk, device=logits.device)
        picked = logits[:, idx[:, 0], idx[:, 1], idx[:, 2]]  # (C, V)
        label = picked.argmax(dim=0).cpu().numpy().astype(np.uint16) if len(verts) else np.zeros(0, np.uint16)
        colors = label_colors(max(self.num_classes, NUM_NYU40_LOGITS))[label]
        return {"label": label, "colors": colors.astype(np.uint8)}
