"""The paper's accumulator: running mean of back-projected features (SPEC §1-2).

``V_t = (V_{t-1} W_{t-1} + v_t) / (W_{t-1} + w_t)``, ``W_t = W_{t-1} + w_t`` with
``w_t`` in {0, 1} (1 where the voxel projects inside frame t's feature map with
``z > 0``); voxels never seen hold 0. Internally the sum and count are kept
and divided in :meth:`MeanAccumulator.result`.

Option beyond the paper: ``with_variance=True`` also accumulates the squared
features and appends the per-voxel, per-channel variance over the frames
(``E[f^2] - E[f]^2``) to the mean, doubling the decoder's input channels.
Features that agree across views (a surface seen by several cameras) have a
low variance; free space along a ray does not, which is a direct cue for
where the surface is.

One more option beyond the paper, off by default:

* ``ray_tsdf=True`` (needs ``with_variance``): two more channels computed
  from the variance once all frames are in (:mod:`atlas.geometry.ray_cost`):
  every frame marches its rays (``ray_width`` per image row, at most the
  feature map's width; 40 x 30 for 4:3 images) through the variance summed over the feature channels, takes
  the depth of least variance on each ray, and those depths are fused into a
  TSDF with ``ray_trunc_vox`` / ``ray_max_depth_m`` (the ground truth's
  truncation and cut-off). Channel 1 is that TSDF (negative in front, 0 where
  no ray depth reached the voxel), channel 2 its confidence ``w / (w + 2)``
  for the ``w`` frames that fused it. This compares the photo-consistency
  along each ray (the plane-sweep idea) instead of voxel by voxel; it has no
  weights and no gradient (the cost is detached). Unseen rooms, all frames,
  no learning: F 0.90 (docs/results.md).

Three more options were measured and dropped (``supersample``, ``view_rays``, ``coverage``: their numbers
are in docs/results.md). A checkpoint whose config names them with their neutral values (1, false,
false) still loads; any other value is refused with that reason.
"""

from __future__ import annotations

from typing import Optional, Tuple

import torch
from torch import Tensor

from atlas.geometry.backproject import SAMPLINGS, backproject_accumulate
from atlas.geometry.grid import VoxelGrid
from atlas.geometry.projection import scale_intrinsics
from atlas.geometry.ray_cost import ray_cost_tsdf
from atlas.accumulators.base import ACCUMULATORS, Accumulator

__all__ = ["MeanAccumulator"]


#: options measured and dropped, with the value that leaves the paper's mean unchanged (older checkpoints name them)
DROPPED_OPTIONS = {"supersample": 1, "coverage": False, "view_rays": False}


@ACCUMULATORS.register("mean")
class MeanAccumulator(Accumulator):
    """Average of the features back-projected along every camera ray.

    Args:
        sampling: ``"nearest"`` (the release) or ``"bilinear"``.
        chunk_frames: frames whose back-projection is batched together.
        with_variance: append the per-channel variance over frames to the mean
            (``out_channels`` doubles); off in the paper.

    Usage (see :mod:`atlas.accumulators.base`)::

        acc.reset(grid)
        acc.add(features (T, C, h, w), intrinsics (T, 3, 3) of the feature map, cam_to_world (T, 4, 4))
        volume (C, X, Y, Z), weight (1, X, Y, Z) = acc.result()

    Under autograd (training) the result is differentiable w.r.t. the
    features; under :func:`torch.no_grad` the sum and count are updated in
    place, so memory depends on the grid only. The sum is float32 whatever the
    feature dtype. ``result()`` returns contiguous float32 tensors on the
    accumulator's device.
    """

    fixed = True  # no weights: with a fixed backbone, CPU training computes the volume in the data loader

    def __init__(self, sampling: str = "nearest", chunk_frames: int = 16, with_variance: bool = False,
                 ray_tsdf: bool = False, ray_width: int = 40, ray_min_views: float = 3.0, ray_trunc_vox: float = 3.0,
                 ray_max_depth_m: float = 3.0, **dropped) -> None:
        super().__init__()
        for key, value in dropped.items():
            if key not in DROPPED_OPTIONS:
                raise TypeError(f"mean accumulator: unknown option {key!r}")
            if value != DROPPED_OPTIONS[key]:
                raise ValueError(f"mean accumulator: {key}={value!r} was measured, did not pay and was removed "
                                 f"(docs/results.md); a checkpoint trained with it needs an earlier atlas")
        self.with_variance = bool(with_variance)
        self.ray_tsdf = bool(ray_tsdf)
        if self.ray_tsdf and not self.with_variance:
            raise ValueError("mean accumulator: ray_tsdf=true needs with_variance=true (its cost is the variance)")
        if int(ray_width) < 1 or int(ray_width) != ray_width:
            raise ValueError(f"ray_width must be an integer >= 1, got {ray_width!r}")
        self.ray_width = int(ray_width)
        self.ray_min_views = float(ray_min_views)
        self.ray_trunc_vox = float(ray_trunc_vox)
        self.ray_max_depth_m = float(ray_max_depth_m)
        self._ray_K: list = []
        self._ray_P: list = []
        self._ray_hw: Optional[Tuple[int, int]] = None
        self._feature_channels: Optional[int] = None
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
        return int(in_channels) * (2 if self.with_variance else 1) + 2 * int(self.ray_tsdf)

    def prior_channels(self, in_channels: int) -> Optional[slice]:
        """With ``ray_tsdf``: the two ray channels (TSDF, confidence), after the means and variances."""
        if not self.ray_tsdf:
            return None
        start = 2 * int(in_channels)
        return slice(start, start + 2)

    def reset(self, grid: VoxelGrid, device=None) -> None:
        """Start a new, empty volume on ``grid`` (device: given, else that of the first features)."""
        self.grid = grid
        self.device = torch.device(device) if device is not None else None
        self._sum = None
        self._count = None
        self._ray_K, self._ray_P, self._ray_hw = [], [], None

    def add(self, features: Tensor, intrinsics: Tensor, cam_to_world: Tensor) -> None:
        """Accumulate ``T`` frames: features (T, C, h, w), K (T, 3, 3) of the map, cam_to_world (T, 4, 4)."""
        if self.grid is None:
            raise RuntimeError("MeanAccumulator.add called before reset(grid)")
        if self.device is None:
            self.device = features.device
        features = features.to(self.device)
        self._feature_channels = int(features.shape[1])
        if self.ray_tsdf:
            h, w = (int(n) for n in features.shape[-2:])
            rw = min(w, self.ray_width)  # rays per row: ray_width, at most the feature map's own
            hw = (max(1, round(h * rw / w)), rw)
            if self._ray_hw is not None and self._ray_hw != hw:
                raise ValueError(f"features of {h}x{w} after frames of another size (ray_tsdf needs one size)")
            self._ray_hw = hw
            K = scale_intrinsics(intrinsics.detach().to(self.device, torch.float32), hw[1] / w, hw[0] / h)
            self._ray_K.append(K)
            self._ray_P.append(cam_to_world.detach().to(self.device, torch.float32))
        if self.with_variance:
            features = torch.cat([features, features.float().square()], dim=1)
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

    def result(self) -> Tuple[Tensor, Tensor]:
        """``(volume (C, X, Y, Z) mean feature, 0 where unseen; weight (1, X, Y, Z) frame count)``."""
        if self._sum is None or self._count is None:
            raise RuntimeError("MeanAccumulator.result called before any add() (the channel count is unknown)")
        if torch.is_grad_enabled() and self._sum.requires_grad:
            volume = (self._sum / self._count.clamp(min=1)).contiguous()
        else:  # straight into a contiguous tensor: one full-size allocation, not two
            volume = torch.empty(self._sum.shape, dtype=torch.float32, device=self._sum.device)
            torch.div(self._sum, self._count.clamp(min=1), out=volume)
        if self.with_variance:
            c = volume.shape[0] // 2
            mean, mean_sq = volume[:c], volume[c:]
            volume = torch.cat([mean, (mean_sq - mean.square()).clamp(min=0)], dim=0)
            if self.ray_tsdf:
                volume = torch.cat([volume, self._ray_channels(volume[c:c + self._feature_channels])], dim=0)
        return volume, self._count.clone()

    def _ray_channels(self, variance: Tensor) -> Tensor:
        """``(2, X, Y, Z)``: the TSDF fused from the per-ray least-variance depths (0 unreached), its confidence."""
        with torch.no_grad():
            cost = variance.detach().float().sum(0)
            K = torch.cat(self._ray_K)
            P = torch.cat(self._ray_P)
            tsdf, w = ray_cost_tsdf(cost, self._count[0].detach(), self.grid, K, P, self._ray_hw,
                                    min_views=self.ray_min_views, trunc_vox=self.ray_trunc_vox,
                                    max_depth_m=self.ray_max_depth_m)
            tsdf = torch.where(w > 0, tsdf, torch.zeros_like(tsdf))
            return torch.stack([tsdf, w / (w + 2.0)], 0).to(variance.device)

    def take_result(self) -> Tuple[Tensor, Tensor]:
        """:meth:`result` without a copy, for inference: the mean is computed in the sum's own storage.

        Returns ``(volume (C, X, Y, Z), weight (1, X, Y, Z))`` like
        :meth:`result`, but ``volume`` is a channels-last view (strides of an
        ``(X, Y, Z, C)`` tensor, not contiguous) and the accumulator is emptied
        (call :meth:`reset` before adding again). Peak memory is one volume
        instead of two. Under autograd, or with ``with_variance``, it is
        :meth:`result` followed by emptying.
        """
        if self._sum is None or self._count is None:
            raise RuntimeError("MeanAccumulator.take_result called before any add() (the channel count is unknown)")
        if self.with_variance or (torch.is_grad_enabled() and self._sum.requires_grad):
            out = self.result()
        else:
            volume = self._sum.div_(self._count.clamp(min=1))
            out = (volume, self._count)
        self._sum = None
        self._count = None
        return out

    def extra_repr(self) -> str:
        return (f"sampling={self.sampling!r}, chunk_frames={self.chunk_frames}, with_variance={self.with_variance}, "
                f"ray_tsdf={self.ray_tsdf}")
