"""Training entry point used by ``train.py`` (Hydra composes ``cfg``)."""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import Any, List

import pytorch_lightning as pl
import torch
from omegaconf import DictConfig, OmegaConf

from .checkpoint_io import AtomicCheckpointIO
from .data.datamodule import AtlasDataModule
from .model import AtlasModel


def model_config(cfg: DictConfig) -> dict:
    """The resolved config stored in checkpoints (the model builds itself from its ``MODEL_KEYS``)."""
    return OmegaConf.to_container(cfg, resolve=True)


def build_loggers(cfg: DictConfig, out_dir: Path) -> List[Any]:
    loggers: List[Any] = []
    for name, lcfg in (cfg.get("logger") or {}).items():
        lcfg = dict(lcfg)
        if name == "csv":
            loggers.append(pl.loggers.CSVLogger(save_dir=str(out_dir), name="csv"))
        elif name == "wandb":
            mode = lcfg.get("mode") or ("online" if os.environ.get("WANDB_API_KEY") else "offline")
            loggers.append(pl.loggers.WandbLogger(project=lcfg.get("project", "atlas"), save_dir=str(out_dir),
                                                  offline=mode == "offline", name=lcfg.get("run_name")))
        else:
            raise ValueError(f"unknown logger {name!r}; known: csv, wandb")
    return loggers


def build_datamodule(cfg: DictConfig, model: AtlasModel) -> AtlasDataModule:
    sample = {
        "num_frames": int(cfg.num_frames),
        "image_size": list(cfg.image_size),
        "voxel_size_m": float(cfg.voxel_size_m),
        "grid_dims": list(cfg.grid_dims),
        "gt_voxel_sizes_m": model.gt_voxel_sizes_m,
    }
    bad = [d for d in sample["grid_dims"] if d % model.input_multiple]
    if bad:
        raise ValueError(f"grid_dims {sample['grid_dims']} must be divisible by {model.input_multiple}")
    data = OmegaConf.to_container(cfg.data, resolve=True)
    return AtlasDataModule(dataset=data["dataset"], sample=sample, batch_size=data.get("batch_size", 1),
                           num_workers=data.get("num_workers", 0), samples_per_epoch=data.get("samples_per_epoch"),
                           val_num_frames=data.get("val_num_frames"))


class FinalCheckpoint(pl.Callback):
    """Writes ``path`` when training ends, from inside the training processes (so DDP spawn keeps the step)."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)

    def on_train_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        trainer.save_checkpoint(str(self.path))
        if trainer.is_global_zero:
            print(f"atlas: checkpoint written to {self.path}")


def run_training(cfg: DictConfig) -> str:
    """Train; returns the path of the last checkpoint."""
    # the model's own transfer hook (which keeps VoxelGrid objects on the host) is the intended one
    warnings.filterwarnings("ignore", message=".*overridden `transfer_batch_to_device`.*")
    if cfg.get("torch_threads"):
        torch.set_num_threads(int(cfg.torch_threads))
    pl.seed_everything(int(cfg.seed), workers=True)
    out_dir = Path(cfg.out_dir)
    model = AtlasModel(model_config(cfg))
    datamodule = build_datamodule(cfg, model)
    tcfg = OmegaConf.to_container(cfg.trainer, resolve=True)
    ckpt_dir = out_dir / "checkpoints"
    callbacks = [pl.callbacks.ModelCheckpoint(dirpath=str(ckpt_dir), save_last=True, save_top_k=0,
                                              every_n_train_steps=int(cfg.get("checkpoint_every_n_steps", 200)))]
    last = ckpt_dir / "last.ckpt"
    callbacks.append(FinalCheckpoint(last))
    if cfg.get("logger"):
        callbacks.append(pl.callbacks.LearningRateMonitor())
    trainer = pl.Trainer(default_root_dir=str(out_dir), logger=build_loggers(cfg, out_dir) or False,
                         callbacks=callbacks, plugins=[AtomicCheckpointIO()], **tcfg)
    trainer.fit(model, datamodule=datamodule, ckpt_path=cfg.get("resume"))
    return str(last)
