"""The model's optimiser and learning-rate schedule, instantiated from its config with Hydra (``conf/optim/``).

``optim`` (:attr:`atlas.model.config.ModelConfig.optim`) is a Hydra ``_target_`` config of the
optimiser with ``_partial_: true`` (the model passes its parameters), e.g.
``{_target_: torch.optim.Adam, _partial_: true, lr: 5e-4, weight_decay: 0.0, fused: true}``, and an
optional ``scheduler``: a ``_target_`` config too, called with the optimiser
(``torch.optim.lr_scheduler.StepLR`` with ``step_size``, or :func:`cosine_decay`), stepped after every
optimiser step. ``scheduler`` is no argument of the optimiser: :func:`build_optimizers` takes it off first.
"""

from __future__ import annotations

from typing import Any, Dict, Iterable, Mapping, Union

import torch

__all__ = ["build_optimizers", "cosine_decay"]


def cosine_decay(optimizer: torch.optim.Optimizer, total_steps: int,
                 min_ratio: float = 0.05) -> torch.optim.lr_scheduler.CosineAnnealingLR:
    """Cosine decay of the learning rate over ``total_steps`` to ``min_ratio`` x the optimiser's own (``lr``)."""
    return torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=int(total_steps),
                                                      eta_min=optimizer.defaults["lr"] * float(min_ratio))


def build_optimizers(optim: Mapping[str, Any], parameters: Iterable[torch.nn.Parameter]
                     ) -> Union[torch.optim.Optimizer, Dict[str, Any]]:
    """What ``LightningModule.configure_optimizers`` returns for the config ``optim`` (module docstring).

    The optimiser alone, or with a ``scheduler`` ``{"optimizer": ..., "lr_scheduler": {"scheduler": ...,
    "interval": "step"}}``. A config that does not make an optimiser raises :class:`TypeError`.
    """
    from hydra.utils import instantiate

    cfg = dict(optim)
    schedule = cfg.pop("scheduler", None)
    if "_target_" not in cfg:
        raise TypeError(f"optim: the optimiser config has no _target_ (keys: {sorted(cfg)}); e.g. "
                        f"_target_: torch.optim.Adam with _partial_: true (conf/optim/adam.yaml)")
    cfg["_partial_"] = True  # the parameters are the model's to give
    optimizer = instantiate(cfg)(parameters)
    if not isinstance(optimizer, torch.optim.Optimizer):
        raise TypeError(f"optim: {cfg['_target_']} made a {type(optimizer).__name__}, not a torch optimizer")
    if not schedule:
        return optimizer
    schedule = dict(schedule)
    schedule["_partial_"] = True  # called with the optimiser
    return {"optimizer": optimizer, "lr_scheduler": {"scheduler": instantiate(schedule)(optimizer), "interval": "step"}}
