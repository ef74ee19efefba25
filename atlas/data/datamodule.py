"""The LightningDataModule: builds the registered dataset for training and validation."""

from __future__ import annotations

from typing import Any, Callable, Dict, List, Mapping, Optional

import pytorch_lightning as pl
from torch.utils.data import DataLoader

from atlas.data.base import DATASETS
from atlas.data.scenes import collate_samples


class Collate:
    """The loaders' ``collate_fn``: :func:`collate_samples`, then ``batch_fn`` on the batch (None: nothing more).

    It runs where the batch is assembled (a loader process when ``num_workers >= 1``), so ``batch_fn``
    may do work that overlaps the training step, such as the feature volume of a model whose 2D part and
    accumulator have no weights (:class:`atlas.training.loader_volume.LoaderVolume`).
    """

    def __init__(self, batch_fn: Optional[Callable[[Dict[str, Any]], Dict[str, Any]]] = None) -> None:
        self.batch_fn = batch_fn

    def __call__(self, samples: List[Dict[str, Any]]) -> Dict[str, Any]:
        batch = collate_samples(samples)
        return batch if self.batch_fn is None else self.batch_fn(batch)


class AtlasDataModule(pl.LightningDataModule):
    """Training / validation loaders of scene samples.

    Args:
        dataset: the dataset config (``name`` selects the registered dataset).
        sample: per-sample settings shared by both splits: ``num_frames``,
            ``image_size`` (w, h), ``voxel_size_m``, ``grid_dims``,
            ``gt_voxel_sizes_m``; validation may override ``num_frames`` with
            ``val_num_frames``.
        batch_size, num_workers: loader settings.
        samples_per_epoch: training samples per epoch (scenes are cycled).
        batch_fn: applied to each collated batch in the loader (see :class:`Collate`), e.g. a
            :class:`~atlas.training.loader_volume.LoaderVolume`.
    """

    def __init__(self, dataset: Mapping[str, Any], sample: Mapping[str, Any], batch_size: int = 1,
                 num_workers: int = 0, samples_per_epoch: Optional[int] = None, val_num_frames: Optional[int] = None,
                 batch_fn: Optional[Callable[[Dict[str, Any]], Dict[str, Any]]] = None) -> None:
        super().__init__()
        self.collate = Collate(batch_fn)
        self.dataset_cfg = dict(dataset)
        self.sample_cfg = dict(sample)
        self.batch_size = batch_size
        self.num_workers = num_workers
        self.samples_per_epoch = samples_per_epoch
        self.val_num_frames = val_num_frames
        self.train_set = self.val_set = None

    def prepare_data(self) -> None:
        cls = DATASETS.get(self.dataset_cfg["name"])
        prepare = getattr(cls, "prepare", None)
        if prepare is not None:
            kwargs = {k: v for k, v in self.dataset_cfg.items() if k != "name"}
            prepare(gt_voxel_sizes_m=self.sample_cfg["gt_voxel_sizes_m"], **kwargs)

    def _build(self, split: str, **overrides: Any):
        cfg = dict(self.dataset_cfg)
        cfg.update(self.sample_cfg)
        cfg.update(overrides)
        return DATASETS.build(cfg, split=split)

    def setup(self, stage: Optional[str] = None) -> None:
        if self.train_set is None:
            self.train_set = self._build("train", samples_per_epoch=self.samples_per_epoch)
            over: Dict[str, Any] = {}
            if self.val_num_frames:
                over["num_frames"] = self.val_num_frames
            self.val_set = self._build("val", **over)

    def _loader(self, ds, shuffle: bool) -> DataLoader:
        return DataLoader(ds, batch_size=self.batch_size, shuffle=shuffle, num_workers=self.num_workers,
                          collate_fn=self.collate, persistent_workers=self.num_workers > 0,
                          pin_memory=False, drop_last=shuffle)

    def train_dataloader(self) -> DataLoader:
        return self._loader(self.train_set, True)

    def val_dataloader(self) -> DataLoader:
        return self._loader(self.val_set, False)
