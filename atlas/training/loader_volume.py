"""The feature volume computed where the batch is assembled (a data loader process) for CPU training.

A training policy, not part of the model: the model decodes ``batch["volume"]`` when a batch carries it
(:data:`atlas.model.module.VOLUME_KEY`) and computes the same volume itself otherwise.
"""

from __future__ import annotations

import copy
from typing import Any, Dict, Optional, Sequence

import torch
from torch import nn

from atlas.model.module import (VOLUME_KEY, VOLUME_PRIOR_KEY, VOLUME_WEIGHT_KEY, AtlasModel, accumulate_volume,
                                stack_results)

__all__ = ["LoaderVolume", "loader_volume"]


class LoaderVolume:
    """Computes each sample's feature volume where the batch is assembled: in a data loader process.

    For a model whose backbone and accumulator are fixed functions (:attr:`atlas.model.module.AtlasModel.volume_is_fixed`)
    the feature volume needs no gradient and no weight, so it can be computed before the batch reaches
    the model. Called on a collated batch, it adds ``batch["volume"]`` (B, C, X, Y, Z),
    ``batch["volume_weight"]`` (B, 1, X, Y, Z) and, where the accumulator gives a prior,
    ``batch["volume_prior"]`` (B, 2, X, Y, Z), computed by :func:`accumulate_volume` on copies of the
    parts under the training's autocast (``autocast_dtype``; None: off), and :meth:`atlas.model.module.AtlasModel.forward`
    decodes them as they are: the same tensors it would compute itself, bit for bit
    (``tests/model/test_loader_volume.py``). With a loader process (``data.num_workers >= 1``) this
    work overlaps the model's step; the training picks it for CPU training (``data.volume_in_loader``).
    The batch then carries the volume instead of its images (``batch["images"]`` is removed: they are
    spent, and a loader process would otherwise copy them into shared memory for nothing). A callback
    that reads or changes the images of a collated batch (``on_train_batch_start``) needs
    ``data.volume_in_loader=false``.

    :attr:`active` switches it on and off while loader processes run (a flag in shared memory, which
    processes forked or spawned from this one see): while off, batches pass unchanged and the model
    computes the volume itself, the same tensors. The training turns it off while its torch threads
    take every core, where a loader process's extra work would only slow the step down
    (:func:`atlas.training.run.run_training`).
    """

    def __init__(self, backbone: nn.Module, accumulator: nn.Module, batch_keys: Sequence[str] = (),
                 autocast_dtype: Optional[torch.dtype] = None, active: bool = True) -> None:
        import multiprocessing

        self.backbone = copy.deepcopy(backbone).cpu()
        self.accumulator = copy.deepcopy(accumulator).cpu()
        self.batch_keys = tuple(batch_keys)
        self.autocast_dtype = autocast_dtype
        self._active = multiprocessing.RawValue("b", 1 if active else 0)
        #: the cores :meth:`threads_changed` compares the thread count with; None: :attr:`active` stays as set
        self.follow_cores: Optional[int] = None

    @property
    def active(self) -> bool:
        """Whether batches get their volume here (shared with the loader processes)."""
        return bool(self._active.value)

    @active.setter
    def active(self, value: bool) -> None:
        self._active.value = 1 if value else 0

    def follow_threads(self, cores: int, threads: int) -> None:
        """From now on :attr:`active` only while torch's ``threads`` leave one of ``cores`` free: a loader
        process's volume overlaps the step there, but where the threads take every core it would slow each
        of their operations down, and the model computes it instead (the same tensors)."""
        self.follow_cores = int(cores)
        self.threads_changed(threads)

    def threads_changed(self, threads: int) -> None:
        """Torch's thread count is now ``threads`` (e.g. :class:`~atlas.runtime.adaptive.AdaptiveThreads`'s
        ``on_change``): with :meth:`follow_threads` on, :attr:`active` follows it."""
        if self.follow_cores is not None:
            self.active = int(threads) < self.follow_cores

    def __getstate__(self) -> Dict[str, Any]:
        from multiprocessing import context

        state = dict(self.__dict__)
        if context.get_spawning_popen() is None:  # pickled for anything but a new process: a copy of the flag
            state["_active"] = bool(self._active.value)
        return state

    def __setstate__(self, state: Dict[str, Any]) -> None:
        import multiprocessing

        if isinstance(state.get("_active"), bool):
            state["_active"] = multiprocessing.RawValue("b", 1 if state["_active"] else 0)
        self.__dict__.update(state)

    def __call__(self, batch: Dict[str, Any]) -> Dict[str, Any]:
        if not self._active.value:
            return batch
        keys = [k for k in self.batch_keys if k in batch]
        with torch.no_grad(), torch.autocast("cpu", dtype=self.autocast_dtype or torch.bfloat16,  # as Lightning's
                                             enabled=self.autocast_dtype is not None, cache_enabled=False):
            results = [accumulate_volume(self.backbone, self.accumulator, batch["images"][b], batch["intrinsics"][b],
                                         batch["cam_to_world"][b], grid, extras={k: batch[k][b] for k in keys})
                       for b, grid in enumerate(batch["grids"])]
        batch[VOLUME_KEY], batch[VOLUME_WEIGHT_KEY], prior = stack_results(results)
        if prior is not None:
            batch[VOLUME_PRIOR_KEY] = prior
        del results
        # the frames are spent: the model decodes the volume, so a loader process need not copy them into
        # shared memory for the training process (4.6 MB a sample in the recipe, about as much as the volume)
        del batch["images"]
        return batch


def loader_volume(model: AtlasModel, autocast_dtype: Optional[torch.dtype] = None) -> LoaderVolume:
    """A :class:`LoaderVolume` of ``model``'s backbone and accumulator (``model.volume_is_fixed`` must hold)."""
    if not model.volume_is_fixed:
        raise ValueError(f"the feature volume of backbone {type(model.backbone).__name__} and accumulator "
                         f"{type(model.accumulator).__name__} is not fixed (weights or state): it is computed "
                         f"in the model")
    return LoaderVolume(model.backbone, model.accumulator, list(model.accumulator.batch_keys), autocast_dtype)
