"""The registered ``scannet`` dataset: prepared ScanNet scenes of one split."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from atlas.runtime.io import DataError
from atlas.data.base import DATASETS
from atlas.data.scenes import SceneDataset
from atlas.data.scannet.jobs import prepare_scannet
from atlas.data.scannet.splits import split_scenes


@DATASETS.register("scannet")
class ScanNetDataset(SceneDataset):
    """Prepared ScanNet scenes; without ``scenes``, those of ``root/splits/<split>.txt``
    (``train`` for training, ``val`` otherwise).

    Prepare them with ``python prepare_data.py dataset=scannet path=RAW out=ROOT``
    (:func:`prepare_scannet`, also ``ScanNetDataset.from_raw``).
    """

    from_raw = staticmethod(prepare_scannet)

    def __init__(self, root: str, scenes: Sequence[str] | None = None, split: str = "train", **kwargs: Any) -> None:
        if scenes is None:
            scenes = split_scenes(root, "train" if split == "train" else "val")
            if scenes is None:
                raise DataError(f"{Path(root) / 'splits'}: no split file for {split!r}; prepare the data with "
                                "prepare_data.py dataset=scannet, or pass scenes=[...]")
        super().__init__(root, scenes=scenes, split=split, **kwargs)
