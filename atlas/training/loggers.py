"""Logger factories that the ``logger`` config group names as its ``_target_`` where a logger needs a decision.

Loggers are instantiated by Hydra from ``conf/logger/<name>.yaml`` (:func:`atlas.training.run.build_loggers`);
``csv`` names :class:`pytorch_lightning.loggers.CSVLogger` itself, ``wandb`` names :func:`wandb_logger`.
"""

from __future__ import annotations

import os
from typing import Any, Optional

import pytorch_lightning as pl

__all__ = ["wandb_logger"]


def wandb_logger(save_dir: str, project: str = "atlas", mode: Optional[str] = None, run_name: Optional[str] = None,
                 **kwargs: Any) -> "pl.loggers.WandbLogger":
    """A :class:`~pytorch_lightning.loggers.WandbLogger` that runs offline unless told otherwise.

    ``mode``: ``online`` or ``offline``; None: online where ``WANDB_API_KEY`` is set, else offline.
    ``run_name``: the run's name on wandb (None: wandb picks one). Other keyword arguments go to the logger.
    """
    mode = mode or ("online" if os.environ.get("WANDB_API_KEY") else "offline")
    if mode not in ("online", "offline"):
        raise ValueError(f"logger.wandb.mode must be online, offline or null, got {mode!r}")
    return pl.loggers.WandbLogger(project=project, save_dir=str(save_dir), offline=mode == "offline", name=run_name,
                                  **kwargs)
