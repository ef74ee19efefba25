"""TSDF fusion against analytic planes and a naive per-voxel reference loop."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from atlas.geometry import native
from atlas.geometry.fusion import fuse_depth_tsdf, fuse_depth_tsdf_multiscale
from atlas.geometry.grid import VoxelGrid

from geometry_helpers import look_at


def _naive_fusion(depths, Ks, Ps, grid, trunc_vox, max_depth):
    """Per-voxel, per-frame Python loop implementing the documented rules."""
    X, Y, Z = grid.dims
    trunc = trunc_vox * grid.voxel_size_m
    s = np.zeros((X, Y, Z))
    w = np.zeros((X, Y, Z))
    T, H, W = depths.shape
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
                    u = math.floor(q[0] / q[2] + 0.5)
                    v = math.floor(q[1] / q[2] + 0.5)
                    if not (0 <= u < W and 0 <= v < H):
                        continue
                    d = depths[t, v, u]
                    if not (0 < d <= max_depth):
                        continue
                    sdf = c[2] - d
                    if sdf >= trunc:
                        continue
                    s[i, j, k] += np.clip(sdf / trunc, -1, 1)
                    w[i, j, k] += 1
    tsdf = np.ones((X, Y, Z))
    tsdf[w > 0] = s[w > 0] / w[w > 0]
    return tsdf, w


def test_fronto_parallel_plane_analytic():
    # camera at the world origin with R = I (looks along world +z); wide field of view
    H, W = 48, 64
    K = torch.tensor([[20.0, 0, 31.5], [0, 20.0, 23.5], [0, 0, 1]], dtype=torch.float64)
    P = torch.eye(4, dtype=torch.float64)
    d = 1.0  # exactly on voxel centre k = 14 (a zero of the TSDF)
    grid = VoxelGrid((-0.3, -0.3, 0.3), 0.05, (13, 13, 25))  # z from 0.3 to 1.5, all inside the image
    T = 3
    tsdf, w = fuse_depth_tsdf(torch.full((T, H, W), d), K[None].repeat(T, 1, 1), P[None].repeat(T, 1, 1), grid, 3.0, 3.0)
    assert tsdf.shape == (13, 13, 25) and tsdf.dtype == torch.float32 and w.dtype == torch.float32
    z = torch.tensor(grid.origin_m[2] + grid.voxel_size_m * np.arange(25), dtype=torch.float32)
    trunc = 0.15
    sdf = z - d
    updated = sdf < trunc - 1e-4  # k = 17 (sdf == trunc up to rounding) is a tie, checked below
    exp_t = torch.where(updated, torch.clamp(sdf / trunc, -1, 1), torch.ones_like(z))
    exp_w = torch.where(updated, torch.full_like(z, T), torch.zeros_like(z))
    assert torch.allclose(tsdf, exp_t.expand(13, 13, 25), atol=1e-5)
    tie = (sdf - trunc).abs() < 1e-4
    assert tie.sum() == 1
    assert torch.equal(w[..., ~tie], exp_w[~tie].expand(13, 13, 24))
    # the surface voxel is 0, voxels in front are negative (free space)
    k_surf = int(round((d - 0.3) / 0.05))
    assert abs(tsdf[6, 6, k_surf]) < 1e-5 and tsdf[6, 6, k_surf - 1] < 0 and tsdf[6, 6, k_surf + 1] > 0


def _plane_depth(K, P, H, W, p0, n):
    """Analytic depth (camera z) of the plane {x : n.(x - p0) = 0} at every pixel centre."""
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T  # camera, z = 1
    dirs = rays @ P[:3, :3].T
    t = (n @ (p0 - P[:3, 3])) / (dirs @ n)
    return np.where(t > 0, t, 0.0)


def test_tilted_plane_against_analytic_ray_distance():
    H, W = 240, 320
    K = np.array([[250.0, 0, 159.5], [0, 250.0, 119.5], [0, 0, 1]])
    n = np.array([0.3, -0.2, 1.0])
    n /= np.linalg.norm(n)
    p0 = np.array([1.0, 1.0, 0.5])
    P = look_at([1.3, 0.2, 2.2], p0)
    depth = _plane_depth(K, P, H, W, p0, n)
    grid = VoxelGrid((0.4, 0.4, 0.0), 0.04, (30, 30, 25))
    tsdf, w = fuse_depth_tsdf(torch.tensor(depth)[None], torch.tensor(K)[None], torch.tensor(P)[None], grid, 3.0, 5.0)
    trunc = 0.12
    # analytic: camera-z of each voxel minus the plane depth along the voxel's own ray
    c = grid.voxel_centres(dtype=torch.float64).numpy().reshape(-1, 3)
    w2c = np.linalg.inv(P)
    cam = c @ w2c[:3, :3].T + w2c[:3, 3]
    q = cam @ K.T
    uv = q[:, :2] / q[:, 2:3]
    inside = (cam[:, 2] > 0) & (uv[:, 0] >= -0.5) & (uv[:, 0] < W - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < H - 0.5)
    dirs = (cam / cam[:, 2:3]) @ P[:3, :3].T
    d_ray = (n @ (p0 - P[:3, 3])) / (dirs @ n)
    sdf = cam[:, 2] - d_ray
    tsdf = tsdf.numpy().reshape(-1)
    w = w.numpy().reshape(-1)
    sure = inside & (sdf < trunc - 0.01)  # well inside the truncation band: must be updated
    assert sure.sum() > 1000 and (w[sure] == 1).all()
    exp = np.clip(sdf / trunc, -1, 1)
    # nearest-pixel quantisation: depth varies little within half a pixel at 320x240
    assert np.abs(tsdf[sure] - exp[sure]).max() < 0.05
    # sign: voxels on the camera side of the plane are negative (free space)
    perp = (c - p0) @ n  # > 0 on the camera side (the camera is above the plane)
    band = sure & (np.abs(perp) > 0.02)
    assert band.sum() > 100 and (np.sign(tsdf[band]) == -np.sign(perp[band])).all()
    # voxels far behind the plane or outside the frustum are never observed
    gone = ~inside | (sdf > trunc + 0.01)
    assert (w[gone] == 0).all() and (tsdf[gone] == 1).all()


def test_unobserved_voxels_are_one():
    H, W = 24, 32
    K = torch.tensor([[30.0, 0, 15.5], [0, 30.0, 11.5], [0, 0, 1]], dtype=torch.float64)
    P = torch.eye(4, dtype=torch.float64)
    # grid entirely behind the camera (z < 0)
    grid = VoxelGrid((-0.2, -0.2, -1.0), 0.05, (8, 8, 8))
    tsdf, w = fuse_depth_tsdf(torch.full((1, H, W), 1.0), K[None], P[None], grid)
    assert (tsdf == 1).all() and (w == 0).all()
    # all depths invalid (0 or beyond max depth) -> nothing observed
    grid2 = VoxelGrid((-0.2, -0.2, 0.5), 0.05, (8, 8, 8))
    d = torch.zeros(2, H, W)
    d[1] = 4.0
    tsdf, w = fuse_depth_tsdf(d, K[None].repeat(2, 1, 1), P[None].repeat(2, 1, 1), grid2, max_depth_m=3.0)
    assert (tsdf == 1).all() and (w == 0).all()


_PATHS = [False, pytest.param(True, marks=pytest.mark.skipif(native.kernel() is None, reason="no C compiler"))]


def _random_frames(seed: int, T: int, H: int, W: int, grid: VoxelGrid):
    """Cameras around the grid's centre with random K, depths in [0.2, 2] m with invalid (0), too far (3.5)
    and NaN readings; as float64 arrays."""
    rng = np.random.default_rng(seed)
    centre = np.asarray(grid.origin_m) + grid.voxel_size_m * (np.asarray(grid.dims) - 1) / 2
    Ks, Ps, Ds = [], [], []
    for t in range(T):
        K = np.array([[rng.uniform(8, 14), 0, rng.uniform(6, 9)], [0, rng.uniform(8, 14), rng.uniform(4, 7)], [0, 0, 1]])
        eye = centre + rng.normal(size=3) * 0.8
        eye[2] += 0.3
        P = look_at(eye, centre + rng.normal(size=3) * 0.2)
        D = rng.uniform(0.2, 2.0, size=(H, W))
        D[rng.random((H, W)) < 0.15] = 0.0  # invalid
        D[rng.random((H, W)) < 0.1] = 3.5  # beyond max depth
        D[0, 0] = np.nan
        Ks.append(K)
        Ps.append(P)
        Ds.append(D)
    return np.stack(Ks), np.stack(Ps), np.stack(Ds)


@pytest.mark.skipif(native.kernel() is None, reason="no C compiler")
@pytest.mark.parametrize("threads", [1, 2, 5])
def test_the_compiled_fusion_equals_the_pytorch_fusion_bit_for_bit(monkeypatch, threads):
    """The kernel (the back-projection's column intervals, slabs dealt to ``threads`` threads) and the PyTorch
    path (frustum boxes) update the same voxels with the same float32 values in the same frame order: equal
    tensors. Includes a frame with no valid depth and one looking away from the grid."""
    monkeypatch.setattr(torch, "get_num_threads", lambda: threads)
    grid = VoxelGrid((0.1, -0.2, 0.05), 0.08, (14, 12, 9))
    Ks, Ps, Ds = _random_frames(4, 9, 12, 16, grid)
    Ds[3] = 0.0  # no valid depth
    Ps[5] = look_at(np.asarray(grid.origin_m) - 2.0, np.asarray(grid.origin_m) - 5.0)  # looks away
    args = (torch.tensor(Ds), torch.tensor(Ks), torch.tensor(Ps), grid)
    for trunc, far in ((2.0, 3.0), (3.0, 1.5)):
        got = fuse_depth_tsdf(*args, trunc_vox=trunc, max_depth_m=far, use_native=True)
        want = fuse_depth_tsdf(*args, trunc_vox=trunc, max_depth_m=far, use_native=False)
        assert int((want[1] > 0).sum()) > 100
        assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1])


@pytest.mark.parametrize("use_native", _PATHS)
def test_matches_naive_reference_loop(use_native):
    grid = VoxelGrid((0.1, -0.2, 0.05), 0.1, (7, 6, 5))
    Ks, Ps, Ds = _random_frames(0, 6, 12, 16, grid)
    ref_t, ref_w = _naive_fusion(np.nan_to_num(Ds, nan=0.0), Ks, Ps, grid, 2.0, 3.0)
    tsdf, w = fuse_depth_tsdf(torch.tensor(Ds), torch.tensor(Ks), torch.tensor(Ps), grid, trunc_vox=2.0, max_depth_m=3.0,
                              use_native=use_native)
    assert ref_w.sum() > 50  # the test exercises real updates
    assert np.array_equal(w.numpy(), ref_w)
    assert np.allclose(tsdf.numpy(), ref_t, atol=1e-5)


def test_multiscale_uses_per_grid_truncation():
    H, W = 48, 64
    K = torch.tensor([[20.0, 0, 31.5], [0, 20.0, 23.5], [0, 0, 1]], dtype=torch.float64)[None]
    P = torch.eye(4, dtype=torch.float64)[None]
    fine = VoxelGrid((-0.2, -0.2, 0.4), 0.04, (8, 8, 32))
    grids = [fine, fine.downsample(2)]
    out = fuse_depth_tsdf_multiscale(torch.full((1, H, W), 1.0), K, P, grids)
    assert len(out) == 2
    for g, (t, w) in zip(grids, out):
        ref = fuse_depth_tsdf(torch.full((1, H, W), 1.0), K, P, g)
        assert torch.equal(t, ref[0]) and torch.equal(w, ref[1])
        assert t.shape == g.dims
    # a voxel 0.08 m in front of the surface: -0.08/0.12 at 4 cm, -0.08/0.24 at 8 cm
    z_f = 0.4 + 0.04 * np.arange(32)
    k = int(np.argmin(np.abs(z_f - 0.92)))
    assert abs(out[0][0][4, 4, k].item() - (z_f[k] - 1) / 0.12) < 1e-5
    z_c = 0.4 + 0.08 * np.arange(16)
    k = int(np.argmin(np.abs(z_c - 0.88)))
    assert abs(out[1][0][2, 2, k].item() - (z_c[k] - 1) / 0.24) < 1e-5


def test_150_frames_at_preparation_size_equal_the_pytorch_path():
    """150 frames of 320x240 into a 100x100x40 grid (4 cm), the size GT preparation fuses: the compiled kernel
    (where it builds) gives the PyTorch path's TSDF and weights bit for bit. (Its time is a benchmark's:
    ``benchmarks/ray_march.py`` times this case.)"""
    H, W = 240, 320
    K = np.array([[288.0, 0, 159.5], [0, 288.0, 119.5], [0, 0, 1]])
    grid = VoxelGrid((0.02, 0.02, 0.02), 0.04, (100, 100, 40))
    Ps = []
    for i in range(150):
        yaw = 2 * np.pi * i / 150
        eye = np.array([2.0, 2.0, 1.5])
        Ps.append(look_at(eye, eye + [np.cos(yaw), np.sin(yaw), -0.3]))
    D = torch.full((150, H, W), 2.5)
    Ks = torch.tensor(K)[None].repeat(150, 1, 1)
    P = torch.tensor(np.stack(Ps))
    tsdf, w = fuse_depth_tsdf(D, Ks, P, grid, use_native=False)
    assert int((w > 0).sum()) > 10000 and bool((tsdf < 0).any()) and bool((tsdf > 0).any())
    if native.kernel() is None:
        pytest.skip("no C compiler: the PyTorch path alone was run")
    tsdf_n, w_n = fuse_depth_tsdf(D, Ks, P, grid, use_native=True)
    assert torch.equal(tsdf_n, tsdf) and torch.equal(w_n, w)


def test_slabbed_evaluation_is_identical(monkeypatch):
    """Frustum boxes split into small slabs (memory bound) give the same result (the PyTorch path's boxes)."""
    import atlas.geometry.fusion as fusion

    rng = np.random.default_rng(5)
    H, W = 24, 32
    K = torch.tensor([[25.0, 0, 15.5], [0, 25.0, 11.5], [0, 0, 1]], dtype=torch.float64)[None].repeat(3, 1, 1)
    Ps = torch.tensor(np.stack([look_at(rng.uniform(-1, 0, 3) + [0, 0, 1.5], [0.5, 0.5, 0.3]) for _ in range(3)]))
    D = torch.tensor(rng.uniform(0.5, 2.5, (3, H, W)))
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.05, (20, 20, 12))
    ref = fuse_depth_tsdf(D, K, Ps, grid, use_native=False)
    monkeypatch.setattr(fusion, "_MAX_BOX_VOXELS", 3000)
    out = fuse_depth_tsdf(D, K, Ps, grid, use_native=False)
    assert (ref[1] > 0).sum() > 100
    assert torch.equal(out[1], ref[1]) and torch.allclose(out[0], ref[0], atol=1e-6)
