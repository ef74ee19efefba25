"""Multi-scale TSDF head with coarse-to-fine clamping and the log-L1 loss (SPEC sections 5, 6).

Per decoded scale ``i`` (coarse to fine): 1x1x1 conv to one channel + tanh,
output ``scale_key("tsdf", grid of scale i)`` (the context's grids) of shape
``(B, 1, X_i, Y_i, Z_i)``.

Coarse-to-fine: where the (already clamped) prediction of the next coarser
scale has ``|tsdf| >= clamp_threshold``, the finer prediction is replaced by
``sign(coarse)`` (nearest upsampling: fine index ``j`` reads coarse index
``j // factor``, cropped to the fine size). Clamping is transitive, so a voxel
clamped at 16 cm stays clamped at 8 and 4 cm. The head publishes
``context["c2f_mask"][key]``: bool ``(B, 1, X_i, Y_i, Z_i)``, True where the
voxel was *not* clamped (all True at the coarsest scale).
"""

from __future__ import annotations

from typing import Any, Dict, List, Optional, Sequence, Union

import numpy as np
import torch
from torch import nn

from atlas.geometry.grid import GridPyramid, VoxelGrid, context_keys, parse_scale_key, scale_key
from atlas.heads.base import HEADS, Head, pointwise_conv3d


def log_transform(x: torch.Tensor) -> torch.Tensor:
    """``sign(x) * log(1 + |x|)``, elementwise."""
    return torch.sign(x) * torch.log1p(x.abs())


def nearest_upsample_to(x: torch.Tensor, factor: int, size: Sequence[int]) -> torch.Tensor:
    """Nearest upsampling of ``(..., X, Y, Z)`` by an integer ``factor`` then cropped / edge-padded to ``size``.

    Fine index ``j`` reads coarse index ``j // factor`` (clipped to the last
    coarse index when ``size`` exceeds ``factor * X``).
    """
    for axis, n in zip((-3, -2, -1), size):
        coarse_n = x.shape[axis]
        idx = torch.clamp(torch.arange(int(n), device=x.device) // int(factor), max=coarse_n - 1)
        x = x.index_select(axis, idx)
    return x


def tsdf_valid_mask(target: torch.Tensor) -> torch.Tensor:
    """Voxels that take part in the TSDF loss, before coarse-to-fine masking.

    ``target (B, 1, X, Y, Z)`` -> bool ``(B, 1, X, Y, Z)``: observed in the GT
    (``target < 1``) OR in a vertical column (last axis, Z) whose GT is ``>= 1``
    everywhere (outside the room, where the network must predict empty space).
    """
    observed = target < 1
    outside_column = (~observed).all(dim=-1, keepdim=True)
    return observed | outside_column


def finest_key(outputs: Dict[str, torch.Tensor], prefix: str) -> str:
    """The key ``"<prefix>_<cm>"`` with the smallest voxel size among ``outputs`` (keys read by :func:`parse_scale_key`)."""
    parsed = {}
    for k in outputs:
        try:
            key = parse_scale_key(k)
        except ValueError:
            continue
        if key.name == prefix and key.sep == "_":
            parsed[k] = key.cm
    if not parsed:
        raise KeyError(f"no '{prefix}_<cm>' volume in outputs: {sorted(outputs)}")
    return min(parsed, key=parsed.__getitem__)


@HEADS.register("tsdf")
class TSDFHead(Head):
    """TSDF regression at every decoded scale.

    Args:
        in_channels: channels of each decoded volume, coarse to fine.
        scales: voxel-size factor of each decoded volume (e.g. ``[4, 2, 1]``),
            coarse to fine.
        clamp_threshold: ``|tsdf|`` at or above which a coarse voxel clamps
            its finer children to ``+-1`` and removes them from the loss.
        loss_weight: factor on every scale's loss.
        log_transform: compare ``sign(x) log(1 + |x|)`` of prediction and
            target (the paper); plain L1 when False.
        norm: ``"l1"`` (the paper) or ``"l2"`` (squared error of the same
            transformed values). L1 is a median estimator: where the network
            is unsure whether a voxel is near a surface (P < 0.5) it predicts
            the majority value, free space; L2 predicts the conditional mean.
        band_weight: weight of the voxels inside the GT's truncation band
            (``|target| < 1``, the surface neighbourhood) relative to the other
            valid voxels (1 = the paper: every valid voxel counts the same). The
            loss is the weighted mean, so its scale does not change; a weight
            ``w`` lowers the surface probability at which L1 predicts the band
            from 1/2 to ``1 / (1 + w)``.

        use_prior: concatenate the accumulator's TSDF prior and its confidence
            (``context["prior"]``, ``accumulator=ray_cue``; subsampled at the
            coarser scales: coarse voxel ``k`` is centred on finest voxel
            ``s * k``) to each scale's features before the 1x1x1 conv, whose
            weights on them start at ``(prior_gain, 0)``: the untrained head
            already follows the prior's sign and zero crossing, and the 3D CNN
            learns the corrections. ``"auto"``: :class:`~atlas.model.module.AtlasModel`
            sets it to whether its accumulator gives a prior (the config's
            default); a head built on its own takes it as False. Beyond the
            paper (docs/results.md).

    ``context`` keys read: ``"pyramids"`` (the grids of the decoded scales,
    :class:`~atlas.geometry.grid.GridPyramid`; a hand-made context without
    grids may give ``"voxel_size_m"``, the finest voxel, instead); written:
    ``"c2f_mask"`` (dict ``key -> bool (B, 1, X_i, Y_i, Z_i)``).
    """

    order = 0
    pointwise = True  # 1x1x1 convs; coarse-to-fine clamping reads the coarser voxel j // factor
    out_channels = 1

    def __init__(
        self,
        in_channels: Sequence[int],
        scales: Sequence[int],
        clamp_threshold: float = 0.99,
        loss_weight: float = 1.0,
        log_transform: bool = True,
        norm: str = "l1",
        band_weight: float = 1.0,
        use_prior: Union[bool, str] = False,
        prior_gain: float = 2.0,
    ) -> None:
        super().__init__(in_channels, scales)
        if isinstance(use_prior, str):
            if use_prior.lower() != "auto":
                raise ValueError(f"TSDFHead: use_prior must be true, false or auto, got {use_prior!r}")
            use_prior = False  # AtlasModel resolves auto from its accumulator; a head built alone has no prior
        self.use_prior = bool(use_prior)
        if norm not in ("l1", "l2"):
            raise ValueError(f"TSDFHead: norm must be 'l1' or 'l2', got {norm!r}")
        if not float(band_weight) > 0:
            raise ValueError(f"TSDFHead: band_weight must be > 0, got {band_weight!r}")
        self.norm = norm
        self.band_weight = float(band_weight)
        if len(self.in_channels) != len(self.scales):
            raise ValueError(f"in_channels {self.in_channels} and scales {self.scales} differ in length")
        if any(a <= b for a, b in zip(self.scales, self.scales[1:])):
            raise ValueError(f"scales must go coarse to fine (strictly decreasing), got {self.scales}")
        self.clamp_threshold = float(clamp_threshold)
        self.loss_weight = float(loss_weight)
        self.log_transform = bool(log_transform)
        extra = 2 if self.use_prior else 0
        self.convs = nn.ModuleList([nn.Conv3d(c + extra, 1, 1) for c in self.in_channels])
        if self.use_prior:  # start from tanh(prior_gain * prior tsdf): the prior's zero crossing, its sign
            with torch.no_grad():
                for conv in self.convs:
                    conv.weight[:, -2] = float(prior_gain)
                    conv.weight[:, -1] = 0.0

    @property
    def uses_prior(self) -> bool:  # the declared capability (Head.uses_prior): reads context["prior"]
        return self.use_prior

    def keys(self, scale: Union[GridPyramid, VoxelGrid, float]) -> List[str]:
        """Output names, coarse to fine, e.g. ``["tsdf_16", "tsdf_08", "tsdf_04"]``.

        ``scale``: the grids of the scales (a pyramid), or the finest grid or voxel size (metres).
        """
        if isinstance(scale, GridPyramid):
            return [scale.key("tsdf", s) for s in self.scales]
        vs = scale.voxel_size_m if isinstance(scale, VoxelGrid) else float(scale)
        return [scale_key("tsdf", vs * s) for s in self.scales]

    def forward(self, decoded: List[torch.Tensor], context: Dict[str, Any]) -> Dict[str, torch.Tensor]:
        """``decoded[i] (B, in_channels[i], X_i, Y_i, Z_i)`` -> ``{tsdf_<cm>: (B, 1, X_i, Y_i, Z_i)}`` float32 in [-1, 1]."""
        if len(decoded) != len(self.convs):
            raise ValueError(f"TSDFHead expects {len(self.convs)} decoded volumes, got {len(decoded)}")
        keys = context_keys(context, "tsdf", self.scales)
        masks: Dict[str, torch.Tensor] = context.setdefault("c2f_mask", {})
        outputs: Dict[str, torch.Tensor] = {}
        prev: Optional[torch.Tensor] = None
        prior = None
        if self.use_prior:
            prior = context.get("prior")
            if prior is None:
                raise ValueError("TSDFHead: use_prior=true needs context['prior'] (accumulator=ray_cue)")
        finest = self.scales[-1]
        for i, (conv, x, key) in enumerate(zip(self.convs, decoded, keys)):
            p = None
            if prior is not None:
                # coarse voxel k is centred on finest voxel s * k: subsample (pointwise, tile-safe)
                s = self.scales[i] // finest
                p = prior[..., ::s, ::s, ::s] if s > 1 else prior
            # conv(cat([x, p])) as one matrix product; tanh in fp32 even under bf16 autocast: |tsdf| ~ 0.99 needs the bits
            tsdf = torch.tanh(pointwise_conv3d(conv, x, p).float())
            if prev is None:
                keep = torch.ones_like(tsdf, dtype=torch.bool)
            else:
                factor = self.scales[i - 1] // self.scales[i]
                coarse = nearest_upsample_to(prev.detach(), factor, tsdf.shape[-3:])
                clamped = coarse.abs() >= self.clamp_threshold
                tsdf = torch.where(clamped, torch.sign(coarse).to(tsdf.dtype), tsdf)
                keep = ~clamped
            outputs[key] = tsdf
            masks[key] = keep
            prev = tsdf
        return outputs

    def loss(
        self, outputs: Dict[str, torch.Tensor], targets: Dict[str, torch.Tensor], context: Dict[str, Any]
    ) -> Dict[str, torch.Tensor]:
        """``{"tsdf/<cm>": loss_weight * mean |f(pred) - f(target)|}`` over each scale's valid voxels.

        (``norm="l2"``: the squared difference; ``band_weight``: a weighted mean.)

        ``targets[key]`` float ``(B, 1, X_i, Y_i, Z_i)``; valid voxels: see
        :func:`tsdf_valid_mask`, AND ``context["c2f_mask"][key]`` when present.
        A scale without valid voxels contributes 0 (with a graph, no NaN).
        """
        masks: Dict[str, torch.Tensor] = context.get("c2f_mask", {})
        losses: Dict[str, torch.Tensor] = {}
        for key in context_keys(context, "tsdf", self.scales):
            if key not in targets:
                raise KeyError(f"TSDFHead: no target {key!r}; targets hold {sorted(targets)}")
            pred = outputs[key].float()
            target = targets[key].to(pred.device, torch.float32)
            if target.shape != pred.shape:
                raise ValueError(f"TSDFHead: target {key} has shape {tuple(target.shape)}, prediction {tuple(pred.shape)}")
            valid = tsdf_valid_mask(target)
            if key in masks:
                valid = valid & masks[key]
            weight = valid.float()
            if self.band_weight != 1.0:
                weight = weight * torch.where(target.abs() < 1, self.band_weight, 1.0)
            if self.log_transform:
                pred, target = log_transform(pred), log_transform(target)
            diff = pred - target
            err = (diff.square() if self.norm == "l2" else diff.abs()) * weight
            total = weight.sum().clamp(min=1)
            losses[parse_scale_key(key).with_name("tsdf", sep="/")] = self.loss_weight * err.sum() / total
        return losses

    def volumes_to_save(self, outputs: Dict[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
        """``{"tsdf": finest prediction (B, 1, X, Y, Z)}``."""
        return {"tsdf": outputs[finest_key(outputs, "tsdf")]}

    def vertex_attributes(self, outputs: Dict[str, torch.Tensor], vertices_m: np.ndarray, grid, index: int) -> Dict[str, np.ndarray]:
        return {}
