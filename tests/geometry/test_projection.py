"""Projection helpers: known points, intrinsics scaling, pose inversion, frustum boxes."""

from __future__ import annotations

import numpy as np
import torch

from atlas.geometry.grid import VoxelGrid
from atlas.geometry.projection import (
    frustum_voxel_bounds,
    invert_pose,
    nearest_pixel,
    project_points,
    scale_intrinsics,
    voxel_to_camera_affine,
)

from geometry_helpers import look_at


K0 = torch.tensor([[100.0, 0.0, 50.0], [0.0, 80.0, 40.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


def test_project_known_points_identity_camera():
    pts = torch.tensor([[1.0, 2.0, 4.0], [0.0, 0.0, 2.0], [-1.0, 1.0, -2.0]], dtype=torch.float64)
    uv, z = project_points(pts, K0, torch.eye(4, dtype=torch.float64))
    assert uv.shape == (3, 2) and z.shape == (3,)
    assert torch.allclose(uv[0], torch.tensor([100 * 1 / 4 + 50, 80 * 2 / 4 + 40], dtype=torch.float64))
    assert torch.allclose(uv[1], torch.tensor([50.0, 40.0], dtype=torch.float64))
    assert torch.allclose(z, torch.tensor([4.0, 2.0, -2.0], dtype=torch.float64))


def test_project_world_z_up_camera_and_batch():
    # camera at (0, 0, 1) looking along world +x: camera x (right) = world -y, camera y (down) = world -z
    P = torch.tensor(look_at([0, 0, 1], [5, 0, 1]))
    pts = torch.tensor([[3.0, 0.0, 1.0], [3.0, -0.3, 1.0], [3.0, 0.0, 1.6], [-1.0, 0.0, 1.0]], dtype=torch.float64)
    uv, z = project_points(pts, K0, P)
    assert torch.allclose(z, torch.tensor([3.0, 3.0, 3.0, -1.0], dtype=torch.float64))
    assert torch.allclose(uv[0], torch.tensor([50.0, 40.0], dtype=torch.float64))
    assert torch.allclose(uv[1], torch.tensor([50 + 100 * 0.3 / 3, 40.0], dtype=torch.float64))  # right of centre
    assert torch.allclose(uv[2], torch.tensor([50.0, 40 - 80 * 0.6 / 3], dtype=torch.float64))  # above -> smaller v
    # batched: T cameras, shared or per-camera K
    Ps = torch.stack([torch.eye(4, dtype=torch.float64), P])
    uvb, zb = project_points(pts, K0, Ps)
    assert uvb.shape == (2, 4, 2) and zb.shape == (2, 4)
    assert torch.allclose(uvb[1], uv) and torch.allclose(zb[1], z)
    uvk, _ = project_points(pts, torch.stack([K0, K0]), Ps)
    assert torch.allclose(uvk, uvb)


def test_scale_intrinsics_and_stride():
    K = scale_intrinsics(K0, 0.5, 0.25)
    assert torch.allclose(K, torch.tensor([[50.0, 0, 25.0], [0, 20.0, 10.0], [0, 0, 1]], dtype=torch.float64))
    Ks = scale_intrinsics(torch.stack([K0, K0]), 1 / 4, 1 / 4)  # stride-4 feature map
    assert Ks.shape == (2, 3, 3) and torch.allclose(Ks[1, :2], K0[:2] / 4) and torch.equal(Ks[:, 2], K0[None, 2].repeat(2, 1))
    assert torch.equal(K0[0, 0], torch.tensor(100.0, dtype=torch.float64))  # input untouched


def test_invert_pose():
    P = torch.tensor(look_at([1, 2, 3], [0, 0.5, 0]))
    Pi = invert_pose(P)
    assert torch.allclose(Pi @ P, torch.eye(4, dtype=torch.float64), atol=1e-12)
    assert torch.allclose(invert_pose(torch.stack([P, Pi])), torch.stack([Pi, P]), atol=1e-12)


def test_nearest_pixel_rounds_half_up():
    uv = torch.tensor([[-0.5, 0.49], [2.5, 3.51], [-0.51, 7.0]])
    assert nearest_pixel(uv).tolist() == [[0, 0], [3, 4], [-1, 7]]


def test_voxel_to_camera_affine_matches_projection():
    grid = VoxelGrid((0.3, -1.0, 0.1), 0.07, (5, 6, 7))
    P = torch.tensor(look_at([2, 2, 1.5], [0.5, -0.8, 0.3]))[None]
    M = voxel_to_camera_affine(K0[None], P, grid)[0]
    ijk = torch.stack(torch.meshgrid(*[torch.arange(d) for d in grid.dims], indexing="ij"), -1).reshape(-1, 3).double()
    q = ijk @ M[:, :3].T + M[:, 3]
    uv, z = project_points(grid.voxel_to_world(ijk), K0, P[0])
    assert torch.allclose(q[:, 2], z, atol=1e-9)
    assert torch.allclose(q[:, :2] / q[:, 2:], uv, atol=1e-7)


def _naive_in_frustum(K, P, H, W, grid, z_far=None):
    c = grid.voxel_centres(dtype=torch.float64).reshape(-1, 3)
    uv, z = project_points(c, K, P)
    ok = (z > 0) & (uv[:, 0] >= -0.5) & (uv[:, 0] < W - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < H - 0.5)
    if z_far is not None:
        ok &= z <= z_far
    return ok.reshape(grid.dims)


def test_frustum_bounds_contain_and_are_tight():
    rng = np.random.default_rng(1)
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.1, (20, 16, 10))
    H, W = 30, 40
    K = torch.tensor([[30.0, 0, 19.5], [0, 30.0, 14.5], [0, 0, 1]], dtype=torch.float64)
    n_checked = 0
    for trial in range(40):
        eye = rng.uniform([-1, -1, -0.5], [3, 2.6, 1.5])
        P = torch.tensor(look_at(eye, eye + rng.normal(size=3)))
        z_far = None if trial % 2 else float(rng.uniform(0.5, 3.0))
        b = frustum_voxel_bounds(K[None], P[None], H, W, grid, z_far_m=z_far)[0]
        ok = _naive_in_frustum(K, P, H, W, grid, z_far)
        idx = ok.nonzero()
        if len(idx) == 0:
            continue  # may or may not be empty: only containment matters
        n_checked += 1
        lo, hi = idx.min(0).values.numpy(), idx.max(0).values.numpy()
        assert (b[0] <= lo).all() and (b[1] >= hi).all(), (trial, b, lo, hi)
        # tight: at most one voxel of slack per side (polytope bbox vs voxel centres)
        assert (lo - b[0] <= 1).all() and (b[1] - hi <= 1).all(), (trial, b, lo, hi)
    assert n_checked >= 10


def test_frustum_bounds_empty_when_looking_away():
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.1, (10, 10, 10))
    P = torch.tensor(look_at([-1, 0.5, 0.5], [-2, 0.5, 0.5]))  # outside the grid, facing away
    b = frustum_voxel_bounds(K0[None], P[None], 80, 100, grid)[0]
    assert (b[0] > b[1]).any()
    # a far plane in front of the grid also gives nothing
    P2 = torch.tensor(look_at([-1, 0.5, 0.5], [0, 0.5, 0.5]))
    b2 = frustum_voxel_bounds(K0[None], P2[None], 80, 100, grid, z_far_m=0.5)[0]
    assert (b2[0] > b2[1]).any()
    b3 = frustum_voxel_bounds(K0[None], P2[None], 80, 100, grid)[0]
    assert (b3[0] <= b3[1]).all()


def test_iter_frustum_voxels_matches_whole_grid_reference():
    from atlas.geometry.projection import iter_frustum_voxels

    rng = np.random.default_rng(7)
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.1, (14, 12, 9))
    H, W = 20, 28
    Ks, Ps = [], []
    for _ in range(6):
        eye = rng.uniform([-0.5, -0.5, 0.0], [1.8, 1.6, 1.2])
        Ks.append([[rng.uniform(15, 30), 0, 13.5], [0, rng.uniform(15, 30), 9.5], [0, 0, 1]])
        Ps.append(look_at(eye, eye + rng.normal(size=3)))
    Ks = torch.tensor(Ks, dtype=torch.float64)
    Ps = torch.tensor(np.stack(Ps))
    c = grid.voxel_centres(dtype=torch.float64).reshape(-1, 3)
    ref = []
    for t in range(6):
        uv, z = project_points(c, Ks[t], Ps[t])
        ok = (z > 0) & (uv[:, 0] >= -0.5) & (uv[:, 0] < W - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < H - 0.5)
        idx = ok.nonzero().squeeze(1)
        ref.append((torch.full_like(idx, t), idx, uv[idx, 0], uv[idx, 1], z[idx]))
    ref = [torch.cat(x) for x in zip(*ref)]
    assert 0 < len(ref[0]) < 6 * grid.num_voxels
    for kwargs in ({}, {"max_elements": 50}, {"max_frames": 4}, {"max_frames": 8, "max_elements": 400}):
        got = [torch.cat(x) for x in zip(*iter_frustum_voxels(Ks, Ps, H, W, grid, **kwargs))]
        assert torch.equal(got[0], ref[0]) and torch.equal(got[1], ref[1]), kwargs  # same pairs, same order
        assert got[2].dtype == torch.float32
        for a, b in zip(got[2:], ref[2:]):
            assert torch.allclose(a.double(), b, atol=1e-4)


def test_look_at_is_a_rigid_opencv_camera_looking_at_the_target():
    from atlas.geometry.projection import look_at

    P = look_at([1.0, 2.0, 1.5], [4.0, 2.0, 1.5])
    R = P[:3, :3]
    assert np.allclose(R.T @ R, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
    assert np.allclose(R[:, 2], [1, 0, 0])   # z (forward) towards the target
    assert np.allclose(R[:, 1], [0, 0, -1])  # y (down) is world -Z
    assert np.allclose(P[:3, 3], [1.0, 2.0, 1.5])
