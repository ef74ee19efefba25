"""An exponential moving average of the model's weights: validated, checkpointed and reconstructed with.

:class:`WeightAverage` is a Lightning callback (``callbacks=[checkpoint,nonfinite,ema]``,
``conf/callbacks/ema.yaml``). After every optimizer step it updates, for each floating-point entry of the
model's state dict (weights and batch-norm statistics alike),

    avg <- d * avg + (1 - d) * live,    d = min(decay, (1 + n) / (10 + n)),

``n`` the updates so far (the early steps, when the live weights move fast, are not averaged with the random
start). Integer entries (batch-norm step counters) follow the live model.

* Validation runs with the average (the live weights are put back after it).
* A checkpoint's ``state_dict`` *is* the average, so ``reconstruct.py``, ``evaluate.py`` and the shipped
  weights use it with no option; the live weights travel in the callback's own state, and ``resume=auto``
  trains on from them with the average restored.
"""

from __future__ import annotations

from typing import Any, Dict, Optional

import pytorch_lightning as pl
import torch

__all__ = ["WeightAverage"]


class WeightAverage(pl.Callback):
    """The moving average of the weights (module docstring); ``decay`` in (0, 1)."""

    def __init__(self, decay: float = 0.995) -> None:
        if not 0.0 < float(decay) < 1.0:
            raise ValueError(f"ema decay must be in (0, 1), got {decay!r}")
        self.decay = float(decay)
        self.updates = 0
        self.average: Optional[Dict[str, torch.Tensor]] = None
        self._live: Optional[Dict[str, torch.Tensor]] = None  # live weights to put back (validation, resume)
        self._module: Optional[torch.nn.Module] = None

    # -- the average ----------------------------------------------------------------
    def _start(self, module: torch.nn.Module) -> None:
        self.average = {k: v.detach().clone() for k, v in module.state_dict().items()}

    @torch.no_grad()
    def update(self, module: torch.nn.Module) -> None:
        """One step of the average toward ``module``'s current state."""
        if self.average is None:
            self._start(module)
        d = min(self.decay, (1.0 + self.updates) / (10.0 + self.updates))
        for k, v in module.state_dict().items():
            avg = self.average[k]
            if avg.is_floating_point():
                avg.mul_(d).add_(v.detach().to(avg.dtype), alpha=1.0 - d)
            else:
                avg.copy_(v)
        self.updates += 1

    def _swap_in_average(self, module: torch.nn.Module) -> None:
        if self.average is None or self._live is not None:
            return
        self._live = {k: v.detach().clone() for k, v in module.state_dict().items()}
        module.load_state_dict(self.average)

    def _put_back_live(self, module: torch.nn.Module) -> None:
        if self._live is not None:
            module.load_state_dict(self._live)
            self._live = None

    # -- Lightning hooks -------------------------------------------------------------
    def setup(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        self._module = pl_module

    def on_train_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if self._live is not None:  # resumed: the model holds the checkpoint's average, the live weights wait
            self._start(pl_module)
            self._put_back_live(pl_module)
        elif self.average is None:
            self._start(pl_module)

    def on_train_batch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule, outputs: Any, batch: Any,
                           batch_idx: int) -> None:
        self.update(pl_module)

    def on_validation_epoch_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if trainer.training or trainer.state.fn == "fit":
            self._swap_in_average(pl_module)

    def on_validation_epoch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self._put_back_live(pl_module)

    def on_save_checkpoint(self, trainer: pl.Trainer, pl_module: pl.LightningModule,
                           checkpoint: Dict[str, Any]) -> None:
        if self.average is None:
            return
        state = checkpoint.get("state_dict")
        if state is not None:
            for k in list(state):
                if k in self.average:
                    state[k] = self.average[k].detach().clone()

    def state_dict(self) -> Dict[str, Any]:
        """The live weights (the checkpoint's ``state_dict`` holds the average) and the update count."""
        live = self._live  # while validating, the model holds the average and _live the live weights
        if live is None and self._module is not None and self.average is not None:
            live = {k: v.detach().clone() for k, v in self._module.state_dict().items()}
        return {"decay": self.decay, "updates": self.updates, "live": live}

    def on_train_batch_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule, batch: Any,
                             batch_idx: int) -> None:
        self._put_back_live(pl_module)  # (a validation interrupted before its end hook)

    def load_state_dict(self, state_dict: Dict[str, Any]) -> None:
        self.updates = int(state_dict.get("updates", 0))
        self._live = state_dict.get("live")
        self.average = None
