"""The model: the ``LightningModule`` (:mod:`.module`), its own config and its check (:mod:`.config`), its
optimiser (:mod:`.optim`) and checkpoints (:mod:`.checkpoint`).

``from atlas.model import AtlasModel`` works; the module is imported on first use, so
importing :mod:`atlas.model.config` or :mod:`atlas.model.checkpoint` alone does not load
Lightning.
"""

from __future__ import annotations

from typing import Any

__all__ = ["AtlasModel"]


def __getattr__(name: str) -> Any:
    if name == "AtlasModel":
        from .module import AtlasModel

        return AtlasModel
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
