"""Marching cubes on analytic TSDFs."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from atlas.geometry.grid import VoxelGrid
from atlas.geometry.meshing import cells_all_observed, tsdf_to_mesh


def _face_normals(v, f):
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def test_sphere_vertices_on_radius_and_normals_outward():
    grid = VoxelGrid((-0.6, -0.5, 0.3), 0.04, (31, 28, 27))
    c = np.array([0.0, 0.05, 0.82])
    R = 0.4
    trunc = 0.12
    p = grid.voxel_centres(dtype=torch.float64).numpy()
    r = np.linalg.norm(p - c, axis=-1)
    tsdf = np.clip((R - r) / trunc, -1, 1)  # positive inside (behind the surface), negative outside
    v, f = tsdf_to_mesh(tsdf, grid)
    assert v.dtype == np.float64 and f.dtype == np.int64 and v.shape[1] == 3 and f.shape[1] == 3
    assert len(f) > 500
    d = np.linalg.norm(v - c, axis=1)
    assert np.abs(d - R).max() < 0.1 * grid.voxel_size_m
    # faces point out of the object (towards negative TSDF, free space)
    n = _face_normals(v, f)
    cen = v[f].mean(1) - c
    assert (np.sum(n * cen, axis=1) > 0).mean() > 0.99
    # every vertex is referenced
    assert np.array_equal(np.unique(f), np.arange(len(v)))
    # torch input works too
    v2, f2 = tsdf_to_mesh(torch.tensor(tsdf, dtype=torch.float32), grid)
    assert np.allclose(v2, v) and np.array_equal(f2, f)


def test_plane_exact_height_in_world_metres():
    grid = VoxelGrid((1.0, 2.0, -0.5), 0.05, (10, 8, 20))
    z0 = 0.013
    z = grid.voxel_centres(dtype=torch.float64).numpy()[..., 2]
    tsdf = np.clip((z0 - z) / 0.15, -1, 1)  # free space above (negative), solid below
    v, f = tsdf_to_mesh(tsdf, grid)
    assert len(f) > 0
    assert np.allclose(v[:, 2], z0, atol=1e-6)
    assert v[:, 0].min() >= 1.0 - 1e-9 and v[:, 0].max() <= 1.0 + 0.05 * 9 + 1e-9
    assert np.isclose(v[:, 1].min(), 2.0) and np.isclose(v[:, 1].max(), 2.0 + 0.05 * 7)
    assert (_face_normals(v, f)[:, 2] > 0.999).all()  # up, towards the free space
    # level shifts the surface
    v2, _ = tsdf_to_mesh(tsdf, grid, level=0.5)
    assert np.allclose(v2[:, 2], z0 - 0.5 * 0.15, atol=1e-6)


def test_no_crossing_gives_empty_mesh():
    grid = VoxelGrid((0, 0, 0), 0.1, (5, 5, 5))
    for vol in (np.ones((5, 5, 5)), -np.ones((5, 5, 5)), np.zeros((5, 5, 5))):
        v, f = tsdf_to_mesh(vol, grid)
        assert v.shape == (0, 3) and f.shape == (0, 3) and f.dtype == np.int64
    v, f = tsdf_to_mesh(np.ones((5, 5, 1)), VoxelGrid((0, 0, 0), 0.1, (5, 5, 1)))
    assert v.shape == (0, 3)


def test_observed_mask_removes_false_surface():
    # a floor at z0; above it free space (-1) was observed only for x < 0.5 m, the rest is unobserved (+1)
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.05, (20, 10, 16))
    p = grid.voxel_centres(dtype=torch.float64).numpy()
    z0 = 0.2 + 0.01
    tsdf = np.clip((z0 - p[..., 2]) / 0.15, -1, 1)
    observed = (p[..., 2] < z0 + 0.15) | (p[..., 0] < 0.5)  # the floor band everywhere + a seen column region
    observed &= p[..., 2] > z0 - 0.15
    observed |= (p[..., 0] < 0.5) & (p[..., 2] >= z0)
    tsdf = np.where(observed, tsdf, 1.0)
    v_all, f_all = tsdf_to_mesh(tsdf, grid)
    v, f = tsdf_to_mesh(tsdf, grid, observed=observed)
    # without the mask: a false wall where observed free space meets unobserved +1
    assert (np.abs(v_all[:, 2] - z0) > 0.05).any()
    # with it: only the floor remains, everywhere the floor band was observed
    assert len(f) > 0 and np.allclose(v[:, 2], z0, atol=1e-6)
    assert v[:, 0].max() > 0.9 and v[:, 0].min() < 0.05
    # cells are kept only when all 8 corners are observed
    ok = cells_all_observed(observed)
    cell = np.floor(grid.world_to_voxel(v[f].mean(1))).astype(int)
    assert ok[cell[:, 0], cell[:, 1], cell[:, 2]].all()
    assert not tsdf_to_mesh(tsdf, grid, observed=np.zeros_like(observed))[1].size


def test_cells_all_observed():
    o = np.ones((3, 3, 3), bool)
    o[2, 2, 2] = False
    c = cells_all_observed(o)
    assert c.shape == (2, 2, 2) and c.sum() == 7 and not c[1, 1, 1]


def test_dilate_mask_matches_the_manhattan_distance_to_the_nearest_true_voxel():
    from atlas.geometry.meshing import dilate_mask

    rng = np.random.default_rng(3)
    mask = rng.random((7, 6, 5)) < 0.04
    mask[0, 0, 0] = True  # a corner voxel: growth must stop at the grid's faces
    idx = np.argwhere(mask)
    every = np.stack(np.meshgrid(*[np.arange(n) for n in mask.shape], indexing="ij"), -1).reshape(-1, 3)
    dist = np.abs(every[:, None, :] - idx[None, :, :]).sum(-1).min(1).reshape(mask.shape)
    for steps in (0, 1, 2, 3):
        assert np.array_equal(dilate_mask(mask, steps), dist <= steps), steps
    assert dilate_mask(np.zeros((3, 3, 3), bool), 2).sum() == 0
    with pytest.raises(ValueError, match="steps"):
        dilate_mask(mask, -1)
