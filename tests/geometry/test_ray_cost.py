"""The ray-argmin cue: trilinear sampling against a naive loop, depths of an analytic plane, the fused TSDF
against fusion of the true depth, and the accumulator's two channels against the functions themselves."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from atlas.accumulators.mean import MeanAccumulator
from atlas.accumulators.ray_cue import RayCueAccumulator
from atlas.geometry import native
from atlas.geometry.fusion import fuse_depth_tsdf
from atlas.geometry.grid import VoxelGrid
from atlas.geometry.ray_cost import ray_argmin_depth, ray_cost_tsdf, sample_volume


def _naive_trilinear(vol: np.ndarray, grid: VoxelGrid, p: np.ndarray) -> float:
    """One trilinear sample; corners outside the grid count as 0 (zero padding)."""
    idx = (p - np.asarray(grid.origin_m)) / grid.voxel_size_m
    i0 = np.floor(idx).astype(int)
    f = idx - i0
    total = 0.0
    for a in (0, 1):
        for b in (0, 1):
            for c in (0, 1):
                i, j, k = i0 + (a, b, c)
                if 0 <= i < vol.shape[0] and 0 <= j < vol.shape[1] and 0 <= k < vol.shape[2]:
                    wgt = (f[0] if a else 1 - f[0]) * (f[1] if b else 1 - f[1]) * (f[2] if c else 1 - f[2])
                    total += wgt * vol[i, j, k]
    return total


def test_sample_volume_matches_naive_trilinear():
    g = torch.Generator().manual_seed(0)
    grid = VoxelGrid((0.1, -0.2, 0.3), 0.05, (5, 6, 7))
    vol = torch.rand((2, 5, 6, 7), generator=g, dtype=torch.float64)
    lo = np.asarray(grid.origin_m) - 0.08
    hi = np.asarray(grid.origin_m) + 0.05 * (np.asarray(grid.dims) - 1) + 0.08  # some points outside
    pts = torch.from_numpy(lo + (hi - lo) * np.random.default_rng(1).random((200, 3)))
    got = sample_volume(vol, grid, pts)
    assert got.shape == (2, 200)
    for n in range(200):
        for ch in range(2):
            want = _naive_trilinear(vol[ch].numpy(), grid, pts[n].numpy())
            assert abs(float(got[ch, n]) - want) < 1e-9


def _plane_setup(x0: float = 1.3):
    """A camera at (0, 0.5, 0.4) looking along world +x at a cost valley on the plane x = x0."""
    grid = VoxelGrid((0.2, 0.0, 0.0), 0.05, (40, 21, 17))  # x 0.2..2.15, y 0..1, z 0..0.8
    X, Y, Z = grid.dims
    xs = grid.origin_m[0] + grid.voxel_size_m * torch.arange(X, dtype=torch.float32)
    cost = ((xs - x0) ** 2)[:, None, None].expand(X, Y, Z).contiguous()
    count = torch.full((X, Y, Z), 10.0)
    # OpenCV camera: z forward = world +x, x right = world -y, y down = world -z
    P = torch.eye(4)
    P[:3, :3] = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    P[:3, 3] = torch.tensor([0.0, 0.5, 0.4])
    K = torch.tensor([[30.0, 0, 7.5], [0, 30.0, 5.5], [0, 0, 1]])  # 16 x 12 pixels, narrow: the rays stay inside
    return grid, cost, count, K[None], P[None], (12, 16), x0


def test_ray_argmin_finds_the_plane():
    grid, cost, count, K, P, hw, x0 = _plane_setup()
    depth, best = ray_argmin_depth(cost, count, grid, K, P, hw, depth_min_m=0.3, depth_max_m=2.0, step_m=0.03)
    assert depth.shape == (1, *hw) and best.shape == (1, *hw)
    # camera z = world x - 0 for this camera: every pixel sees the plane at depth x0
    # within a tenth of a voxel (the parabola is fitted to samples of a trilinear, i.e. piecewise linear, cost)
    assert torch.allclose(depth, torch.full_like(depth, x0), atol=0.005)
    assert torch.isfinite(best).all()


def test_rays_without_enough_views_get_no_depth():
    grid, cost, count, K, P, hw, _ = _plane_setup()
    depth, best = ray_argmin_depth(cost, torch.zeros_like(count), grid, K, P, hw, min_views=3)
    assert (depth == 0).all() and torch.isinf(best).all()


def test_ray_cost_tsdf_equals_fusion_of_the_true_depth():
    grid, cost, count, K, P, hw, x0 = _plane_setup()
    tsdf, w = ray_cost_tsdf(cost, count, grid, K, P, hw, trunc_vox=3.0, max_depth_m=3.0, depth_min_m=0.3,
                            depth_max_m=2.0, step_m=0.03)
    ref, ref_w = fuse_depth_tsdf(torch.full((1, *hw), x0), K, P, grid, trunc_vox=3.0, max_depth_m=3.0)
    assert torch.equal(w, ref_w)
    assert (w > 0).sum() > 100
    assert torch.allclose(tsdf, ref, atol=0.02)
    # negative in front of the plane (free space toward the camera), positive just behind it
    xs = grid.origin_m[0] + grid.voxel_size_m * np.arange(grid.dims[0])
    seen = w > 0
    front = torch.from_numpy(xs < x0 - 0.06)[:, None, None].expand_as(seen) & seen
    behind = torch.from_numpy((xs > x0 + 0.06))[:, None, None].expand_as(seen) & seen
    assert (tsdf[front] < 0).all() and (tsdf[behind] > 0).all()


def _frames_looking_at(grid: VoxelGrid, T: int = 4, seed: int = 0):
    from atlas.geometry.projection import look_at

    rng = np.random.default_rng(seed)
    centre = np.asarray(grid.origin_m) + grid.voxel_size_m * (np.asarray(grid.dims) - 1) / 2
    poses = [look_at(centre + np.array([1.2 * math.cos(a), 1.2 * math.sin(a), 0.3]), centre)
             for a in rng.uniform(0, 2 * math.pi, T)]
    K = torch.tensor([[16.0, 0, 11.5], [0, 16.0, 7.5], [0, 0, 1]]).expand(T, 3, 3).contiguous()
    feats = torch.rand((T, 3, 16, 24), generator=torch.Generator().manual_seed(seed))
    return feats, K, torch.as_tensor(np.stack(poses), dtype=torch.float32)


def test_accumulator_ray_channels_match_the_functions():
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.1, (8, 8, 8))
    feats, K, P = _frames_looking_at(grid)
    acc = RayCueAccumulator(mean=True, variance=True, ray_width=12)
    assert acc.out_channels(3) == 3 * 2 + 2 and acc.provides_prior
    acc.reset(grid)
    acc.add(feats[:2], K[:2], P[:2])
    acc.add(feats[2:], K[2:], P[2:])  # two calls: the rays of every frame are kept
    result = acc.result()
    vol, count = result  # unpacks as (features, weight)
    assert vol.shape == (8, 8, 8, 8) and vol is result.features and count is result.weight
    # the prior is the ray channels, still the last two features (the 3D CNN's input, as checkpoints expect)
    assert result.prior.shape == (2, 8, 8, 8) and torch.equal(result.prior, vol[6:])
    assert result.prior.data_ptr() == vol[6:].data_ptr()  # a view: no second copy

    plain = MeanAccumulator()  # the mean and variance from the paper's mean of the features and their squares
    plain.reset(grid)
    plain.add(torch.cat([feats, feats.square()], 1), K, P)
    moments, pc = plain.result()
    pv = torch.cat([moments[:3], (moments[3:] - moments[:3].square()).clamp(min=0)])
    assert torch.allclose(vol[:6], pv) and torch.equal(count, pc)
    K2 = K.clone()
    K2[:, :2] *= 0.5
    tsdf, w = ray_cost_tsdf(pv[3:].sum(0), pc[0], grid, K2, P, (8, 12))
    assert torch.allclose(vol[6], torch.where(w > 0, tsdf, torch.zeros_like(tsdf)))
    assert torch.allclose(vol[7], w / (w + 2))
    assert float(vol[7].max()) < 1 and float(vol[7].min()) >= 0


def test_accumulator_ray_channels_carry_no_gradient_but_the_rest_does():
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.1, (8, 8, 8))
    feats, K, P = _frames_looking_at(grid, seed=3)
    feats.requires_grad_(True)
    acc = RayCueAccumulator(mean=True, variance=True, ray_width=12)
    acc.reset(grid)
    acc.add(feats, K, P)
    vol, _ = acc.result()
    assert vol.requires_grad
    (ray_grad,) = torch.autograd.grad(vol[6:].sum(), feats, retain_graph=True, allow_unused=True)
    assert ray_grad is None or float(ray_grad.abs().sum()) == 0  # the ray channels depend on no feature
    vol[:6].sum().backward()
    assert feats.grad is not None and float(feats.grad.abs().sum()) > 0


def test_the_cue_keeps_the_channels_it_is_asked_for():
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.1, (8, 8, 8))
    feats, K, P = _frames_looking_at(grid, seed=4)
    full = RayCueAccumulator(mean=True, variance=True, ray_width=12)
    full.reset(grid)
    full.add(feats, K, P)
    ref, ref_count = full.result()
    for mean, variance, ray, take in ((True, True, False, slice(0, 6)), (False, True, True, slice(3, 8)),
                                      (False, False, True, slice(6, 8)), (True, False, False, slice(0, 3))):
        acc = RayCueAccumulator(mean=mean, variance=variance, ray=ray, ray_width=12)
        acc.reset(grid)
        acc.add(feats, K, P)
        result = acc.result()
        vol, count = result.features, result.weight
        assert acc.out_channels(3) == vol.shape[0] == take.stop - take.start
        assert torch.equal(vol, ref[take]) and torch.equal(count, ref_count)
        assert acc.provides_prior == ray and (result.prior is not None) == ray
        if ray:
            assert torch.equal(result.prior, ref[6:8])


def test_the_cue_refuses_what_it_cannot_build():
    with pytest.raises(ValueError, match="all off"):
        RayCueAccumulator(mean=False, variance=False, ray=False)
    with pytest.raises(ValueError, match="ray_width"):
        RayCueAccumulator(ray_width=0)
    with pytest.raises(ValueError, match="true, false or auto"):
        RayCueAccumulator(mean="yes")
    with pytest.raises(ValueError, match="all off"):
        RayCueAccumulator(ray=False)  # "auto" is off until bound to a backbone with weights


def test_auto_keeps_the_features_where_the_backbone_learns():
    """``mean``/``variance: auto``: the ray cue alone for a fixed backbone, the features too for one with weights
    (they must reach the volume to get a gradient); the model binds it once, before the channels are counted."""
    from atlas.model.module import AtlasModel

    acc = RayCueAccumulator()
    assert acc.out_channels(3) == 2 and acc.provides_prior
    acc.bind_backbone(True)
    assert acc.out_channels(3) == 8 and acc.provides_prior
    assert RayCueAccumulator(mean=True).out_channels(3) == 5  # an explicit choice stays
    cfg = {"accumulator": {"name": "ray_cue", "mean": "auto", "variance": "auto"},
           "decoder": {"name": "encoder_decoder", "channels": [8, 16, 32, 64]},
           "heads": {"tsdf": {"use_prior": "auto"}}, "voxel_size_m": 0.08}
    fixed = AtlasModel({**cfg, "backbone": {"name": "census"}})
    assert fixed.accumulator.out_channels(8) == 2 and fixed.decoder.in_channels == 2
    learned = AtlasModel({**cfg, "backbone": {"name": "light_fpn", "width": 8, "fpn_channels": 8, "out_channels": 8}})
    assert learned.accumulator.out_channels(8) == 18 and learned.decoder.in_channels == 18
    assert fixed.cfg["accumulator"]["mean"] == "auto"  # the checkpoint keeps the choice, resolved again on load


def test_a_minimum_where_the_ray_leaves_the_grid_is_no_depth():
    grid, cost, count, K, P, hw, _ = _plane_setup(x0=3.0)  # the valley lies beyond the grid (x <= 2.15)
    depth, best = ray_argmin_depth(cost, count, grid, K, P, hw, depth_min_m=0.3, depth_max_m=4.0, step_m=0.03)
    assert (depth == 0).all() and torch.isinf(best).all()


def _naive_argmin(cost, count, grid, K, P, hw, min_views, z0, z1, step):
    """Every pixel, every sample of the whole [z0, z1] lattice, one at a time: the documented rules."""
    ok = (count >= min_views).double()
    vol = torch.stack([cost.double() * ok, ok], 0)
    zs = np.arange(z0, z1 + 1e-9, step)
    depth = np.zeros(hw)
    Kinv = np.linalg.inv(K.double().numpy())
    R, C = P.double().numpy()[:3, :3], P.double().numpy()[:3, 3]
    for v in range(hw[0]):
        for u in range(hw[1]):
            ray = R @ Kinv @ np.array([u, v, 1.0])
            pts = torch.from_numpy(C[None] + zs[:, None] * ray[None])
            s = sample_volume(vol, grid, pts).numpy()
            c = np.where(s[1] >= 0.5, s[0] / np.maximum(s[1], 0.5), np.inf)
            k = int(np.argmin(c))
            if not np.isfinite(c[k]) or k == 0 or k == len(zs) - 1 or not (np.isfinite(c[k - 1]) and np.isfinite(c[k + 1])):
                continue
            den = c[k - 1] - 2 * c[k] + c[k + 1]
            off = float(np.clip(0.5 * (c[k - 1] - c[k + 1]) / den, -0.5, 0.5)) if den > 1e-12 else 0.0
            depth[v, u] = z0 + step * (k + off)
    return depth


_PATHS = [False, pytest.param(True, marks=pytest.mark.skipif(native.kernel() is None, reason="no C compiler"))]


@pytest.mark.parametrize("use_native", _PATHS)
def test_ray_argmin_matches_a_naive_march_on_random_costs(use_native):
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.1, (10, 9, 8))
    g = torch.Generator().manual_seed(2)
    cost = torch.rand(grid.dims, generator=g)
    count = (torch.rand(grid.dims, generator=g) * 8).floor()  # some voxels below min_views
    feats, K, P = _frames_looking_at(grid, T=3, seed=5)
    K = K.clone()
    K[:, :2] *= 0.25  # 6 x 4 rays
    for t in range(3):
        got, _ = ray_argmin_depth(cost, count, grid, K[t:t + 1], P[t:t + 1], (4, 6), min_views=3,
                                  depth_min_m=0.2, depth_max_m=4.0, step_m=0.05, use_native=use_native)
        want = _naive_argmin(cost, count, grid, K[t], P[t], (4, 6), 3, 0.2, 4.0, 0.05)
        assert (got[0].numpy() > 0).sum() > 0
        assert np.allclose(got[0].numpy(), want, atol=1e-4)


@pytest.mark.skipif(native.kernel() is None, reason="no C compiler")
def test_the_compiled_march_equals_the_pytorch_march():
    """Many frames and rays at once, random costs, rays that leave the grid or meet unseen voxels: the compiled
    kernel (double precision, threads over rays) and the PyTorch path (float32 grid_sample, frame by frame) give
    depth to the same rays, the same depths to 1e-4 m, the same least costs to 1e-4 relative."""
    grid = VoxelGrid((-0.3, 0.2, 0.0), 0.08, (24, 20, 12))
    g = torch.Generator().manual_seed(11)
    cost = torch.rand(grid.dims, generator=g) + 0.1 * torch.linspace(0, 1, 12)
    count = (torch.rand(grid.dims, generator=g) * 9).floor()
    feats, K, P = _frames_looking_at(grid, T=7, seed=4)
    got = ray_argmin_depth(cost, count, grid, K, P, (16, 24), min_views=3, use_native=True)
    want = ray_argmin_depth(cost, count, grid, K, P, (16, 24), min_views=3, use_native=False)
    assert int((want[0] > 0).sum()) > 100
    assert torch.equal(got[0] > 0, want[0] > 0) and torch.equal(torch.isinf(got[1]), torch.isinf(want[1]))
    torch.testing.assert_close(got[0], want[0], rtol=0, atol=1e-4)
    seen = torch.isfinite(want[1])
    torch.testing.assert_close(got[1][seen], want[1][seen], rtol=1e-4, atol=1e-6)
    threads = torch.get_num_threads()  # the thread split does not change a ray's result
    torch.set_num_threads(1 if threads > 1 else 2)
    try:
        one = ray_argmin_depth(cost, count, grid, K, P, (16, 24), min_views=3, use_native=True)
    finally:
        torch.set_num_threads(threads)
    assert torch.equal(one[0], got[0]) and torch.equal(one[1], got[1])
