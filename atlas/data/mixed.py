"""Several datasets in one training run (``data.dataset.name: mixed``), e.g. synthetic rooms beside real captures.

    dataset:
      name: mixed
      parts:
        synthetic: {name: synthetic, root: ..., weight: 0.5}
        real: {name: scenes, root: PREPARED, scenes: [a, b], weight: 0.5, val: {scenes: [c]}}

Each training sample comes from one part, drawn with probability ``weight / sum(weights)`` from the
sample's own seeded generator (so a seeded run sees the same samples, whatever the loader does); its
item within that part is ``index`` modulo the part's length. Validation concatenates the parts'
validation sets. A part's ``val`` mapping overrides its config for the validation split (a real part
validates on other scenes than it trains on). The sample settings (frames, image size, grid) and the
dataset's other top-level keys (``frame_selection``, ``cache_mb``) are shared by all parts;
a part's own key wins over a shared one.
"""

from __future__ import annotations

import bisect
from typing import Any, Dict, List, Mapping, Optional, Sequence

import torch
from torch.utils.data import Dataset

from atlas.data.base import DATASETS
from atlas.runtime.io import DataError


def _part_config(name: str, cfg: Mapping[str, Any], split: str) -> Dict[str, Any]:
    cfg = dict(cfg)
    if "name" not in cfg:
        raise DataError(f"mixed dataset: part {name!r} has no 'name' (the registered dataset it is)")
    if cfg["name"] == "mixed":
        raise DataError(f"mixed dataset: part {name!r} is itself mixed")
    cfg.pop("weight", None)
    val = cfg.pop("val", None) or {}
    if split != "train":
        cfg.update(val)
    return cfg


@DATASETS.register("mixed")
class MixedDataset(Dataset):
    """Samples drawn from several registered datasets (see the module docstring)."""

    def __init__(self, parts: Mapping[str, Mapping[str, Any]], split: str = "train",
                 samples_per_epoch: Optional[int] = None, **sample: Any) -> None:
        if not parts:
            raise DataError("mixed dataset: no parts")
        self.split = split
        self.names: List[str] = list(parts)
        weights = [float(parts[n].get("weight", 1.0)) for n in self.names]
        if any(not w >= 0 for w in weights) or sum(weights) <= 0:
            raise DataError(f"mixed dataset: weights must be >= 0 with a positive sum, got {dict(zip(self.names, weights))}")
        self.parts: List[Dataset] = [DATASETS.build({**sample, **_part_config(n, parts[n], split)}, split=split)
                                     for n in self.names]
        total = sum(weights)
        self.cumulative = [sum(weights[: i + 1]) / total for i in range(len(weights))]
        self.offsets = [0]
        for p in self.parts:
            self.offsets.append(self.offsets[-1] + len(p))
        self.samples_per_epoch = int(samples_per_epoch or self.offsets[-1])

    @staticmethod
    def prepare(parts: Mapping[str, Mapping[str, Any]], gt_voxel_sizes_m: Sequence[float] = (0.08,),
                **unused: Any) -> None:
        """Each part's own ``prepare`` (e.g. the synthetic rooms generated on first use)."""
        for name, cfg in parts.items():
            cfg = _part_config(name, cfg, "train")
            prepare = getattr(DATASETS.get(cfg["name"]), "prepare", None)
            if prepare is not None:
                prepare(gt_voxel_sizes_m=gt_voxel_sizes_m, **{k: v for k, v in cfg.items() if k != "name"})

    def __len__(self) -> int:
        return self.samples_per_epoch if self.split == "train" else self.offsets[-1]

    def part_of(self, index: int) -> int:
        """Which part item ``index`` comes from (training: a seeded draw by weight; else by position)."""
        if self.split == "train":
            u = float(torch.rand((), dtype=torch.float64))
            return min(bisect.bisect_right(self.cumulative, u), len(self.parts) - 1)
        return bisect.bisect_right(self.offsets, index % self.offsets[-1]) - 1

    def __getitem__(self, index: int) -> Dict[str, Any]:
        k = self.part_of(index)
        part = self.parts[k]
        local = index % len(part) if self.split == "train" else index % self.offsets[-1] - self.offsets[k]
        return part[local]
