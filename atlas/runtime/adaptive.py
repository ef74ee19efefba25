"""Training callback that follows the machine's load with torch's thread count (``torch_threads=auto``)."""

from __future__ import annotations

import time
from typing import Callable, List, Optional, Sequence, Tuple

import pytorch_lightning as pl
import torch

from atlas.runtime.threads import CpuSampler, available_cores, choose_threads

__all__ = ["AdaptiveThreads"]


class AdaptiveThreads(pl.Callback):
    """Lightning callback for ``torch_threads=auto``: every ``interval_s`` seconds of training, re-measure
    what other processes use and set torch's thread count to the cores left (see :func:`choose_threads`).

    ``changes`` records ``(global_step, threads)`` for every change (the run's log gets one line each);
    each of ``on_change`` is called with the new count.
    """

    def __init__(self, interval_s: float = 10.0, log=print, on_change: Sequence[Callable[[int], None]] = ()) -> None:
        super().__init__()
        self.interval_s = float(interval_s)
        self.cores = available_cores()
        self._log = log
        self.on_change = list(on_change)
        self.changes: List[Tuple[int, int]] = []
        self._sampler: Optional[CpuSampler] = None
        self._t = 0.0

    def on_train_start(self, trainer, pl_module) -> None:
        self._sampler = CpuSampler()
        self._t = time.monotonic()

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        if self._sampler is None or time.monotonic() - self._t < self.interval_s:
            return
        self._t = time.monotonic()
        n = choose_threads(self.cores, self._sampler.others_busy())
        if n != torch.get_num_threads():
            torch.set_num_threads(n)
            for fn in self.on_change:
                fn(n)
            self.changes.append((int(trainer.global_step), n))
            if self._log is not None:
                self._log(f"atlas: step {trainer.global_step}: torch threads -> {n} of {self.cores} "
                         f"(load of other processes)")
