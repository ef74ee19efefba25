"""Datasets (registered in ``DATASETS``), the datamodule and scene IO."""

from atlas.data.base import DATASETS
from atlas.data import scenes as _scenes  # noqa: F401  (registers "scenes")
from atlas.data import synthetic_dataset as _synthetic  # noqa: F401  (registers "synthetic")
from atlas.data import scannet as _scannet  # noqa: F401  (registers "scannet")
from atlas.data import importers as _importers  # noqa: F401  (registers "colmap", "transforms", "arkit")
from atlas.data import mixed as _mixed  # noqa: F401  (registers "mixed")

__all__ = ["DATASETS"]
