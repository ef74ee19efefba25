"""Datasets (registered in ``DATASETS``), the datamodule and scene IO."""

from .base import DATASETS
from . import scenes as _scenes  # noqa: F401  (registers "scenes")
from . import synthetic_dataset as _synthetic  # noqa: F401  (registers "synthetic")
from . import scannet as _scannet  # noqa: F401  (registers "scannet")
from . import importers as _importers  # noqa: F401  (registers "colmap", "transforms", "arkit")

__all__ = ["DATASETS"]
