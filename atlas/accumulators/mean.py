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

Two more options beyond the paper, off by default:

* ``supersample=f`` (integer >= 1): the features are accumulated on the grid
  ``f`` times finer (``f**3`` sub-voxels per voxel, sub-voxel centres at
  ``origin - v/2 + v/(2f) + (v/f) * n``), and each voxel's output stacks the
  values of its ``f**3`` sub-voxels as channels (space-to-depth, channel
  ``c * f**3 + (a * f + b) * f + d`` for sub-voxel ``(a, b, d)``). A surface
  that crosses a voxel off its centre is then still sampled within ``v/f`` of
  it, so the variance cue stays sharp; ``out_channels`` grows ``f**3`` times.
  The returned weight is the largest sub-voxel count.
* ``view_rays=True``: three more feature channels per frame before
  averaging, the unit direction (world frame) of the camera ray through
  each pixel, ``R K^-1 (u, v, 1)`` normalised. Their mean over the frames
  tells a voxel from which side it was seen (the cameras are on the free
  side of a surface), their variance how widely the views spread; colour
  alone cannot tell the two sides of a wall apart.
* ``coverage=True``: one more channel, the fraction of the frames added so
  far that saw the voxel (``weight / frames``, in [0, 1]): which voxels were
  observed at all, independent of how many frames a sequence has.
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


def ray_directions(intrinsics: Tensor, cam_to_world: Tensor, size_hw) -> Tensor:
    """Unit world-frame directions (T, 3, h, w) of the rays through the pixel centres ``(u, v)`` (integers).

    ``intrinsics`` (T, 3, 3) of the (h, w) map, ``cam_to_world`` (T, 4, 4): ``normalise(R K^-1 (u, v, 1))``.
    """
    h, w = int(size_hw[0]), int(size_hw[1])
    K = intrinsics.double()
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float64, device=K.device),
                          torch.arange(w, dtype=torch.float64, device=K.device), indexing="ij")
    pix = torch.stack([u, v, torch.ones_like(u)], 0).reshape(3, -1)  # (3, hw)
    cam = torch.linalg.solve(K, pix.expand(K.shape[0], 3, h * w))  # (T, 3, hw)
    world = cam_to_world[:, :3, :3].double() @ cam
    world = world / world.norm(dim=1, keepdim=True)
    return world.reshape(-1, 3, h, w).float()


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
                 supersample: int = 1, coverage: bool = False, view_rays: bool = False, ray_tsdf: bool = False,
                 ray_width: int = 40, ray_min_views: float = 3.0, ray_trunc_vox: float = 3.0,
                 ray_max_depth_m: float = 3.0) -> None:
        super().__init__()
        self.with_variance = bool(with_variance)
        self.ray_tsdf = bool(ray_tsdf)
        if self.ray_tsdf and not self.with_variance:
            raise ValueError("mean accumulator: ray_tsdf=true needs with_variance=true (its cost is the variance)")
        if self.ray_tsdf and int(supersample) != 1:
            raise ValueError("mean accumulator: ray_tsdf=true works on the voxel grid itself (supersample=1)")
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
        if int(supersample) < 1 or int(supersample) != supersample:
            raise ValueError(f"supersample must be an integer >= 1, got {supersample!r}")
        self.supersample = int(supersample)
        self.coverage = bool(coverage)
        self.view_rays = bool(view_rays)
        self._frames = 0
        if sampling not in SAMPLINGS:
            raise ValueError(f"sampling must be one of {SAMPLINGS}, got {sampling!r}")
        if int(chunk_frames) < 1:
            raise ValueError(f"chunk_frames must be >= 1, got {chunk_frames}")
        self.sampling = sampling
        self.chunk_frames = int(chunk_frames)
        self.grid: Optional[VoxelGrid] = None  # the grid the sums live on (finer with supersample)
        self.out_grid: Optional[VoxelGrid] = None
        self.device: Optional[torch.device] = None
        self._sum: Optional[Tensor] = None
        self._count: Optional[Tensor] = None

    def out_channels(self, in_channels: int) -> int:
        per_frame = int(in_channels) + 3 * int(self.view_rays)
        return (per_frame * (2 if self.with_variance else 1) * self.supersample ** 3 + int(self.coverage)
                + 2 * int(self.ray_tsdf))

    def prior_channels(self, in_channels: int) -> Optional[slice]:
        """With ``ray_tsdf``: the two ray channels (TSDF, confidence), after the means and variances."""
        if not self.ray_tsdf:
            return None
        start = 2 * (int(in_channels) + 3 * int(self.view_rays))
        return slice(start, start + 2)

    @staticmethod
    def fine_grid(grid: VoxelGrid, factor: int) -> VoxelGrid:
        """The grid ``factor`` times finer than ``grid`` over the same voxels (``factor**3`` sub-voxels each)."""
        if factor == 1:
            return grid
        v = grid.voxel_size_m
        origin = tuple(float(o) - v / 2 + v / (2 * factor) for o in grid.origin_m)
        return VoxelGrid(origin, v / factor, tuple(int(d) * factor for d in grid.dims))

    def reset(self, grid: VoxelGrid, device=None) -> None:
        """Start a new, empty volume on ``grid`` (device: given, else that of the first features)."""
        self.out_grid = grid
        self._frames = 0
        grid = self.fine_grid(grid, self.supersample)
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
        if self.view_rays:
            rays = ray_directions(intrinsics.to(self.device), cam_to_world.to(self.device), features.shape[-2:])
            features = torch.cat([features, rays.to(features.dtype)], dim=1)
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
        self._frames += int(features.shape[0])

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
        return self._finish(volume, self._count.clone())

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

    def _finish(self, volume: Tensor, count: Tensor) -> Tuple[Tensor, Tensor]:
        """Space-to-depth of the sub-voxels and the coverage channel (identity with the defaults)."""
        f = self.supersample
        if f > 1:
            X, Y, Z = self.out_grid.dims
            def s2d(v: Tensor) -> Tensor:
                C = v.shape[0]
                v = v.reshape(C, X, f, Y, f, Z, f).permute(0, 2, 4, 6, 1, 3, 5)
                return v.reshape(C * f ** 3, X, Y, Z).contiguous()
            volume = s2d(volume)
            count = s2d(count).amax(dim=0, keepdim=True)
        if self.coverage:
            volume = torch.cat([volume, count / max(self._frames, 1)], dim=0)
        return volume, count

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
        if self.with_variance or self.supersample > 1 or self.coverage or self.view_rays or (
                torch.is_grad_enabled() and self._sum.requires_grad):
            out = self.result()
        else:
            volume = self._sum.div_(self._count.clamp(min=1))
            out = (volume, self._count)
        self._sum = None
        self._count = None
        return out

    def extra_repr(self) -> str:
        return (f"sampling={self.sampling!r}, chunk_frames={self.chunk_frames}, with_variance={self.with_variance}, "
                f"supersample={self.supersample}, coverage={self.coverage}, view_rays={self.view_rays}, "
                f"ray_tsdf={self.ray_tsdf}")
