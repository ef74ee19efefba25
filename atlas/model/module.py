"""The LightningModule that composes the registry-selected parts.

    frames -> backbone (2D) -> accumulator -> decoder (3D) -> heads

``AtlasModel(cfg)`` takes a plain dict with the keys ``backbone``,
``accumulator``, ``decoder``, ``heads`` (a dict name -> head config), ``optim``
and ``voxel_size_m`` (other keys, e.g. the training ``image_size``, are kept as
they are). The whole dict is stored in the checkpoint, so
``AtlasModel.load_from_checkpoint(path)`` rebuilds the model without Hydra;
a part whose plugin is not installed fails with the registry's message listing
the known names. The checkpoint also records, under ``"atlas_parts"``, the
distribution and version that provided each part (:func:`part_provenance`),
so a missing plugin is named with the package to install.

The optional capabilities of the parts are declared on their base classes
(:class:`~atlas.accumulators.base.Accumulator`, :class:`~atlas.decoders.base.Decoder`,
:class:`~atlas.heads.Head`) and read as plain attributes here; see
``docs/plugins.md``.
"""

from __future__ import annotations

import copy
from typing import Any, Dict, List, Mapping, Optional, Tuple

import pytorch_lightning as pl
import torch
from torch import nn

from atlas.accumulators import ACCUMULATORS
from atlas.accumulators.ray_cue import upgrade_config as upgrade_accumulator_config
from atlas.backbones import BACKBONES
from atlas.decoders import DECODERS
from atlas.geometry.grid import GridPyramid, VoxelGrid, scale_context, scale_key
from atlas.geometry.projection import scale_intrinsics
from atlas.heads import HEADS
from atlas.model.config import check_model_config

MODEL_KEYS = ("backbone", "accumulator", "decoder", "heads", "optim", "voxel_size_m")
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


def _plain(cfg: Any) -> Any:
    try:
        from omegaconf import DictConfig, ListConfig, OmegaConf

        if isinstance(cfg, (DictConfig, ListConfig)):
            return OmegaConf.to_container(cfg, resolve=True)
    except ImportError:  # pragma: no cover
        pass
    return copy.deepcopy(cfg)


#: batch entries of a feature volume computed by the data loader (:class:`atlas.training.loader_volume.LoaderVolume`)
VOLUME_KEY, VOLUME_WEIGHT_KEY = "volume", "volume_weight"


def extract_features(backbone: nn.Module, images: torch.Tensor, intrinsics: torch.Tensor
                     ) -> Tuple[torch.Tensor, torch.Tensor]:
    """``backbone``'s features (T, C, H/s, W/s) as float32 and the intrinsics of the feature map (T, 3, 3)."""
    feats = backbone(images).float()
    s = backbone.stride
    return feats, scale_intrinsics(intrinsics, 1.0 / s, 1.0 / s)


def accumulate_volume(backbone: nn.Module, accumulator: nn.Module, images: torch.Tensor, intrinsics: torch.Tensor,
                      cam_to_world: torch.Tensor, grid: VoxelGrid, chunk_frames: Optional[int] = None,
                      extras: Optional[Mapping[str, torch.Tensor]] = None) -> Tuple[torch.Tensor, torch.Tensor]:
    """Feature volume (C, X, Y, Z) and weight (1, X, Y, Z) of one scene's frames on ``grid`` (see
    :meth:`AtlasModel.accumulate`)."""
    accumulator.reset(grid, device=images.device)
    T = images.shape[0]
    step = chunk_frames or T
    for start in range(0, T, step):
        sl = slice(start, start + step)
        feats, K = extract_features(backbone, images[sl], intrinsics[sl])
        accumulator.add(feats, K, cam_to_world[sl], **{k: v[sl] for k, v in (extras or {}).items()})
    return accumulator.result()


class AtlasModel(pl.LightningModule):
    """Atlas: back-projected 2D features, 3D CNN, multi-scale heads."""

    def __init__(self, cfg: Mapping[str, Any]) -> None:
        super().__init__()
        cfg = _plain(dict(cfg))
        missing = [k for k in ("backbone", "accumulator", "decoder", "heads", "voxel_size_m") if k not in cfg]
        if missing:
            raise KeyError(f"AtlasModel config lacks {missing}; it has {sorted(cfg)}")
        cfg["accumulator"] = upgrade_accumulator_config(cfg["accumulator"])  # an older checkpoint's config
        check_model_config(cfg, "the model config")  # every missing part (plugin) named at once, before building
        self.save_hyperparameters({"cfg": cfg})
        self.cfg = cfg
        self.voxel_size_m = float(cfg["voxel_size_m"])
        self.backbone = BACKBONES.build(cfg["backbone"])
        self.accumulator = ACCUMULATORS.build(cfg["accumulator"])
        self.accumulator.bind_backbone(any(p.requires_grad for p in self.backbone.parameters()))
        volume_channels = self.accumulator.out_channels(self.backbone.out_channels)
        self.decoder = DECODERS.build(cfg["decoder"], in_channels=volume_channels)
        if not cfg["heads"]:
            raise ValueError("AtlasModel needs at least one head (heads=[tsdf])")
        heads = {}
        has_prior = self.accumulator.prior_channels(self.backbone.out_channels) is not None
        for key, head_cfg in cfg["heads"].items():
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
                   ) -> Tuple[torch.Tensor, torch.Tensor]:
        """Feature volume (C, X, Y, Z) and weight (1, X, Y, Z) of one scene's frames on ``grid``.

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

    def head_context(self, volume: torch.Tensor, grids: List[VoxelGrid], weight: Optional[torch.Tensor] = None
                     ) -> Dict[str, Any]:
        """The heads' ``context`` for a (B, C, X, Y, Z) volume (keys documented in :mod:`atlas.heads.base`).

        The grids carry the scale: ``pyramids`` holds each scene's
        :class:`~atlas.geometry.grid.GridPyramid` over the decoded scales and
        ``voxel_size_m`` is derived from the grids; a grid whose voxel size is
        not the model's raises :class:`~atlas.geometry.grid.ScaleMismatch`.
        ``observed``: bool (B, 1, X, Y, Z), ``weight > 0`` (all True without a weight).
        ``prior``: (B, 2, X, Y, Z) the accumulator's TSDF prior and its confidence
        (:meth:`~atlas.accumulators.base.Accumulator.prior_channels`), or None.
        """
        if weight is not None:
            observed = weight > 0
        else:
            observed = torch.ones((volume.shape[0], 1, *volume.shape[-3:]), dtype=torch.bool, device=volume.device)
        context = scale_context(grids, self.gt_scales, self.voxel_size_m)
        sl = self.accumulator.prior_channels(self.backbone.out_channels)
        prior = volume[:, sl] if sl is not None else None
        context.update({"c2f_mask": {}, "weight": weight, "observed": observed, "prior": prior})
        return context

    def decode(self, volume: torch.Tensor, grids: List[VoxelGrid], weight: Optional[torch.Tensor] = None
               ) -> Tuple[Dict[str, torch.Tensor], Dict[str, Any]]:
        """Run the 3D CNN and every head on a (B, C, X, Y, Z) volume.

        ``weight`` (B, 1, X, Y, Z): frames that saw each voxel (the
        accumulator's); the heads' context gets it and ``observed = weight > 0``.
        """
        decoded = self.decoder(volume)
        context = self.head_context(volume, grids, weight)
        outputs: Dict[str, torch.Tensor] = {}
        for head in self.heads.values():
            outputs.update(head(decoded, context))
        return outputs, context

    def decode_tiled(self, volume: torch.Tensor, grids: List[VoxelGrid], weight: Optional[torch.Tensor] = None,
                     tile_size=(64, 64, 128), fuse: bool = True) -> Tuple[Dict[str, torch.Tensor], Dict[str, Any]]:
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
            return self.decode(volume, grids, weight)
        decoder = self.decoder
        if fuse:
            dev = volume.device.type
            dtype = torch.get_autocast_dtype(dev) if torch.is_autocast_enabled(dev) else None
            decoder = decoder.fused_for_inference(dtype=dtype)
        context = self.head_context(volume, grids, weight)
        outputs = decoder.decode_heads_tiled(self.heads.values(), volume, context, tile_size)
        return outputs, context

    def forward(self, batch: Mapping[str, Any]) -> Tuple[Dict[str, torch.Tensor], Dict[str, Any]]:
        if VOLUME_KEY in batch:  # computed by the data loader (LoaderVolume): the same tensors as below
            return self.decode(batch[VOLUME_KEY], list(batch["grids"]), batch[VOLUME_WEIGHT_KEY])
        volumes, weights = [], []
        # an accumulator may ask for per-frame batch entries (e.g. GT depth) by naming them in ``batch_keys``
        keys = [k for k in self.accumulator.batch_keys if k in batch]
        for b, grid in enumerate(batch["grids"]):
            v, w = self.accumulate(batch["images"][b], batch["intrinsics"][b], batch["cam_to_world"][b], grid,
                                   extras={k: batch[k][b] for k in keys})
            volumes.append(v)
            weights.append(w)
        return self.decode(torch.stack(volumes), list(batch["grids"]), torch.stack(weights))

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
        # batchnorm statistics are updated by the forward pass itself: keep a copy to undo a skipped step's
        buffers = {n: b.detach().clone() for n, b in self.named_buffers()}
        loss = self._step(batch, "train")
        if not self._skip_non_finite(loss, batch):
            return loss
        with torch.no_grad():
            for n, b in self.named_buffers():
                if n in buffers:
                    b.copy_(buffers[n])
        if getattr(self, "_trainer", None) is None or self.trainer.world_size == 1:
            return None  # Lightning skips backward and the update
        # DDP refuses a skipped training_step: back-propagate an exact zero through every parameter (so the
        # gradient all-reduce matches on all processes) and drop the gradients before the optimizer step
        self._drop_gradients = True
        return torch.stack([(p * 0).sum() for p in self.parameters() if p.requires_grad]).sum()

    def on_before_optimizer_step(self, optimizer) -> None:
        if getattr(self, "_drop_gradients", False):
            self._drop_gradients = False
            for p in self.parameters():
                p.grad = None  # optimizers leave parameters without a gradient untouched

    def _skip_non_finite(self, loss: torch.Tensor, batch: Mapping[str, Any]) -> bool:
        """Whether to skip this step because the loss is NaN / inf (with a warning).

        Under DDP the decision is taken over all processes (a non-finite loss
        on any of them skips the step everywhere). ``max_nonfinite_steps``
        (config, default 10) such steps in a row stop the run with
        :class:`FloatingPointError`. A skipped step changes no weight, no
        optimizer state and no batchnorm statistic, and still counts as a step.
        """
        bad = not bool(torch.isfinite(loss.detach()).all())
        trainer = getattr(self, "_trainer", None)
        if trainer is not None and trainer.world_size > 1:
            bad = bool(trainer.strategy.reduce_boolean_decision(bad, all=False))
        if not bad:
            self._nonfinite_in_a_row = 0
            return False
        self._nonfinite_in_a_row = getattr(self, "_nonfinite_in_a_row", 0) + 1
        limit = int(self.cfg.get("max_nonfinite_steps", 10))
        scenes = ", ".join(map(str, batch.get("scene", []))) or "?"
        if self._nonfinite_in_a_row >= limit:
            raise FloatingPointError(
                f"training stopped at step {self.global_step}: the loss was NaN or inf for {self._nonfinite_in_a_row} "
                f"steps in a row (max_nonfinite_steps={limit}; last scenes: {scenes}). Lower optim.lr, try "
                f"trainer.precision=32-true, or check those scenes' data; resume=auto restarts from the last checkpoint.")
        import warnings

        warnings.warn(f"atlas: non-finite training loss ({float(loss.detach().float())}) at step {self.global_step} "
                      f"(scenes: {scenes}); the step is skipped ({self._nonfinite_in_a_row} in a row, "
                      f"the run stops at {limit})", RuntimeWarning, stacklevel=2)
        return True

    def validation_step(self, batch, batch_idx):
        return self._step(batch, "val")

    def configure_optimizers(self):
        optim = dict(self.cfg.get("optim") or {})
        name = optim.pop("name", "adam").lower()
        lr = float(optim.pop("lr", 5e-4))
        wd = float(optim.pop("weight_decay", 0.0))
        sched = optim.pop("scheduler", None)
        # fused: one kernel per parameter instead of a dozen ops (same update up to float rounding)
        fused = bool(optim.pop("fused", False))
        if name == "adam":
            opt = torch.optim.Adam(self.parameters(), lr=lr, weight_decay=wd, fused=fused)
        elif name == "adamw":
            opt = torch.optim.AdamW(self.parameters(), lr=lr, weight_decay=wd, fused=fused)
        else:
            raise ValueError(f"unknown optimizer {name!r}; known: adam, adamw")
        if not sched:
            return opt
        if sched.get("name") == "step":
            s = torch.optim.lr_scheduler.StepLR(opt, step_size=int(sched["step_size"]), gamma=float(sched.get("gamma", 0.1)))
            return {"optimizer": opt, "lr_scheduler": {"scheduler": s, "interval": "step"}}
        if sched.get("name") == "cosine":
            s = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=int(sched["total_steps"]), eta_min=lr * float(sched.get("min_ratio", 0.05)))
            return {"optimizer": opt, "lr_scheduler": {"scheduler": s, "interval": "step"}}
        raise ValueError(f"unknown scheduler {sched.get('name')!r}; known: step, cosine")
