"""Back-projection and the mean accumulator against a naive per-voxel loop."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from geometry_helpers import look_at, small_scene

from atlas.accumulators import ACCUMULATORS
from atlas.accumulators.mean import MeanAccumulator
from atlas.geometry.backproject import SAMPLINGS as SAMPLINGS_ALL
from atlas.geometry import native
from atlas.geometry.backproject import backproject_accumulate, new_feature_sum
from atlas.geometry.grid import VoxelGrid


def _naive(features, Ks, Ps, grid, sampling):
    """Per-voxel, per-frame loop: mean of sampled features, 0 where never seen."""
    F = features.double().numpy()
    T, C, h, w = F.shape
    X, Y, Z = grid.dims
    s = np.zeros((C, X, Y, Z))
    n = np.zeros((1, X, Y, Z))
    for t in range(T):
        w2c = np.linalg.inv(Ps[t])
        for i in range(X):
            for j in range(Y):
                for k in range(Z):
                    p = np.asarray(grid.origin_m) + grid.voxel_size_m * np.array([i, j, k])
                    c = w2c[:3, :3] @ p + w2c[:3, 3]
                    if c[2] <= 0:
                        continue
                    q = Ks[t] @ c
                    u, v = q[0] / q[2], q[1] / q[2]
                    ui, vi = math.floor(u + 0.5), math.floor(v + 0.5)
                    if not (0 <= ui < w and 0 <= vi < h):
                        continue
                    if sampling == "nearest":
                        f = F[t, :, vi, ui]
                    else:
                        u = min(max(u, 0.0), w - 1.0)
                        v = min(max(v, 0.0), h - 1.0)
                        u0, v0 = min(int(math.floor(u)), w - 2), min(int(math.floor(v)), h - 2)
                        a, b = u - u0, v - v0
                        f = (
                            (1 - a) * (1 - b) * F[t, :, v0, u0]
                            + a * (1 - b) * F[t, :, v0, u0 + 1]
                            + (1 - a) * b * F[t, :, v0 + 1, u0]
                            + a * b * F[t, :, v0 + 1, u0 + 1]
                        )
                    s[:, i, j, k] += f
                    n[0, i, j, k] += 1
    return s / np.maximum(n, 1), n


@pytest.mark.parametrize("sampling, path", [("nearest", "native"), ("nearest", "torch"), ("bilinear", "torch")])
def test_matches_naive_loop(monkeypatch, sampling, path):
    """Nearest: the compiled kernel (when it builds) and the PyTorch path; bilinear: PyTorch only."""
    import atlas.geometry.backproject as bp

    if path == "native" and native.kernel() is None:
        pytest.skip("no C compiler: the native kernel is not built")
    monkeypatch.setattr(bp, "_USE_NATIVE", path == "native")
    feats, Ks, Ps, grid = small_scene(seed=4)
    ref_v, ref_n = _naive(feats, Ks.numpy(), Ps.numpy(), grid, sampling)
    with torch.no_grad():
        s, n = backproject_accumulate(feats, Ks, Ps, grid, sampling=sampling)
    assert s.shape == (3, 7, 6, 5) and n.shape == (1, 7, 6, 5)
    assert 0 < (ref_n > 0).mean() < 1  # some voxels seen, some not
    assert np.array_equal(n.numpy(), ref_n)
    vol = (s / n.clamp(min=1)).numpy()
    assert np.allclose(vol, ref_v, atol=1e-5)
    # the accumulator gives the same mean and count
    acc = ACCUMULATORS.build({"name": "mean", "sampling": sampling})
    assert acc.out_channels(3) == 3
    acc.reset(grid)
    with torch.no_grad():
        acc.add(feats, Ks, Ps)
    v2, w2 = acc.result()
    assert v2.is_contiguous() and v2.shape == (3, 7, 6, 5)
    assert np.allclose(v2.numpy(), ref_v, atol=1e-5) and np.array_equal(w2.numpy(), ref_n)


def test_whole_ray_is_filled_and_outside_gets_nothing():
    # identity camera (looks along world +z); 2x2 feature map with 4 distinct constant features
    K = torch.tensor([[[2.0, 0, 0.5], [0, 2.0, 0.5], [0, 0, 1]]], dtype=torch.float64)
    P = torch.eye(4, dtype=torch.float64)[None]
    feats = torch.arange(4, dtype=torch.float32).view(1, 1, 2, 2) + 1  # pixel (u, v) -> 1 + 2v + u
    grid = VoxelGrid((-1.0537, -1.0461, -1.0), 0.1, (22, 22, 31))  # z from -1 to 2; offsets avoid pixel-border ties
    with torch.no_grad():
        s, n = backproject_accumulate(feats, K, P, grid)
    c = grid.voxel_centres(dtype=torch.float64)
    x, y, z = c[..., 0], c[..., 1], c[..., 2]
    u, v = 2 * x / z + 0.5, 2 * y / z + 0.5
    inside = (z > 0) & (u >= -0.5) & (u < 1.5) & (v >= -0.5) & (v < 1.5)
    assert torch.equal(n[0] > 0, inside)
    assert (s[0][~inside] == 0).all() and (n[0][z <= 0] == 0).all()  # behind the camera: nothing
    exp = 1 + 2 * torch.floor(v + 0.5) + torch.floor(u + 0.5)
    assert torch.equal(s[0][inside], exp[inside].float())
    # the whole ray is filled: the column at x, y ~ 0.05 m projects inside for every z > 0.11 m, near or far
    col = n[0, 11, 11]
    assert (col[z[11, 11] > 0.15] == 1).all() and (s[0, 11, 11][z[11, 11] > 0.15] == 4).all()


def test_gradient_flows_and_matches_linear_map():
    feats, Ks, Ps, grid = small_scene(T=3, seed=2)
    for sampling in ("nearest", "bilinear"):
        f = feats.clone().requires_grad_(True)
        s, n = backproject_accumulate(f, Ks, Ps, grid, sampling=sampling)
        assert s.requires_grad
        wvol = torch.randn(s.shape, generator=torch.Generator().manual_seed(5))
        (s * wvol).sum().backward()
        # the map is linear: <B f, w> = <f, B^T w>; check B^T w by finite differences along a random direction
        dirn = torch.randn(f.shape, generator=torch.Generator().manual_seed(6))
        with torch.no_grad():
            s2, _ = backproject_accumulate(feats + dirn, Ks, Ps, grid, sampling=sampling)
            s1, _ = backproject_accumulate(feats, Ks, Ps, grid, sampling=sampling)
        lhs = ((s2 - s1) * wvol).sum()
        rhs = (f.grad * dirn).sum()
        assert f.grad.abs().sum() > 0
        assert torch.allclose(lhs, rhs, rtol=1e-4, atol=1e-3)
    # torch.autograd.gradcheck on a tiny problem (double precision)
    f = feats[:2, :2].double().requires_grad_(True)

    def fn(x):
        base = new_feature_sum(2, grid, dtype=torch.float64)
        return backproject_accumulate(x, Ks[:2], Ps[:2], grid, base, sampling="bilinear")[0]

    assert torch.autograd.gradcheck(fn, (f,), eps=1e-6, atol=1e-5, fast_mode=True)


def test_accumulator_gradient_through_mean():
    feats, Ks, Ps, grid = small_scene(T=4, seed=3)
    f = feats.clone().requires_grad_(True)
    acc = MeanAccumulator(chunk_frames=2)
    acc.reset(grid)
    acc.add(f[:2], Ks[:2], Ps[:2])
    acc.add(f[2:], Ks[2:], Ps[2:])
    vol, wt = acc.result()
    vol.sum().backward()
    # d(sum of means)/d feature = number of voxels whose nearest pixel it is, each divided by that voxel's count
    ref_v, ref_n = _naive(feats, Ks.numpy(), Ps.numpy(), grid, "nearest")
    assert np.allclose(vol.detach().numpy(), ref_v, atol=1e-5)
    assert f.grad is not None and f.grad.abs().sum() > 0
    # total gradient = number of voxels seen at least once, per channel
    assert torch.allclose(f.grad.sum(dim=(0, 2, 3)), torch.full((3,), float((ref_n > 0).sum())), rtol=1e-5)


def test_in_place_chunked_equals_one_shot():
    feats, Ks, Ps, grid = small_scene(T=7, seed=4)
    with torch.no_grad():
        s1, n1 = backproject_accumulate(feats, Ks, Ps, grid, sampling="bilinear")
        s = new_feature_sum(3, grid)
        n = torch.zeros(1, *grid.dims)
        s_id, n_id = s.data_ptr(), n.data_ptr()
        for a, b in [(0, 2), (2, 3), (3, 7)]:
            s_out, n_out = backproject_accumulate(feats[a:b], Ks[a:b], Ps[a:b], grid, s, n, sampling="bilinear", chunk_frames=1, max_elements=30)
            assert s_out is s and n_out is n  # in place
        assert s.data_ptr() == s_id and n.data_ptr() == n_id
        assert not s.requires_grad and s.grad_fn is None
    assert torch.allclose(s, s1, atol=1e-5) and torch.equal(n, n1)
    # a standard-layout (C, X, Y, Z) sum is also updated in place and correctly
    with torch.no_grad():
        s3 = torch.zeros(3, *grid.dims)
        n3 = torch.zeros(1, *grid.dims)
        backproject_accumulate(feats, Ks, Ps, grid, s3, n3, sampling="bilinear")
    assert torch.allclose(s3, s1, atol=1e-5) and torch.equal(n3, n1)
    # the accumulator under no_grad keeps no graph even when features require grad
    acc = MeanAccumulator(sampling="bilinear", chunk_frames=3)
    acc.reset(grid)
    f = feats.clone().requires_grad_(True)
    with torch.no_grad():
        for t in range(7):
            acc.add(f[t : t + 1], Ks[t : t + 1], Ps[t : t + 1])
    v, w = acc.result()
    assert v.grad_fn is None and torch.equal(w, n1)
    assert torch.allclose(v, s1 / n1.clamp(min=1), atol=1e-5)


@pytest.mark.parametrize("columns", [True, False])
def test_touches_only_frustum_box(monkeypatch, columns):
    # a camera looking at one corner of a large grid must be cheap and leave the rest at 0
    import atlas.geometry.backproject as bp
    import atlas.geometry.projection as pj

    grid = VoxelGrid((0.0, 0.0, 0.0), 0.04, (100, 100, 50))
    K = torch.tensor([[[40.0, 0, 3.5], [0, 40.0, 2.5], [0, 0, 1]]], dtype=torch.float64)  # narrow view
    P = torch.tensor(look_at([-0.5, 0.3, 1.0], [0.0, 0.3, 1.0]))[None]  # along +x near one side
    feats = torch.ones(1, 2, 6, 8)
    seen = []
    monkeypatch.setattr(bp, "_USE_COLUMNS", columns)
    monkeypatch.setattr(bp, "_USE_NATIVE", False)  # the PyTorch candidates (the kernel finds the same intervals in C)
    if columns:  # voxels projected = the columns' candidate intervals
        orig_c = bp._column_intervals

        def spy_c(*a):
            lo, hi = orig_c(*a)
            seen.append(int((hi - lo + 1).clamp(min=0).sum()))
            return lo, hi

        monkeypatch.setattr(bp, "_column_intervals", spy_c)
    else:
        orig = pj._evaluate_group

        def spy(group, bounds, M, dims_max, *a):
            seen.append(len(group) * int(np.prod(dims_max)))
            return orig(group, bounds, M, dims_max, *a)

        monkeypatch.setattr(pj, "_evaluate_group", spy)
    with torch.no_grad():
        s, n = backproject_accumulate(feats, K, P, grid)
    assert n.sum() > 0
    assert seen and sum(seen) < grid.num_voxels / 4  # only the frustum box was visited
    if columns:
        assert sum(seen) < 1.5 * float(n.sum()) + 2 * 100 * 100  # about the voxels in view, not the box


def test_accumulator_errors():
    acc = MeanAccumulator()
    with pytest.raises(RuntimeError):
        acc.result()
    with pytest.raises(ValueError):
        MeanAccumulator(sampling="cubic")


def test_low_precision_features_accumulate_in_float32():
    feats, Ks, Ps, grid = small_scene(seed=4)
    fb = feats.to(torch.bfloat16)
    for sampling in ("nearest", "bilinear"):
        with torch.no_grad():
            s, n = backproject_accumulate(fb, Ks, Ps, grid, sampling=sampling)
            ref, n_ref = backproject_accumulate(fb.float(), Ks, Ps, grid, sampling=sampling)
        assert s.dtype == torch.float32 and torch.equal(n, n_ref)
        assert torch.allclose(s, ref, atol=1e-5)


def test_slabbed_pairs_are_identical(monkeypatch):
    import atlas.geometry.backproject as bp

    feats, Ks, Ps, grid = small_scene(seed=4)
    with torch.no_grad():
        ref = backproject_accumulate(feats, Ks, Ps, grid, sampling="bilinear")
        monkeypatch.setattr(bp, "_MAX_BOX_VOXELS", 7)
        out = backproject_accumulate(feats, Ks, Ps, grid, sampling="bilinear")
    assert torch.equal(out[1], ref[1]) and torch.allclose(out[0], ref[0], atol=1e-5)


def test_variance_option_matches_naive_variance():
    feats, Ks, Ps, grid = small_scene(seed=5)
    mean_ref, n_ref = _naive(feats, Ks.numpy(), Ps.numpy(), grid, "nearest")
    sq_ref, _ = _naive(feats.square(), Ks.numpy(), Ps.numpy(), grid, "nearest")
    var_ref = np.clip(sq_ref - mean_ref**2, 0, None)
    acc = ACCUMULATORS.build({"name": "ray_cue", "mean": True, "variance": True, "ray": False})
    assert acc.out_channels(3) == 6
    acc.reset(grid)
    with torch.no_grad():
        acc.add(feats[:2], Ks[:2], Ps[:2])
        acc.add(feats[2:], Ks[2:], Ps[2:])
    vol, weight = acc.result()
    assert vol.shape == (6, 7, 6, 5) and np.array_equal(weight.numpy(), n_ref)
    assert np.allclose(vol[:3].numpy(), mean_ref, atol=1e-5)
    assert np.allclose(vol[3:].numpy(), var_ref, atol=1e-4)
    seen_once = n_ref[0] == 1
    assert seen_once.any() and np.allclose(vol[3:].numpy()[:, seen_once], 0, atol=1e-5)


# -- the fast paths against the plain ones ---------------------------------------------------------


def _room_cameras(T, grid, seed):
    """Cameras inside and around ``grid`` in all orientations, some axis-aligned (degenerate column slopes)."""
    rng = np.random.default_rng(seed)
    centre = np.asarray(grid.origin_m) + grid.voxel_size_m * (np.asarray(grid.dims) - 1) / 2
    Ps = []
    for t in range(T):
        eye = centre + rng.normal(size=3) * np.asarray(grid.extent_m) * 0.4
        if t % 4 == 0:  # looking exactly along a grid axis
            d = np.zeros(3)
            d[t // 4 % 2] = 1.0
            P = look_at(eye, eye + d)
        elif t % 4 == 1:  # straight down: columns parallel to the optical axis
            P = np.eye(4)
            P[:3, :3] = np.diag([1.0, -1.0, -1.0])
            P[:3, 3] = eye
        else:
            P = look_at(eye, centre + rng.normal(size=3))
        Ps.append(P)
    return torch.tensor(np.stack(Ps))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_column_pairs_identical_to_box_pairs(seed):
    from atlas.geometry.backproject import iter_view_voxels
    from atlas.geometry.projection import iter_frustum_voxels

    grid = VoxelGrid((-0.3, 0.2, -0.1), 0.05, (37, 29, 23))
    T, h, w = 12, 12, 16
    rng = np.random.default_rng(seed)
    Ks = torch.tensor(np.stack([[[rng.uniform(6, 20), 0, rng.uniform(5, 10)], [0, rng.uniform(6, 20), rng.uniform(4, 8)],
                                 [0, 0, 1]] for _ in range(T)]))
    Ps = _room_cameras(T, grid, seed)
    a = list(iter_frustum_voxels(Ks, Ps, h, w, grid, max_elements=5000))
    b = list(iter_view_voxels(Ks, Ps, h, w, grid, max_candidates=777))
    for x, y in zip([torch.cat([p[i] for p in a]) for i in range(5)], [torch.cat([p[i] for p in b]) for i in range(5)]):
        assert torch.equal(x, y)  # same pairs, same order, bit-identical u, v, z
    assert sum(p[1].numel() for p in a) > 1000


def test_fast_paths_equal_plain_paths(monkeypatch):
    import atlas.geometry.backproject as bp

    feats, Ks, Ps, grid = small_scene(T=6, seed=7)
    results = {}
    for name, cols, pieces in [("plain", False, 1 << 30), ("columns", True, 1 << 30), ("pieces", True, 3)]:
        monkeypatch.setattr(bp, "_USE_COLUMNS", cols)
        monkeypatch.setattr(bp, "_SCATTER_PAIRS", pieces)
        with torch.no_grad():
            results[name] = [backproject_accumulate(feats, Ks, Ps, grid, sampling=s) for s in SAMPLINGS_ALL]
        f = feats.clone().requires_grad_(True)
        out, _ = backproject_accumulate(f, Ks, Ps, grid)
        out.square().sum().backward()
        results[name].append((out.detach(), f.grad))
    for name in ("columns", "pieces"):
        for (s0, n0), (s1, n1) in zip(results["plain"], results[name]):
            assert torch.equal(n0, n1) and torch.allclose(s0, s1, atol=1e-6)


def test_take_result_equals_result_without_a_copy():
    feats, Ks, Ps, grid = small_scene(T=5, seed=8)
    acc = MeanAccumulator()
    with torch.no_grad():
        acc.reset(grid)
        acc.add(feats, Ks, Ps)
        ref_v, ref_w = acc.result()
        ptr = acc._sum.data_ptr()
        v, w = acc.take_result()
    assert v.data_ptr() == ptr  # computed in place
    assert torch.allclose(v, ref_v, atol=1e-6) and torch.equal(w, ref_w)
    assert acc._sum is None
    with pytest.raises(RuntimeError):
        acc.take_result()
    # the cue's take_result is its result(), after which it is empty
    acc = ACCUMULATORS.build({"name": "ray_cue", "mean": True, "variance": True, "ray": False})
    acc.reset(grid)
    with torch.no_grad():
        acc.add(feats, Ks, Ps)
        ref = acc.result()
        out = acc.take_result()
    # the same division, in the sum's storage
    assert torch.equal(out.features, ref.features) and torch.equal(out.weight, ref.weight) and out.prior is None
    with pytest.raises(RuntimeError):
        acc.result()


@pytest.mark.parametrize("candidates, pieces", [(1 << 18, 1 << 15), (300, 1 << 15), (1000, 2)])
@pytest.mark.parametrize("threads", [1, 2])
def test_fast_paths_identical_to_scatter(monkeypatch, candidates, pieces, threads):
    """CPU nearest no-grad paths (strided block adds, _USE_RUNS; compiled kernel, _USE_NATIVE) == index_add_, bit for bit."""
    import atlas.geometry.backproject as bp

    grid = VoxelGrid((-0.3, 0.2, -0.1), 0.05, (37, 29, 23))
    T, C, h, w = 9, 5, 12, 16
    rng = np.random.default_rng(3)
    Ks = torch.tensor(np.stack([[[rng.uniform(6, 20), 0, rng.uniform(5, 10)], [0, rng.uniform(6, 20), rng.uniform(4, 8)],
                                 [0, 0, 1]] for _ in range(T)]))
    Ps = _room_cameras(T, grid, 3)
    feats = torch.randn(T, C, h, w, generator=torch.Generator().manual_seed(3))
    monkeypatch.setattr(bp, "_CANDIDATES", candidates)
    monkeypatch.setattr(bp, "_SCATTER_PAIRS", pieces)
    results = {}
    paths = ("scatter", "runs", "native") if native.kernel() is not None else ("scatter", "runs")
    monkeypatch.setattr(torch, "get_num_threads", lambda: threads)  # the kernel's thread split
    for path in paths:
        monkeypatch.setattr(bp, "_USE_RUNS", path == "runs")
        monkeypatch.setattr(bp, "_USE_NATIVE", path == "native")
        with torch.no_grad():
            s = new_feature_sum(C, grid)
            s.add_(torch.randn(s.shape, generator=torch.Generator().manual_seed(1)))  # a running sum
            n = torch.zeros(1, *grid.dims)
            backproject_accumulate(feats[:4], Ks[:4], Ps[:4], grid, s, n)  # several calls, several frames each
            backproject_accumulate(feats[4:], Ks[4:], Ps[4:], grid, s, n)
            s2 = torch.zeros(C, *grid.dims)  # standard layout (copied) and a non-contiguous count
            n2 = torch.zeros(*grid.dims, 1).permute(3, 0, 1, 2)
            backproject_accumulate(feats, Ks, Ps, grid, s2, n2)
        results[path] = (s, n, s2, n2)
    for path in paths[1:]:
        for a, b in zip(results["scatter"], results[path]):
            assert torch.equal(a, b), path
    assert int(results["scatter"][1].sum()) > 1000


def test_older_mean_configs_become_the_cue_or_the_mean():
    """Older checkpoints carry the cue as options of mean; supersample, coverage, view_rays were measured and removed."""
    from atlas.accumulators.ray_cue import upgrade_config

    old = {"name": "mean", "sampling": "nearest", "with_variance": True, "supersample": 1, "coverage": False,
           "view_rays": False}
    assert upgrade_config(old) == {"name": "ray_cue", "sampling": "nearest", "mean": True, "variance": True,
                                   "ray": False}
    assert ACCUMULATORS.build(upgrade_config(old)).out_channels(3) == 6
    ray = upgrade_config({"name": "mean", "with_variance": True, "ray_tsdf": True, "ray_width": 12})
    assert ray == {"name": "ray_cue", "mean": True, "variance": True, "ray": True, "ray_width": 12}
    assert upgrade_config({"name": "mean", "with_variance": False, "supersample": 1}) == {"name": "mean"}
    assert upgrade_config({"name": "ray_placement", "num_bins": 8}) == {"name": "ray_placement", "num_bins": 8}
    for key, value in (("supersample", 2), ("coverage", True), ("view_rays", True)):
        with pytest.raises(ValueError, match=f"{key}=.*removed"):
            upgrade_config({"name": "mean", key: value})
    assert upgrade_config({"name": "ray_cue", "normalise": "none", "ray_width": 8}) == {"name": "ray_cue", "ray_width": 8}
    with pytest.raises(ValueError, match="normalise=.*removed"):
        upgrade_config({"name": "ray_cue", "normalise": "frame"})
    with pytest.raises(ValueError, match="needs with_variance"):
        upgrade_config({"name": "mean", "ray_tsdf": True})
    with pytest.raises(TypeError):
        MeanAccumulator(with_variance=True)  # the mean is the paper's: the cue is accumulator=ray_cue
