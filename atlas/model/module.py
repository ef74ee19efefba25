"""The LightningModule that composes the registry-selected parts.

    frames -> backbone (2D) -> accumulator -> decoder (3D) -> heads

``AtlasModel(cfg)`` takes its own config, a :class:`~atlas.model.config.ModelConfig`
(or a mapping holding its keys, such as a composed training config or an older
checkpoint's: :meth:`~atlas.model.config.ModelConfig.from_mapping`). Its plain
dict is stored in the checkpoint, so
``AtlasModel.load_from_checkpoint(path)`` rebuilds the model without Hydra;
a part whose plugin is not installed fails with the registry's message listing
the known names. The checkpoint also records, under ``"atlas_parts"``, the
distribution and version that provided each part (:func:`part_provenance`),
so a missing plugin is named with the package to install.

The optional capabilities of the parts are declared on their base classes
(:class:`~atlas.accumulators.base.Accumulator`, :class:`~atlas.decoders.base.Decoder`,
:class:`~atlas.heads.Head`) and read as plain attributes here; see
``docs/plugins.md``. The accumulator's :class:`~atlas.accumulators.base.VolumeResult`
carries the feature volume the 3D CNN reads and, apart, an optional TSDF prior that the
heads get as ``context["prior"]``.

The training policies are the training run's (:mod:`atlas.training`): e.g. skipping a
step whose loss is not finite (:class:`atlas.training.nonfinite.NonFiniteSteps`) goes
through :attr:`AtlasModel.training_step_filter`.
"""

from __future__ import annotations

import copy
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple, Union

import pytorch_lightning as pl
import torch
from torch import nn

from atlas.accumulators import ACCUMULATORS
from atlas.accumulators.base import VolumeResult, volume_result
from atlas.backbones import BACKBONES
from atlas.decoders import DECODERS
from atlas.geometry.grid import GridPyramid, VoxelGrid, scale_context, scale_key
from atlas.geometry.projection import scale_intrinsics
from atlas.heads import HEADS
from atlas.model.config import MODEL_KEYS, ModelConfig, check_model_config  # noqa: F401  (MODEL_KEYS re-exported)
from atlas.model.optim import build_optimizers

#: checkpoint entry with the distribution of each part (see :func:`part_provenance`)
PARTS_KEY = "atlas_parts"


def part_provenance(cfg: Mapping[str, Any]) -> Dict[str, Dict[str, Any]]:
    """Which distribution provided each part a model config names.

    ``{"backbone": {"name": "light_fpn", "distribution": "atlas-recon",
    "version": "0.1.0"}, ..., "heads.normals": {"name": "normals",
    "distribution": "atlas-normals", "version": "0.1.0"}}``; ``distribution``
    and ``version`` are None for a part defined outside any installed
    distribution (a test, a script).
    """
    registries = {"backbone": BACKBONES, "accumulator": ACCUMULATORS, "decoder": DECODERS}
    parts: Dict[str, Dict[str, Any]] = {}
    for key, registry in registries.items():
        name = dict(cfg[key])["name"]
        parts[key] = {"name": name, **registry.provenance(name)}
    for key, head_cfg in dict(cfg["heads"]).items():
        name = dict(head_cfg or {}).get("name", key)
        parts[f"heads.{key}"] = {"name": name, **HEADS.provenance(name)}
    return parts


def _check_losses(losses: Any, owner: str) -> Dict[str, torch.Tensor]:
    """``losses`` as returned by a head's ``loss`` (or an accumulator's ``aux_losses``), checked.

    Each value must be a tensor with one element (a reduced loss); a
    one-element tensor of another shape is viewed as 0-d. Raises
    :class:`TypeError` / :class:`ValueError` naming ``owner`` and the key.
    """
    if not isinstance(losses, Mapping):
        raise TypeError(f"{owner}: loss terms must be returned as a dict {{'<head>/<what>': scalar tensor}}, "
                        f"got {type(losses).__name__}")
    checked: Dict[str, torch.Tensor] = {}
    for key, value in losses.items():
        if not torch.is_tensor(value):
            raise TypeError(
                f"{owner}: loss {key!r} is a {type(value).__name__} ({value!r}), not a tensor; return a scalar "
                f"torch tensor computed from the outputs (e.g. (pred - target).abs().mean()) so that it backpropagates")
        if value.numel() != 1:
            raise ValueError(
                f"{owner}: loss {key!r} has shape {tuple(value.shape)}; a loss must be reduced to a scalar "
                f"(e.g. .mean() or .sum() over the voxels it covers)")
        checked[key] = value if value.dim() == 0 else value.reshape(())
    return checked


#: batch entries of a feature volume computed by the data loader (:class:`atlas.training.loader_volume.LoaderVolume`):
#: the features (B, C, X, Y, Z), the weight (B, 1, X, Y, Z) and, where the accumulator gives one, the prior
#: (B, 2, X, Y, Z)
VOLUME_KEY, VOLUME_WEIGHT_KEY, VOLUME_PRIOR_KEY = "volume", "volume_weight", "volume_prior"


def stack_results(results: Sequence[VolumeResult]) -> Tuple[torch.Tensor, torch.Tensor, Optional[torch.Tensor]]:
    """Scenes' :class:`~atlas.accumulators.base.VolumeResult` as a batch: features (B, C, X, Y, Z), weight
    (B, 1, X, Y, Z) and prior (B, 2, X, Y, Z), or None when no result has one (some but not all: ValueError)."""
    priors = [r.prior for r in results]
    if any(p is None for p in priors) and not all(p is None for p in priors):
        raise ValueError("some scenes' accumulated volumes carry a prior and others do not")
    prior = None if priors[0] is None else torch.stack(priors)
    return torch.stack([r.features for r in results]), torch.stack([r.weight for r in results]), prior


def extract_features(backbone: nn.Module, images: torch.Tensor, intrinsics: torch.Tensor
                     ) -> Tuple[torch.Tensor, torch.Tensor]:
    """``backbone``'s features (T, C, H/s, W/s) as float32 and the intrinsics of the feature map (T, 3, 3)."""
    feats = backbone(images).float()
    s = backbone.stride
    return feats, scale_intrinsics(intrinsics, 1.0 / s, 1.0 / s)


def accumulate_volume(backbone: nn.Module, accumulator: nn.Module, images: torch.Tensor, intrinsics: torch.Tensor,
                      cam_to_world: torch.Tensor, grid: VoxelGrid, chunk_frames: Optional[int] = None,
                      extras: Optional[Mapping[str, torch.Tensor]] = None) -> VolumeResult:
    """The :class:`~atlas.accumulators.base.VolumeResult` of one scene's frames on ``grid`` (see
    :meth:`AtlasModel.accumulate`)."""
    accumulator.reset(grid, device=images.device)
    T = images.shape[0]
    step = chunk_frames or T
    for start in range(0, T, step):
        sl = slice(start, start + step)
        feats, K = extract_features(backbone, images[sl], intrinsics[sl])
        accumulator.add(feats, K, cam_to_world[sl], **{k: v[sl] for k, v in (extras or {}).items()})
    return volume_result(accumulator.result(), accumulator)  # a plain (volume, weight) pair is wrapped


class AtlasModel(pl.LightningModule):
    """Atlas: back-projected 2D features, 3D CNN, multi-scale heads."""

    #: set by the training run while it trains (e.g. :class:`atlas.training.nonfinite.NonFiniteSteps`):
    #: ``filter(model, loss, batch) -> loss, another tensor, or None`` (None: Lightning skips the backward
    #: pass and the update) decides what :meth:`training_step` returns; None returns the loss as it is
    training_step_filter: Optional[Callable[["AtlasModel", torch.Tensor, Mapping[str, Any]],
                                            Optional[torch.Tensor]]] = None

    def __init__(self, cfg: Union[ModelConfig, Mapping[str, Any]]) -> None:
        super().__init__()
        config = ModelConfig.from_mapping(cfg)
        plain = config.to_dict()
        check_model_config(plain, "the model config")  # every missing part (plugin) named at once, before building
        self.save_hyperparameters({"cfg": plain})
        #: the model's typed config (:class:`~atlas.model.config.ModelConfig`); :attr:`cfg` is its plain dict
        self.config = config
        self.voxel_size_m = config.voxel_size_m
        self.backbone = BACKBONES.build(config.backbone)
        self.accumulator = ACCUMULATORS.build(config.accumulator)
        self.accumulator.bind_backbone(any(p.requires_grad for p in self.backbone.parameters()))
        volume_channels = self.accumulator.out_channels(self.backbone.out_channels)
        self.decoder = DECODERS.build(config.decoder, in_channels=volume_channels)
        if not config.heads:
            raise ValueError("AtlasModel needs at least one head (heads=[tsdf])")
        heads = {}
        has_prior = bool(self.accumulator.provides_prior)
        for key, head_cfg in config.heads.items():
            head_cfg = dict(head_cfg or {})
            head_cfg.setdefault("name", key)
            if str(head_cfg.get("use_prior", "")).lower() == "auto":  # read the prior where the accumulator has one
                head_cfg["use_prior"] = has_prior
            heads[key] = HEADS.build(head_cfg, in_channels=list(self.decoder.out_channels), scales=list(self.decoder.scales))
        order = sorted(heads, key=lambda k: (heads[k].order, k))
        self.heads = nn.ModuleDict({k: heads[k] for k in order})
        for key, head in self.heads.items():
            if head.uses_prior and not has_prior:
                raise ValueError(f"head {key!r} reads a TSDF prior (use_prior=true) but accumulator "
                                 f"{type(self.accumulator).__name__} provides none (accumulator=ray_cue does)")
        if "tsdf" not in self.heads:
            raise ValueError(f"AtlasModel needs the 'tsdf' head for meshing; heads are {list(self.heads)}")

    @property
    def cfg(self) -> Dict[str, Any]:
        """The model config as the plain dict checkpoints store (a copy of :attr:`config`'s)."""
        return self.config.to_dict()

    # -- scales ---------------------------------------------------------
    @property
    def gt_scales(self) -> List[int]:
        """Integer voxel-size factors of the decoded scales, coarse to fine (the ground truth the heads need)."""
        return [int(s) for s in self.decoder.scales]

    def pyramid(self, grid: VoxelGrid) -> GridPyramid:
        """The grids of the decoded scales over a finest ``grid`` (its voxel size must be the model's)."""
        return scale_context([grid], self.gt_scales, self.voxel_size_m)["pyramids"][0]

    @property
    def gt_voxel_sizes_m(self) -> List[float]:
        """Voxel sizes of the decoded scales, coarse to fine (those of :meth:`pyramid`'s grids)."""
        return [self.voxel_size_m * s for s in self.decoder.scales]

    @property
    def input_multiple(self) -> int:
        """Grid dims must be divisible by this."""
        return int(self.decoder.input_multiple)

    # -- the method -----------------------------------------------------
    def extract_features(self, images: torch.Tensor, intrinsics: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """2D features (T, C, H/s, W/s) as float32 and the intrinsics of the feature map (T, 3, 3).

        Features at stride ``s`` use K scaled by 1/s in rows 0 and 1 (SPEC §2).
        """
        return extract_features(self.backbone, images, intrinsics)

    def accumulate(self, images: torch.Tensor, intrinsics: torch.Tensor, cam_to_world: torch.Tensor, grid: VoxelGrid,
                   chunk_frames: Optional[int] = None, extras: Optional[Mapping[str, torch.Tensor]] = None
                   ) -> VolumeResult:
        """One scene's frames on ``grid``: features (C, X, Y, Z), weight (1, X, Y, Z), prior (2, X, Y, Z) or None.

        ``extras``: per-frame tensors (first dimension T) passed to the
        accumulator's ``add`` as keyword arguments, sliced like the frames.
        """
        return accumulate_volume(self.backbone, self.accumulator, images, intrinsics, cam_to_world, grid,
                                 chunk_frames, extras)

    @property
    def volume_is_fixed(self) -> bool:
        """Whether the feature volume is a fixed function of the batch, so a data loader may compute it.

        True when the backbone and the accumulator both declare ``fixed`` (no weights, no state, no
        randomness: the ``colour`` backbones and the ``mean`` accumulator) and neither holds a
        parameter that trains. See :class:`atlas.training.loader_volume.LoaderVolume`.
        """
        parts = (self.backbone, self.accumulator)
        return (all(bool(getattr(p, "fixed", False)) for p in parts)
                and not any(q.requires_grad for p in parts for q in p.parameters()))

    def head_context(self, volume: torch.Tensor, grids: List[VoxelGrid], weight: Optional[torch.Tensor] = None,
                     prior: Optional[torch.Tensor] = None) -> Dict[str, Any]:
        """The heads' ``context`` for a (B, C, X, Y, Z) volume (keys documented in :mod:`atlas.heads.base`).

        The grids carry the scale: ``pyramids`` holds each scene's
        :class:`~atlas.geometry.grid.GridPyramid` over the decoded scales and
        ``voxel_size_m`` is derived from the grids; a grid whose voxel size is
        not the model's raises :class:`~atlas.geometry.grid.ScaleMismatch`.
        ``observed``: bool (B, 1, X, Y, Z), ``weight > 0`` (all True without a weight).
        ``prior``: (B, 2, X, Y, Z) the accumulator's TSDF prior and its confidence
        (:attr:`~atlas.accumulators.base.VolumeResult.prior`, stacked), or None; passed on as it is.
        """
        if weight is not None:
            observed = weight > 0
        else:
            observed = torch.ones((volume.shape[0], 1, *volume.shape[-3:]), dtype=torch.bool, device=volume.device)
        context = scale_context(grids, self.gt_scales, self.voxel_size_m)
        context.update({"c2f_mask": {}, "weight": weight, "observed": observed, "prior": prior})
        return context

    def decode(self, volume: torch.Tensor, grids: List[VoxelGrid], weight: Optional[torch.Tensor] = None,
               prior: Optional[torch.Tensor] = None) -> Tuple[Dict[str, torch.Tensor], Dict[str, Any]]:
        """Run the 3D CNN and every head on a (B, C, X, Y, Z) volume.

        ``weight`` (B, 1, X, Y, Z): frames that saw each voxel (the
        accumulator's); the heads' context gets it and ``observed = weight > 0``.
        ``prior`` (B, 2, X, Y, Z): the accumulator's TSDF prior (:func:`stack_results`), for the heads.
        """
        decoded = self.decoder(volume)
        context = self.head_context(volume, grids, weight, prior)
        outputs: Dict[str, torch.Tensor] = {}
        for head in self.heads.values():
            outputs.update(head(decoded, context))
        return outputs, context

    def decode_tiled(self, volume: torch.Tensor, grids: List[VoxelGrid], weight: Optional[torch.Tensor] = None,
                     tile_size=(64, 64, 128), fuse: bool = True, prior: Optional[torch.Tensor] = None
                     ) -> Tuple[Dict[str, torch.Tensor], Dict[str, Any]]:
        """:meth:`decode` for inference with memory bounded by tiles (no full-grid finest activation).

        Uses the decoder's tiling (``supports_tiling`` / ``iter_tiles``, eval
        mode, see :meth:`atlas.decoders.encoder_decoder.EncoderDecoder3d.iter_tiles`)
        and runs the heads tile by tile; same outputs as :meth:`decode` up to
        float rounding. ``fuse``: run the decoder's ``fused_for_inference`` copy
        (the encoder-decoder folds batchnorm into the convs), in the autocast
        dtype when autocast is on (native bf16 convs, channels-last). Falls back
        to :meth:`decode` for a decoder that does not support tiling or heads
        that are not ``pointwise``.
        """
        if self.training or not self.decoder.supports_tiling or not all(h.pointwise for h in self.heads.values()):
            return self.decode(volume, grids, weight, prior)
        decoder = self.decoder
        if fuse:
            dev = volume.device.type
            dtype = torch.get_autocast_dtype(dev) if torch.is_autocast_enabled(dev) else None
            decoder = decoder.fused_for_inference(dtype=dtype)
        context = self.head_context(volume, grids, weight, prior)
        outputs = decoder.decode_heads_tiled(self.heads.values(), volume, context, tile_size)
        return outputs, context

    def forward(self, batch: Mapping[str, Any]) -> Tuple[Dict[str, torch.Tensor], Dict[str, Any]]:
        if VOLUME_KEY in batch:  # computed by the data loader (LoaderVolume): the same tensors as below
            return self.decode(batch[VOLUME_KEY], list(batch["grids"]), batch[VOLUME_WEIGHT_KEY],
                               batch.get(VOLUME_PRIOR_KEY))
        # an accumulator may ask for per-frame batch entries (e.g. GT depth) by naming them in ``batch_keys``
        keys = [k for k in self.accumulator.batch_keys if k in batch]
        results = [self.accumulate(batch["images"][b], batch["intrinsics"][b], batch["cam_to_world"][b], grid,
                                   extras={k: batch[k][b] for k in keys})
                   for b, grid in enumerate(batch["grids"])]
        volume, weight, prior = stack_results(results)
        return self.decode(volume, list(batch["grids"]), weight, prior)

    def losses(self, outputs, batch, context) -> Dict[str, torch.Tensor]:
        """Every head's loss terms, then the accumulator's ``aux_losses`` (each checked: a scalar tensor)."""
        losses: Dict[str, torch.Tensor] = {}
        for key, head in self.heads.items():
            losses.update(_check_losses(head.loss(outputs, batch, context), f"head {key!r} ({type(head).__name__})"))
        # e.g. ray_placement's optional depth loss
        losses.update(_check_losses(self.accumulator.aux_losses(), f"accumulator {type(self.accumulator).__name__}"))
        return losses

    def on_save_checkpoint(self, checkpoint: Dict[str, Any]) -> None:
        """Records which distribution provided each part (``checkpoint["atlas_parts"]``)."""
        if "_parts" not in self.__dict__:
            self.__dict__["_parts"] = part_provenance(self.cfg)  # the config is fixed: look the distributions up once
        checkpoint[PARTS_KEY] = copy.deepcopy(self.__dict__["_parts"])

    # -- Lightning ------------------------------------------------------
    def transfer_batch_to_device(self, batch, device, dataloader_idx):
        # VoxelGrid objects (frozen dataclasses) stay on the host; tensors move
        batch = dict(batch)
        grids = batch.pop("grids", None)
        batch = super().transfer_batch_to_device(batch, device, dataloader_idx)
        if grids is not None:
            batch["grids"] = grids
        return batch

    def _step(self, batch, stage: str) -> torch.Tensor:
        outputs, context = self(batch)
        losses = self.losses(outputs, batch, context)
        total = torch.stack([v.float() for v in losses.values()]).sum()
        bs = len(batch["grids"])
        self.log(f"{stage}/loss", total, prog_bar=True, batch_size=bs, sync_dist=stage != "train")
        self.log_dict({f"{stage}/{k}": v.detach().float() for k, v in losses.items()}, batch_size=bs,
                      sync_dist=stage != "train")
        if stage != "train":
            key = scale_key("tsdf", context["grids"][0])  # the finest grid's
            if key in batch:
                gt = batch[key]
                observed = gt < 1
                if observed.any():
                    l1 = (outputs[key].float() - gt).abs()[observed].mean()
                    self.log(f"{stage}/tsdf_l1", l1, prog_bar=True, batch_size=bs, sync_dist=True)
        return total

    def training_step(self, batch, batch_idx):
        loss = self._step(batch, "train")
        step_filter = self.training_step_filter
        return loss if step_filter is None else step_filter(self, loss, batch)

    def validation_step(self, batch, batch_idx):
        return self._step(batch, "val")

    def configure_optimizers(self):
        """The optimiser (and schedule) of the config's ``optim``, instantiated by Hydra (:mod:`atlas.model.optim`)."""
        return build_optimizers(self.config.optim, self.parameters())
