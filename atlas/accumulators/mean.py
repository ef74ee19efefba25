"""The paper's accumulator: running mean of back-projected features (SPEC §1-2).

``V_t = (V_{t-1} W_{t-1} + v_t) / (W_{t-1} + w_t)``, ``W_t = W_{t-1} + w_t`` with
``w_t`` in {0, 1} (1 where the voxel projects inside frame t's feature map with
``z > 0``); voxels never seen hold 0. Internally the sum and count are kept
and divided in :meth:`MeanAccumulator.result`.

The photo-consistency cue (the variance over the frames, the ray-argmin TSDF)
is a part of its own, ``accumulator=ray_cue`` (:mod:`atlas.accumulators.ray_cue`),
built on this one. Older configs that name it through this part's former
options (``with_variance``, ``ray_tsdf``, ``ray_*``, and the measured and
dropped ``supersample``, ``view_rays``, ``coverage``) are translated by
:func:`atlas.accumulators.ray_cue.upgrade_config` when a model is built.
"""

from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor

from atlas.geometry.backproject import SAMPLINGS, backproject_accumulate
from atlas.geometry.grid import VoxelGrid
from atlas.accumulators.base import ACCUMULATORS, Accumulator, VolumeResult

__all__ = ["MeanAccumulator"]


@ACCUMULATORS.register("mean")
class MeanAccumulator(Accumulator):
    """Average of the features back-projected along every camera ray.

    Args:
        sampling: ``"nearest"`` (the release) or ``"bilinear"``.
        chunk_frames: frames whose back-projection is batched together.

    Usage (see :mod:`atlas.accumulators.base`)::

        acc.reset(grid)
        acc.add(features (T, C, h, w), intrinsics (T, 3, 3) of the feature map, cam_to_world (T, 4, 4))
        result = acc.result()   # VolumeResult: features (C, X, Y, Z), weight (1, X, Y, Z), no prior

    Under autograd (training) the result is differentiable w.r.t. the
    features; under :func:`torch.no_grad` the sum and count are updated in
    place, so memory depends on the grid only. The sum is float32 whatever the
    feature dtype. ``result()`` returns contiguous float32 tensors on the
    accumulator's device (a :class:`~atlas.accumulators.base.VolumeResult` without a prior).
    """

    fixed = True  # no weights: with a fixed backbone, CPU training computes the volume in the data loader

    def __init__(self, sampling: str = "nearest", chunk_frames: int = 16) -> None:
        super().__init__()
        if sampling not in SAMPLINGS:
            raise ValueError(f"sampling must be one of {SAMPLINGS}, got {sampling!r}")
        if int(chunk_frames) < 1:
            raise ValueError(f"chunk_frames must be >= 1, got {chunk_frames}")
        self.sampling = sampling
        self.chunk_frames = int(chunk_frames)
        self.grid: Optional[VoxelGrid] = None
        self.device: Optional[torch.device] = None
        self._sum: Optional[Tensor] = None
        self._count: Optional[Tensor] = None

    def out_channels(self, in_channels: int) -> int:
        return int(in_channels)

    def reset(self, grid: VoxelGrid, device=None) -> None:
        """Start a new, empty volume on ``grid`` (device: given, else that of the first features)."""
        self.grid = grid
        self.device = torch.device(device) if device is not None else None
        self._sum = None
        self._count = None

    def add(self, features: Tensor, intrinsics: Tensor, cam_to_world: Tensor) -> None:
        """Accumulate ``T`` frames: features (T, C, h, w), K (T, 3, 3) of the map, cam_to_world (T, 4, 4)."""
        if self.grid is None:
            raise RuntimeError("MeanAccumulator.add called before reset(grid)")
        if self.device is None:
            self.device = features.device
        features = features.to(self.device)
        if self._count is None:
            X, Y, Z = self.grid.dims
            self._count = torch.zeros((1, X, Y, Z), device=self.device, dtype=torch.float32)
        elif self._sum is not None and self._sum.shape[0] != features.shape[1]:
            raise ValueError(f"features have {features.shape[1]} channels, earlier frames had {self._sum.shape[0]}")
        self._sum, self._count = backproject_accumulate(
            features,
            intrinsics,
            cam_to_world,
            self.grid,
            feature_sum=self._sum,
            count=self._count,
            sampling=self.sampling,
            chunk_frames=self.chunk_frames,
        )

    def result(self) -> VolumeResult:
        """``features`` (C, X, Y, Z) the mean feature, 0 where unseen; ``weight`` (1, X, Y, Z) the frame count."""
        if self._sum is None or self._count is None:
            raise RuntimeError("MeanAccumulator.result called before any add() (the channel count is unknown)")
        if torch.is_grad_enabled() and self._sum.requires_grad:
            volume = (self._sum / self._count.clamp(min=1)).contiguous()
        else:  # straight into a contiguous tensor: one full-size allocation, not two
            volume = torch.empty(self._sum.shape, dtype=torch.float32, device=self._sum.device)
            torch.div(self._sum, self._count.clamp(min=1), out=volume)
        return VolumeResult(volume, self._count.clone())

    def take_result(self) -> VolumeResult:
        """:meth:`result` without a copy, for inference: the mean is computed in the sum's own storage.

        Returns ``features (C, X, Y, Z), weight (1, X, Y, Z)`` like
        :meth:`result`, but ``features`` is a channels-last view (strides of an
        ``(X, Y, Z, C)`` tensor, not contiguous) and the accumulator is emptied
        (call :meth:`reset` before adding again). Peak memory is one volume
        instead of two. Under autograd it is
        :meth:`result` followed by emptying.
        """
        if self._sum is None or self._count is None:
            raise RuntimeError("MeanAccumulator.take_result called before any add() (the channel count is unknown)")
        if torch.is_grad_enabled() and self._sum.requires_grad:
            out = self.result()
        else:
            volume = self._sum.div_(self._count.clamp(min=1))
            out = VolumeResult(volume, self._count)
        self._sum = None
        self._count = None
        return out

    def extra_repr(self) -> str:
        return f"sampling={self.sampling!r}, chunk_frames={self.chunk_frames}"
