"""Learned placement of features along the camera rays (``accumulator=ray_placement``).

The ``mean`` accumulator spreads a pixel's feature over every voxel of its
ray. Here a small 2D head on the backbone features predicts, per pixel, a
distribution over ``num_bins`` depth bins, and a voxel at camera depth ``z``
receives its pixel's feature with the weight

``w = num_bins * p(z)``,   ``p(z) = (1 - a) p[i] + a p[i + 1]``

where ``p`` is the pixel's bin distribution (softmax over bins, summing to 1)
and ``z`` falls between the bin centres ``i`` and ``i + 1`` at fraction ``a``
(linear in ``log z``). Depths outside the first / last centre take the edge
bin. The factor ``num_bins`` makes a uniform distribution weigh 1 everywhere,
so that with uniform ``p`` this accumulator is exactly ``mean``.

Over frames the volume keeps the weighted running mean

``V = sum_t w_t f_t / max(sum_t w_t, eps)``    (0 where no weight arrived)

and one extra channel, ``log(1 + sum_t w_t / max(count, 1))`` (the average
placement weight of the frames that saw the voxel, 0 where unseen, log(2) for
uniform placement), is appended for the decoder: ``out_channels =
in_channels + 1``. ``result()``'s ``weight`` is the number of frames that
saw each voxel, as for every accumulator.

Conventions: bin centres are log-spaced over ``[min_depth_m, max_depth_m]``
(metres, along the camera z axis, OpenCV camera); a voxel is seen by a frame
when its centre projects inside the feature map with ``z > 0`` and takes the
nearest pixel's feature and distribution (the ``mean`` accumulator's rule).

The head's last layer starts at zero, so an untrained model places features
uniformly (it starts as ``mean``); it is trained end to end by the losses on
the decoded volume, and optionally by a depth loss: with
``depth_loss=true`` and per-frame ground-truth depth in the batch (key
``depths``, ``(B, T, H, W)`` metres, 0 = invalid; the scene datasets load it
with ``load_depth=true``), the cross-entropy of each pixel's distribution
against its true depth (split between the two nearest bins) is added to the
losses as ``ray_placement/depth`` times ``depth_loss_weight``.

Memory: the weighted sum and the weight sum are updated in place under
:func:`torch.no_grad` (memory depends on the grid only); under autograd a
custom function recomputes the (voxel, pixel) pairs in its backward, so
training memory does not grow with the number of pairs either.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterator

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from atlas.geometry.backproject import feature_pixels, iter_voxels_in_view
from atlas.geometry.grid import VoxelGrid
from atlas.geometry.projection import pixel_index
from atlas.accumulators.base import ACCUMULATORS, VolumeResult

__all__ = ["RayPlacementAccumulator", "bin_centres", "depth_to_bin_position", "weighted_backproject"]


def bin_centres(num_bins: int, min_depth_m: float, max_depth_m: float) -> Tensor:
    """``(num_bins,)`` float64 depth-bin centres in metres, log-spaced from ``min_depth_m`` to ``max_depth_m``."""
    if num_bins < 2:
        raise ValueError(f"num_bins must be >= 2, got {num_bins}")
    if not 0 < min_depth_m < max_depth_m:
        raise ValueError(f"need 0 < min_depth_m ({min_depth_m}) < max_depth_m ({max_depth_m})")
    return torch.logspace(math.log10(min_depth_m), math.log10(max_depth_m), num_bins, dtype=torch.float64)


def depth_to_bin_position(z: Tensor, num_bins: int, min_depth_m: float, max_depth_m: float) -> Tensor:
    """Continuous bin position ``t`` in ``[0, num_bins - 1]`` of depths ``z`` (metres), linear in ``log z``.

    ``t = (log z - log min) / (log max - log min) * (num_bins - 1)``, clamped to
    the bin range (depths beyond the first / last centre take the edge bin).
    Non-positive depths map to bin 0.
    """
    lo, hi = math.log(min_depth_m), math.log(max_depth_m)
    logz = torch.log(z.clamp(min=min_depth_m * 1e-3))
    return ((logz - lo) * ((num_bins - 1) / (hi - lo))).clamp(0, num_bins - 1)


class _Pairs:
    """(voxel, pixel) pairs of a group of frames: linear voxel index, flat pixel index, bin position."""

    __slots__ = ("a", "i0", "i1", "pix", "t", "vox")

    def __init__(self, vox: Tensor, pix: Tensor, t: Tensor, n: int) -> None:
        self.vox, self.pix, self.t = vox, pix, t
        self.i0 = t.floor().long().clamp_(0, n - 1)
        self.i1 = (self.i0 + 1).clamp_(max=n - 1)
        self.a = t - self.i0.to(t.dtype)


def _iter_pairs(intrinsics: Tensor, cam_to_world: Tensor, h: int, w: int, grid: VoxelGrid, device,
                bins: tuple[int, float, float], max_elements: int) -> Iterator[_Pairs]:
    """The pairs of the ``mean`` accumulator's back-projection (:func:`~atlas.geometry.backproject.iter_voxels_in_view`,
    nearest pixel :func:`~atlas.geometry.projection.pixel_index`), with each voxel's depth-bin position."""
    n, dmin, dmax = bins
    for frame, vox, u, v, z in iter_voxels_in_view(intrinsics, cam_to_world, h, w, grid, device=device,
                                                   max_elements=max_elements):
        if vox.numel() == 0:
            continue
        yield _Pairs(vox, pixel_index(u, v, h, w, frame), depth_to_bin_position(z, n, dmin, dmax), n)


def _pair_weights(probs_pix: Tensor, pairs: _Pairs) -> Tensor:
    n = probs_pix.shape[1]
    flat = probs_pix.reshape(-1)
    a = pairs.a.to(probs_pix.dtype)
    return n * ((1 - a) * flat.index_select(0, pairs.pix * n + pairs.i0) + a * flat.index_select(0, pairs.pix * n + pairs.i1))


def _scatter(sum_out: Tensor, wsum_out: Tensor, count_out: Tensor | None, feat_pix: Tensor, probs_pix: Tensor,
             pairs: _Pairs) -> None:
    w = _pair_weights(probs_pix, pairs)
    vals = feat_pix.index_select(0, pairs.pix) * w[:, None]
    sum_out.index_add_(0, pairs.vox, vals.to(sum_out.dtype))
    wsum_out.index_add_(0, pairs.vox, w.to(wsum_out.dtype))
    if count_out is not None:
        count_out.index_add_(0, pairs.vox, torch.ones_like(w, dtype=count_out.dtype))


class _WeightedBackproject(torch.autograd.Function):
    """``(S, W) = (sum_pairs w f, sum_pairs w)`` per voxel; the backward recomputes the pairs."""

    @staticmethod
    def forward(ctx, features, probs, intrinsics, cam_to_world, grid, bins, max_elements, count):
        _T, C, h, w = features.shape
        N = int(math.prod(grid.dims))
        dt = torch.float64 if features.dtype == torch.float64 else torch.float32
        S = torch.zeros(N, C, dtype=dt, device=features.device)
        W = torch.zeros(N, dtype=dt, device=features.device)
        feat_pix, probs_pix = feature_pixels(features), feature_pixels(probs)
        for pairs in _iter_pairs(intrinsics, cam_to_world, h, w, grid, features.device, bins, max_elements):
            _scatter(S, W, count, feat_pix, probs_pix, pairs)
        ctx.meta = (grid, bins, max_elements, h, w)
        ctx.save_for_backward(features, probs, intrinsics, cam_to_world)
        return S, W

    @staticmethod
    def backward(ctx, grad_S, grad_W):
        features, probs, intrinsics, cam_to_world = ctx.saved_tensors
        grid, bins, max_elements, h, w = ctx.meta
        T, C = features.shape[:2]
        n = probs.shape[1]
        feat_pix, probs_pix = feature_pixels(features), feature_pixels(probs)
        g_feat = torch.zeros_like(feat_pix)
        g_prob = torch.zeros(probs_pix.numel(), dtype=probs.dtype, device=probs.device)
        gS = grad_S.contiguous() if grad_S is not None else None
        gW = grad_W.contiguous() if grad_W is not None else None
        for pairs in _iter_pairs(intrinsics, cam_to_world, h, w, grid, features.device, bins, max_elements):
            wts = _pair_weights(probs_pix, pairs)
            dw = torch.zeros_like(wts)
            if gS is not None:
                gs = gS.index_select(0, pairs.vox).to(feat_pix.dtype)
                g_feat.index_add_(0, pairs.pix, gs * wts[:, None].to(gs.dtype))
                dw = dw + (gs * feat_pix.index_select(0, pairs.pix)).sum(1).to(dw.dtype)
            if gW is not None:
                dw = dw + gW.index_select(0, pairs.vox).to(dw.dtype)
            a = pairs.a.to(dw.dtype)
            g_prob.index_add_(0, pairs.pix * n + pairs.i0, n * (1 - a) * dw)
            g_prob.index_add_(0, pairs.pix * n + pairs.i1, n * a * dw)
        g_features = g_feat.view(T, h, w, C).permute(0, 3, 1, 2) if ctx.needs_input_grad[0] else None
        g_probs = g_prob.view(T, h, w, n).permute(0, 3, 1, 2) if ctx.needs_input_grad[1] else None
        return g_features, g_probs, None, None, None, None, None, None


def weighted_backproject(features: Tensor, probs: Tensor, intrinsics: Tensor, cam_to_world: Tensor, grid: VoxelGrid,
                         min_depth_m: float, max_depth_m: float, count: Tensor | None = None,
                         max_elements: int = 1 << 21) -> tuple[Tensor, Tensor]:
    """Back-project ``T`` feature maps weighted by their depth-bin distributions.

    Args:
        features: ``(T, C, h, w)`` feature maps.
        probs: ``(T, num_bins, h, w)`` per-pixel bin probabilities (each pixel sums to 1).
        intrinsics: ``(T, 3, 3)`` K of the feature map; cam_to_world: ``(T, 4, 4)`` OpenCV camera to world, metres.
        grid: voxel grid (voxel centre = origin + size * ijk).
        min_depth_m, max_depth_m: first and last bin centre (log-spaced bins).
        count: optional ``(X*Y*Z,)`` float tensor, incremented in place by the number of frames seeing each voxel.
        max_elements: frustum-box voxels evaluated at once (temporary memory).

    Returns:
        ``(S (X*Y*Z, C), W (X*Y*Z,))``: per voxel, ``sum_t w_t f_t`` and ``sum_t w_t``
        (float32, or float64 for float64 features), differentiable w.r.t.
        ``features`` and ``probs`` when grad mode is on.
    """
    if features.dim() != 4 or probs.dim() != 4 or features.shape[0] != probs.shape[0] or features.shape[2:] != probs.shape[2:]:
        raise ValueError(f"features (T, C, h, w) and probs (T, bins, h, w) disagree: {tuple(features.shape)} vs {tuple(probs.shape)}")
    T = features.shape[0]
    device = features.device
    K = torch.as_tensor(intrinsics, device=device).reshape(-1, 3, 3).to(torch.float64)
    P = torch.as_tensor(cam_to_world, device=device).reshape(-1, 4, 4).to(torch.float64)
    if K.shape[0] != T or P.shape[0] != T:
        raise ValueError(f"weighted_backproject: {T} feature maps but {K.shape[0]} intrinsics and {P.shape[0]} poses")
    probs = probs.to(features.dtype if features.dtype == torch.float64 else torch.float32)
    bins = (int(probs.shape[1]), float(min_depth_m), float(max_depth_m))
    return _WeightedBackproject.apply(features, probs, K, P, grid, bins, int(max_elements), count)


class _DepthHead(nn.Module):
    """Per-pixel depth-bin logits from 2D features: 3x3 conv, ReLU, 1x1 conv (the last one starts at zero)."""

    def __init__(self, in_channels: int, hidden: int, num_bins: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, hidden, 3, padding=1)
        self.conv2 = nn.Conv2d(hidden, num_bins, 1)
        nn.init.zeros_(self.conv2.weight)
        nn.init.zeros_(self.conv2.bias)

    def forward(self, x: Tensor) -> Tensor:
        return self.conv2(F.relu(self.conv1(x)))


@ACCUMULATORS.register("ray_placement")
class RayPlacementAccumulator(nn.Module):
    """Weighted running mean of features placed along the rays by a learned depth distribution.

    Args:
        in_channels: backbone feature channels; None builds the depth head on
            the model's first ``out_channels(in_channels)`` call (AtlasModel
            makes it while building, before any weights are loaded).
        num_bins: depth bins (log-spaced centres).
        min_depth_m, max_depth_m: first and last bin centre, metres.
        hidden_channels: width of the depth head.
        eps: smallest weight sum divided by (in units of one uniformly placed frame).
        depth_loss: add the depth cross-entropy when the batch carries ``depths``.
        depth_loss_weight: its factor.
        max_elements: frustum-box voxels evaluated at once.

    Usage is that of every accumulator (:mod:`atlas.accumulators.base`);
    ``add`` also accepts ``depths`` ``(T, H, W)`` metres (0 = invalid) for the
    depth loss, and :meth:`aux_losses` returns (and clears) what was collected.
    """

    #: batch keys the model passes to :meth:`add` (sliced like the frames) when present
    batch_keys = ("depths",)

    def __init__(self, in_channels: int | None = None, num_bins: int = 64, min_depth_m: float = 0.2,
                 max_depth_m: float = 5.0, hidden_channels: int = 32, eps: float = 1e-2, depth_loss: bool = False,
                 depth_loss_weight: float = 0.1, max_elements: int = 1 << 21) -> None:
        super().__init__()
        self.centres = bin_centres(int(num_bins), float(min_depth_m), float(max_depth_m))  # validates
        self.num_bins = int(num_bins)
        self.min_depth_m, self.max_depth_m = float(min_depth_m), float(max_depth_m)
        self.hidden_channels = int(hidden_channels)
        if eps <= 0:
            raise ValueError(f"eps must be > 0, got {eps}")
        self.eps = float(eps)
        self.depth_loss = bool(depth_loss)
        self.depth_loss_weight = float(depth_loss_weight)
        self.max_elements = int(max_elements)
        self.head: _DepthHead | None = None
        self.in_channels: int | None = None
        if in_channels is not None:
            self._build_head(int(in_channels))
        self.grid: VoxelGrid | None = None
        self.device: torch.device | None = None
        self._sum: Tensor | None = None
        self._wsum: Tensor | None = None
        self._count: Tensor | None = None
        self._aux: list[Tensor] = []
        self._warned_no_depth = False
        #: when set (T, num_bins, h, w), used instead of the head's prediction (tests, analysis)
        self.fixed_probs: Tensor | None = None

    def _build_head(self, in_channels: int) -> None:
        if self.head is not None:
            if in_channels != self.in_channels:
                raise ValueError(f"ray_placement: built for {self.in_channels} feature channels, asked for {in_channels}")
            return
        self.in_channels = in_channels
        self.head = _DepthHead(in_channels, self.hidden_channels, self.num_bins)

    def out_channels(self, in_channels: int) -> int:
        """``in_channels + 1`` (the placement weight channel); builds the depth head for ``in_channels``."""
        self._build_head(int(in_channels))
        return int(in_channels) + 1

    # -- the accumulator contract ------------------------------------------
    def reset(self, grid: VoxelGrid, device=None) -> None:
        """Start a new, empty volume on ``grid`` (device: given, else that of the first features)."""
        self.grid = grid
        self.device = torch.device(device) if device is not None else None
        self._sum = self._wsum = self._count = None

    def depth_logits(self, features: Tensor) -> Tensor:
        """``(T, num_bins, h, w)`` float32 bin logits of ``(T, C, h, w)`` features."""
        if self.head is None:
            self._build_head(int(features.shape[1]))
            self.head.to(features.device)
        return self.head(features).float()

    def add(self, features: Tensor, intrinsics: Tensor, cam_to_world: Tensor, depths: Tensor | None = None) -> None:
        """Accumulate ``T`` frames: features (T, C, h, w), K (T, 3, 3) of the map, cam_to_world (T, 4, 4).

        ``depths`` (T, H, W) metres, 0 = invalid: ground truth for the depth loss (used when ``depth_loss``).
        """
        if self.grid is None:
            raise RuntimeError("RayPlacementAccumulator.add called before reset(grid)")
        if self.device is None:
            self.device = features.device
        features = features.to(self.device)
        T, C, h, w = features.shape
        if self.fixed_probs is not None:
            probs = self.fixed_probs.to(self.device, torch.float32)
            if probs.shape != (T, self.num_bins, h, w):
                raise ValueError(f"fixed_probs must be {(T, self.num_bins, h, w)}, got {tuple(probs.shape)}")
            logits = None
        else:
            logits = self.depth_logits(features)
            probs = torch.softmax(logits, dim=1)
        if self.depth_loss and logits is not None and torch.is_grad_enabled():
            if depths is not None:
                self._aux.append(self._depth_ce(logits, depths.to(self.device)))
            elif not self._warned_no_depth:
                self._warned_no_depth = True
                warnings.warn("ray_placement: depth_loss is on but the batch has no 'depths' "
                              "(set data.dataset.load_depth=true); training without it", RuntimeWarning, stacklevel=2)
        X, Y, Z = self.grid.dims
        N = X * Y * Z
        if self._count is None:
            self._count = torch.zeros(N, dtype=torch.float32, device=self.device)
        elif self._sum is not None and self._sum.shape[1] != C:
            raise ValueError(f"features have {C} channels, earlier frames had {self._sum.shape[1]}")
        if torch.is_grad_enabled() and (features.requires_grad or probs.requires_grad):
            S, W = weighted_backproject(features, probs, intrinsics, cam_to_world, self.grid, self.min_depth_m,
                                        self.max_depth_m, count=self._count, max_elements=self.max_elements)
            self._sum = S if self._sum is None else self._sum + S
            self._wsum = W if self._wsum is None else self._wsum + W
            return
        with torch.no_grad():  # in place: memory depends on the grid only
            if self._sum is None:
                self._sum = torch.zeros(N, C, dtype=torch.float32, device=self.device)
                self._wsum = torch.zeros(N, dtype=torch.float32, device=self.device)
            K = torch.as_tensor(intrinsics, device=self.device).reshape(-1, 3, 3).double()
            P = torch.as_tensor(cam_to_world, device=self.device).reshape(-1, 4, 4).double()
            feat_pix, probs_pix = feature_pixels(features.detach().float()), feature_pixels(probs.detach().float())
            bins = (self.num_bins, self.min_depth_m, self.max_depth_m)
            for pairs in _iter_pairs(K, P, h, w, self.grid, self.device, bins, self.max_elements):
                _scatter(self._sum, self._wsum, self._count, feat_pix, probs_pix, pairs)

    def result(self) -> VolumeResult:
        """``features`` (C + 1, X, Y, Z): weighted mean features + placement channel; ``weight`` (1, X, Y, Z):
        frames per voxel; no prior."""
        if self._sum is None or self._wsum is None or self._count is None:
            raise RuntimeError("RayPlacementAccumulator.result called before any add() (the channel count is unknown)")
        X, Y, Z = self.grid.dims
        N, C = self._sum.shape
        wsum = self._wsum.clamp(min=self.eps)
        placement = torch.log1p(self._wsum / self._count.clamp(min=1))
        if torch.is_grad_enabled() and (self._sum.requires_grad or self._wsum.requires_grad):
            mean = self._sum / wsum[:, None]
            volume = torch.cat([mean, placement[:, None]], dim=1).float().t().reshape(C + 1, X, Y, Z).contiguous()
        else:  # written straight into the output: no (N, C) temporaries besides the state
            volume = torch.empty((C + 1, N), dtype=torch.float32, device=self._sum.device)
            torch.div(self._sum.t(), wsum[None], out=volume[:C])
            volume[C] = placement
            volume = volume.view(C + 1, X, Y, Z)
        return VolumeResult(volume, self._count.view(1, X, Y, Z).clone())

    # -- the auxiliary loss --------------------------------------------------
    def _depth_ce(self, logits: Tensor, depths: Tensor) -> Tensor:
        """Mean cross-entropy of (T, bins, h, w) logits against (T, H, W) depths (two-hot between the nearest bins)."""
        T, n, h, w = logits.shape
        d = depths.float().reshape(T, 1, *depths.shape[-2:])
        d = torch.nan_to_num(d, nan=0.0, posinf=0.0, neginf=0.0)
        d = F.interpolate(d, size=(h, w), mode="nearest")[:, 0]  # (T, h, w)
        valid = d > 0
        if not valid.any():
            return logits.sum() * 0.0
        t = depth_to_bin_position(d[valid], n, self.min_depth_m, self.max_depth_m)
        i0 = t.floor().long().clamp(0, n - 1)
        i1 = (i0 + 1).clamp(max=n - 1)
        a = t - i0.float()
        logp = torch.log_softmax(logits, dim=1).permute(0, 2, 3, 1)[valid]  # (V, n)
        ce = -((1 - a) * logp.gather(1, i0[:, None])[:, 0] + a * logp.gather(1, i1[:, None])[:, 0])
        return ce.mean()

    def aux_losses(self) -> dict[str, Tensor]:
        """``{"ray_placement/depth": weight * mean CE}`` over the frames added since the last call (then cleared)."""
        aux, self._aux = self._aux, []
        if not aux:
            return {}
        return {"ray_placement/depth": self.depth_loss_weight * torch.stack(aux).mean()}

    def extra_repr(self) -> str:
        return (f"num_bins={self.num_bins}, depth_m=[{self.min_depth_m}, {self.max_depth_m}], "
                f"depth_loss={self.depth_loss}")
