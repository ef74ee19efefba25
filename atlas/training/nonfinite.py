"""The training run's policy for a step whose loss is NaN or inf: skip it, and stop after too many in a row.

:class:`NonFiniteSteps` is a Lightning callback (``conf/callbacks/nonfinite.yaml``, installed by
:func:`atlas.training.run.run_training`). While it is attached, the model's
:meth:`~atlas.model.module.AtlasModel.training_step` hands its loss to :meth:`NonFiniteSteps.filter`:

* a finite loss passes unchanged (and resets the count);
* a NaN / inf loss skips the step with a :class:`RuntimeWarning`: the batchnorm statistics the forward
  pass updated are put back as they were before the batch (:meth:`on_train_batch_start` keeps a copy),
  and in one process the step returns None, so Lightning runs no backward pass and no update. Under DDP
  the decision is reduced over the processes (a non-finite loss on any of them skips the step
  everywhere); since DDP refuses a step without a backward pass on some ranks, every rank back-propagates
  an exact zero through every parameter (so the gradient all-reduce matches on all processes) and the
  gradients are dropped before the optimizer step (:meth:`on_before_optimizer_step`; an optimizer
  leaves a parameter without a gradient untouched). A skipped step changes no weight, no optimizer
  state and no batchnorm statistic, and still counts as a step;
* ``max_in_a_row`` such steps in a row (``max_nonfinite_steps`` of the training config) stop the run
  with :class:`FloatingPointError`.
"""

from __future__ import annotations

import warnings
from typing import Any, Dict, Mapping, Optional

import pytorch_lightning as pl
import torch

__all__ = ["NonFiniteSteps"]


class NonFiniteSteps(pl.Callback):
    """Skips training steps whose loss is not finite; ``max_in_a_row`` of them in a row stop training.

    Attaches :meth:`filter` to the model as its ``training_step_filter`` when fitting starts and
    detaches it when fitting ends. See the module docstring for what a skipped step does.
    """

    def __init__(self, max_in_a_row: int = 10) -> None:
        if int(max_in_a_row) < 1:
            raise ValueError(f"max_nonfinite_steps must be >= 1, got {max_in_a_row}")
        self.max_in_a_row = int(max_in_a_row)
        self.in_a_row = 0
        self._buffers: Dict[str, torch.Tensor] = {}
        self._drop_gradients = False

    # -- attached to the model while it trains -------------------------------------------
    def setup(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        if stage == "fit":
            pl_module.training_step_filter = self.filter

    def teardown(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        if stage == "fit" and pl_module.__dict__.get("training_step_filter") == self.filter:
            del pl_module.training_step_filter

    def on_train_batch_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule, batch: Any,
                             batch_idx: int) -> None:
        # batchnorm statistics are updated by the forward pass itself: keep a copy to undo a skipped step's
        self._buffers = {n: b.detach().clone() for n, b in pl_module.named_buffers()}

    def on_before_optimizer_step(self, trainer: pl.Trainer, pl_module: pl.LightningModule, optimizer) -> None:
        if self._drop_gradients:
            self._drop_gradients = False
            for p in pl_module.parameters():
                p.grad = None  # optimizers leave parameters without a gradient untouched

    # -- the decision ---------------------------------------------------------------
    def filter(self, model: pl.LightningModule, loss: torch.Tensor, batch: Mapping[str, Any]
               ) -> Optional[torch.Tensor]:
        """What ``model``'s training step returns for ``loss``: the loss, or for a skipped step None (one
        process) or an exact zero that reaches every parameter (DDP)."""
        if not self._skip(model, loss, batch):
            return loss
        with torch.no_grad():
            for n, b in model.named_buffers():
                if n in self._buffers:
                    b.copy_(self._buffers[n])
        trainer = getattr(model, "_trainer", None)
        if trainer is None or trainer.world_size == 1:
            return None  # Lightning skips backward and the update
        # DDP refuses a skipped training_step: back-propagate an exact zero through every parameter (so the
        # gradient all-reduce matches on all processes) and drop the gradients before the optimizer step
        self._drop_gradients = True
        return torch.stack([(p * 0).sum() for p in model.parameters() if p.requires_grad]).sum()

    def _skip(self, model: pl.LightningModule, loss: torch.Tensor, batch: Mapping[str, Any]) -> bool:
        """Whether to skip this step because the loss is NaN / inf (with a warning; the limit raises)."""
        bad = not bool(torch.isfinite(loss.detach()).all())
        trainer = getattr(model, "_trainer", None)
        if trainer is not None and trainer.world_size > 1:
            bad = bool(trainer.strategy.reduce_boolean_decision(bad, all=False))
        if not bad:
            self.in_a_row = 0
            return False
        self.in_a_row += 1
        limit = self.max_in_a_row
        scenes = ", ".join(map(str, batch.get("scene", []))) or "?"
        if self.in_a_row >= limit:
            raise FloatingPointError(
                f"training stopped at step {model.global_step}: the loss was NaN or inf for {self.in_a_row} "
                f"steps in a row (max_nonfinite_steps={limit}; last scenes: {scenes}). Lower optim.lr, try "
                f"trainer.precision=32-true, or check those scenes' data; resume=auto restarts from the last "
                f"checkpoint.")
        warnings.warn(f"atlas: non-finite training loss ({float(loss.detach().float())}) at step {model.global_step} "
                      f"(scenes: {scenes}); the step is skipped ({self.in_a_row} in a row, "
                      f"the run stops at {limit})", RuntimeWarning, stacklevel=2)
        return True
