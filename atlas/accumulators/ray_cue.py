"""The photo-consistency cue as an accumulator of its own (beyond the paper; the CPU recipe's).

Back-projects each frame's features along its rays like the paper's mean
(:mod:`atlas.accumulators.mean`), and keeps, per voxel, what the frames say
about whether a surface is there:

* ``mean`` (C channels): the paper's average feature;
* ``variance`` (C channels): the per-channel variance over the frames
  (``E[f^2] - E[f]^2``). Features that agree across views (a surface seen by
  several cameras) vary little; free space along a ray does not;
* ``ray`` (2 channels): every frame marches its rays (``ray_width`` per image
  row, at most the feature map's width: 40 x 30 for 4:3 images) through the
  variance summed over the channels, takes each ray's depth of least variance,
  and those depths are fused into a TSDF with ``ray_trunc_vox`` /
  ``ray_max_depth_m`` (:mod:`atlas.geometry.ray_cost`). Channel 1 is that TSDF
  (negative in front, 0 where no ray reached the voxel), channel 2 its
  confidence ``w / (w + 2)`` for the ``w`` frames that fused it. No weights,
  no gradient (the cost is detached). It is also the result's TSDF prior
  (``VolumeResult.prior``: a view of these two channels, ``provides_prior``),
  which the TSDF head reads with ``use_prior``.

Pixels without colour (an undistortion border: :mod:`atlas.data.pixel_mask`) may be left out: ``add``'s
``valid`` marks the pixels to use; a voxel's mean, variance and frame count are then over the frames whose
valid pixels saw it, and no ray starts at an invalid pixel. Without ``valid`` (training), every pixel counts.

The channels are stacked in that order, each where its option is on.
``mean`` and ``variance`` may be ``"auto"`` (the config's default): on where
the backbone has weights that train (they must reach the volume to get a
gradient), off for a fixed backbone such as ``census`` or ``colour``, whose
3D CNN then reads the ray cue alone (which transfers from the synthetic rooms
to real captures far better: docs/results.md). The model decides it
(:meth:`bind_backbone`); a part built on its own, never bound, takes
``"auto"`` as off.

Before this part existed its channels were options of ``mean``
(``with_variance``, ``ray_tsdf``, ``ray_*``); :func:`upgrade_config` turns such
a config (an older checkpoint's) into this part's, with the same channels in
the same order.
"""

from __future__ import annotations

from typing import Any, Dict, Mapping, Optional, Tuple, Union

import torch
import torch.nn.functional as F
from torch import Tensor

from atlas.accumulators.base import ACCUMULATORS, Accumulator, VolumeResult
from atlas.accumulators.mean import MeanAccumulator
from atlas.geometry.grid import VoxelGrid
from atlas.geometry.projection import scale_intrinsics
from atlas.geometry.ray_cost import ray_cost_tsdf

__all__ = ["RayCueAccumulator", "frames_confidence", "resize_valid_mask", "upgrade_config"]


def frames_confidence(frames):
    """The prior's confidence ``w / (w + 2)`` for ``w`` frames that fused a voxel (a number or a tensor): 0 for none,
    1/3 for one, toward 1 for many. Reconstruction inverts it to mesh only near the voxels that enough frames' ray
    depths reached (``mesh_prior_min_frames``)."""
    return frames / (frames + 2.0)

#: options of the old ``mean`` that were measured and dropped, with the value that leaves the mean unchanged
DROPPED_OPTIONS = {"supersample": 1, "coverage": False, "view_rays": False}
#: options of this part that left it unmeasured, with their neutral value (checkpoints of the time name them)
DROPPED_CUE_OPTIONS = {"normalise": "none"}
#: the old ``mean`` options that are this part's now, under the same names
MOVED_OPTIONS = ("ray_width", "ray_min_views", "ray_trunc_vox", "ray_max_depth_m")


def upgrade_config(cfg: Mapping[str, Any]) -> Dict[str, Any]:
    """An accumulator config of an older atlas, as this one builds it (any other config: returned as a copy).

    ``ray_cue``'s own ``normalise`` is accepted at ``"none"``. The old ``mean`` carried the cue as options: ``with_variance`` became
    ``ray_cue`` with ``ray: false``, ``with_variance`` + ``ray_tsdf`` became
    ``ray_cue`` (same channels, same order). The dropped options are accepted
    at their neutral values; any other value is refused, naming the option.
    """
    out = dict(cfg)
    dropped = {"mean": DROPPED_OPTIONS, "ray_cue": DROPPED_CUE_OPTIONS}.get(out.get("name"))
    if dropped is None:
        return out
    for key, neutral in dropped.items():
        if key in out:
            value = out.pop(key)
            if value != neutral:
                why = "was measured, did not pay and" if out["name"] == "mean" else "was not measured and"
                raise ValueError(f"{out['name']} accumulator: {key}={value!r} {why} was removed (docs/results.md); "
                                 f"a checkpoint trained with it needs an earlier atlas")
    if out["name"] == "ray_cue":
        return out
    with_variance = bool(out.pop("with_variance", False))
    ray_tsdf = bool(out.pop("ray_tsdf", False))
    moved = {key: out.pop(key) for key in MOVED_OPTIONS if key in out}
    if ray_tsdf and not with_variance:
        raise ValueError("mean accumulator: ray_tsdf=true needs with_variance=true (its cost is the variance)")
    if not with_variance:
        return out  # the paper's mean (the ray_* options mean nothing without the cue)
    out.update(name="ray_cue", mean=True, variance=True, ray=ray_tsdf, **(moved if ray_tsdf else {}))
    return out


@ACCUMULATORS.register("ray_cue")
class RayCueAccumulator(Accumulator):
    """Mean, variance over the frames and the ray-argmin TSDF of the back-projected features.

    Args:
        sampling, chunk_frames: as :class:`~atlas.accumulators.mean.MeanAccumulator`.
        mean: keep the mean features (C channels): true, false or ``"auto"`` (module docstring).
        variance: keep the variance over the frames (C channels): true, false or ``"auto"``.
        ray: keep the ray-argmin TSDF and its confidence (2 channels, the TSDF prior).
        ray_width, ray_min_views, ray_trunc_vox, ray_max_depth_m: the ray march (module docstring).

    At least one of ``mean``, ``variance``, ``ray`` must be on. The variance is
    accumulated whatever ``variance`` says when ``ray`` needs it as its cost.
    """

    fixed = True  # no weights: with a fixed backbone, CPU training computes the volume in the data loader
    #: a batch (or a reconstruction) may give ``valid``: the pixels with colour (:meth:`add`)
    batch_keys = ("valid",)

    def __init__(self, sampling: str = "nearest", chunk_frames: int = 16, mean: Union[bool, str] = "auto",
                 variance: Union[bool, str] = "auto",
                 ray: bool = True, ray_width: int = 40, ray_min_views: float = 3.0,
                 ray_trunc_vox: float = 3.0, ray_max_depth_m: float = 3.0) -> None:
        super().__init__()
        self._asked = {"mean": _auto_or_bool(mean, "mean"), "variance": _auto_or_bool(variance, "variance")}
        self.ray = bool(ray)
        self.bind_backbone(False)  # "auto" is off until the model says the backbone learns
        if int(ray_width) < 1 or int(ray_width) != ray_width:
            raise ValueError(f"ray_width must be an integer >= 1, got {ray_width!r}")
        self.ray_width = int(ray_width)
        self.ray_min_views = float(ray_min_views)
        self.ray_trunc_vox = float(ray_trunc_vox)
        self.ray_max_depth_m = float(ray_max_depth_m)
        # the sum of the features and of their squares: the paper's mean of 2C channels
        self._moments = MeanAccumulator(sampling=sampling, chunk_frames=chunk_frames)
        self._ray_K: list = []
        self._ray_P: list = []
        self._ray_valid: list = []
        self._ray_hw: Optional[Tuple[int, int]] = None
        self._masked: Optional[bool] = None  # whether this volume's frames came with ``valid`` (set by the first add)

    def bind_backbone(self, learned: bool) -> None:
        """Resolve ``"auto"``: keep the mean and variance channels where the backbone's weights train."""
        pick = {k: bool(learned) if v == "auto" else v for k, v in self._asked.items()}
        self.keep_mean, self.keep_variance = pick["mean"], pick["variance"]
        if not (self.keep_mean or self.keep_variance or self.ray):
            raise ValueError("ray_cue accumulator: mean, variance and ray are all off (no channel left)")

    @property
    def sampling(self) -> str:
        return self._moments.sampling

    @property
    def grid(self) -> Optional[VoxelGrid]:
        return self._moments.grid

    def out_channels(self, in_channels: int) -> int:
        c = int(in_channels)
        return c * int(self.keep_mean) + c * int(self.keep_variance) + 2 * int(self.ray)

    @property
    def provides_prior(self) -> bool:  # the declared capability (Accumulator.provides_prior)
        """With ``ray``: the results carry its two channels (TSDF, confidence) as their prior."""
        return self.ray

    def reset(self, grid: VoxelGrid, device=None) -> None:
        """Start a new, empty volume on ``grid`` (device: given, else that of the first features)."""
        self._moments.reset(grid, device)
        self._ray_K, self._ray_P, self._ray_valid, self._ray_hw = [], [], [], None
        self._masked = None

    def add(self, features: Tensor, intrinsics: Tensor, cam_to_world: Tensor, valid: Optional[Tensor] = None) -> None:
        """Accumulate ``T`` frames: features (T, C, h, w), K (T, 3, 3) of the map, cam_to_world (T, 4, 4).

        ``valid``: bool ``(T, H, W)`` or ``(H, W)`` (the same for every frame) at any resolution, True for the
        pixels to use; resized to the feature map (a feature pixel is valid when at least half of the image
        pixels it covers are). None: every pixel. The frames of one volume either all come with it or none do.
        """
        if self._moments.grid is None:
            raise RuntimeError("RayCueAccumulator.add called before reset(grid)")
        masked = valid is not None
        if self._masked is not None and self._masked != masked:
            raise ValueError("RayCueAccumulator: frames with a valid mask and frames without one in the same volume")
        self._masked = masked
        h, w = (int(n) for n in features.shape[-2:])
        m = resize_valid_mask(valid, features.shape[0], (h, w), features.device) if masked else None
        if self.ray:
            rw = min(w, self.ray_width)  # rays per row: ray_width, at most the feature map's own
            hw = (max(1, round(h * rw / w)), rw)
            if self._ray_hw is not None and self._ray_hw != hw:
                raise ValueError(f"features of {h}x{w} after frames of another size (the ray march needs one size)")
            self._ray_hw = hw
            device = self._moments.device or features.device
            self._ray_K.append(scale_intrinsics(intrinsics.detach().to(device, torch.float32), hw[1] / w, hw[0] / h))
            self._ray_P.append(cam_to_world.detach().to(device, torch.float32))
            if masked:
                self._ray_valid.append(resize_valid_mask(m, m.shape[0], hw, device))
        if masked:  # the masked sums and the valid count: mean = sum(f m) / sum(m) (see _channels)
            mf = m[:, None].to(features.dtype)
            self._moments.add(torch.cat([features * mf, features.float().square() * mf, mf.float()], dim=1),
                              intrinsics, cam_to_world)
        else:
            self._moments.add(torch.cat([features, features.float().square()], dim=1), intrinsics, cam_to_world)

    def result(self) -> VolumeResult:
        """``features`` (out_channels, X, Y, Z), 0 where unseen; ``weight`` (1, X, Y, Z) the frame count;
        ``prior`` with ``ray``: the last two feature channels (a view), else None."""
        return self._channels(self._moments.result())

    def take_result(self) -> VolumeResult:
        """:meth:`result` from the mean's own storage (:meth:`MeanAccumulator.take_result`: no copy of the
        moments); the accumulator is empty afterwards (call :meth:`reset` before adding again)."""
        return self._channels(self._moments.take_result())

    def _channels(self, moments: VolumeResult) -> VolumeResult:
        """The kept channels from the mean of the features and of their squares ``(2C, X, Y, Z)``."""
        count = moments.weight
        feats = moments.features
        if self._masked:  # every channel is a mean over all frames in view: divide by the valid share instead
            share = feats[-1:]
            count = (share * count).round()
            feats = torch.where(share > 0, feats[:-1] / share.clamp(min=1e-12), torch.zeros_like(feats[:-1]))
        c = feats.shape[0] // 2
        mean = feats[:c]
        variance = (feats[c:] - mean.square()).clamp(min=0)
        parts = ([mean] if self.keep_mean else []) + ([variance] if self.keep_variance else [])
        if self.ray:
            parts.append(self._ray_channels(variance, count))
        features = torch.cat(parts, dim=0)
        # the ray channels stay in the features (the 3D CNN's input, as checkpoints expect) and are the prior
        return VolumeResult(features, count, features[-2:] if self.ray else None)

    def _ray_channels(self, variance: Tensor, count: Tensor) -> Tensor:
        """``(2, X, Y, Z)``: the TSDF fused from the per-ray least-variance depths (0 unreached), its confidence."""
        with torch.no_grad():
            cost = variance.detach().float().sum(0)
            K = torch.cat(self._ray_K)
            P = torch.cat(self._ray_P)
            valid = torch.cat(self._ray_valid) if self._masked else None
            tsdf, w = ray_cost_tsdf(cost, count[0].detach(), self.grid, K, P, self._ray_hw,
                                    min_views=self.ray_min_views, trunc_vox=self.ray_trunc_vox,
                                    max_depth_m=self.ray_max_depth_m, valid=valid)
            tsdf = torch.where(w > 0, tsdf, torch.zeros_like(tsdf))
            return torch.stack([tsdf, frames_confidence(w)], 0).to(variance.device)

    def extra_repr(self) -> str:
        return (f"sampling={self.sampling!r}, mean={self.keep_mean}, variance={self.keep_variance}, ray={self.ray}, "
                f"ray_width={self.ray_width}")


def resize_valid_mask(valid: Tensor, frames: int, size_hw: Tuple[int, int], device) -> Tensor:
    """``valid`` (``(T, H, W)`` or ``(H, W)``) as bool ``(frames, h, w)`` on ``device``: a pixel of the smaller map
    is valid where at least half of what it covers is (area average), of a larger one where its nearest is."""
    v = torch.as_tensor(valid, device=device)
    if v.dim() == 2:
        v = v[None].expand(frames, -1, -1)
    if v.dim() != 3 or v.shape[0] != frames:
        raise ValueError(f"RayCueAccumulator: valid must be (H, W) or ({frames}, H, W) for {frames} frames, "
                         f"got {tuple(v.shape)}")
    if tuple(v.shape[-2:]) == tuple(size_hw):
        return v.bool()
    x = v.float()[:, None]
    if v.shape[-2] >= size_hw[0] and v.shape[-1] >= size_hw[1]:
        return F.interpolate(x, size=tuple(size_hw), mode="area")[:, 0] >= 0.5
    return F.interpolate(x, size=tuple(size_hw), mode="nearest")[:, 0] >= 0.5


def _auto_or_bool(value: Union[bool, str], key: str) -> Union[bool, str]:
    if isinstance(value, str):
        if value.lower() != "auto":
            raise ValueError(f"ray_cue accumulator: {key} must be true, false or auto, got {value!r}")
        return "auto"
    return bool(value)

