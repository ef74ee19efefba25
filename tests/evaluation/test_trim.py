"""Trimming removes geometry no camera saw."""

from __future__ import annotations

import numpy as np
import trimesh

from atlas.evaluation.trim import render_depths, trim_mesh
from atlas.geometry.grid import VoxelGrid

from geometry_helpers import look_at


def test_unseen_box_is_removed():
    floor = trimesh.creation.box(extents=(3.0, 2.0, 0.1))
    floor.apply_translation((1.5, 1.0, -0.05))  # top at z = 0
    seen = trimesh.creation.box(extents=(0.4, 0.4, 0.4))
    seen.apply_translation((2.0, 1.0, 0.2))
    unseen = trimesh.creation.box(extents=(0.4, 0.4, 0.4))
    unseen.apply_translation((0.3, 1.0, 0.2))  # behind the cameras
    mesh = trimesh.util.concatenate([floor, seen, unseen])
    H, W = 90, 120
    K = np.array([[80.0, 0, 59.5], [0, 80.0, 44.5], [0, 0, 1]])
    Ps = np.stack([look_at([1.0, y, 1.0], [2.0, 1.0, 0.2]) for y in (0.7, 1.0, 1.3)])
    Ks = np.repeat(K[None], 3, 0)
    d = render_depths(mesh.vertices, mesh.faces, Ks, Ps, H, W)
    assert d.shape == (3, H, W) and (d > 0).mean() > 0.5
    grid = VoxelGrid((0.0, 0.0, -0.3), 0.04, (76, 51, 25))
    v, f = trim_mesh(mesh.vertices, mesh.faces, Ks, Ps, H, W, grid, trunc_vox=3.0, max_depth_m=3.0)
    assert len(f) > 100 and v.dtype == np.float64 and f.dtype == np.int64
    near_unseen = np.all(np.abs(v - [0.3, 1.0, 0.2]) < [0.35, 0.35, 0.35], axis=1) & (v[:, 2] > 0.1)
    assert not near_unseen.any()
    # the visible box's top (z = 0.4) and the floor in view are kept
    top = np.all(np.abs(v[:, :2] - [2.0, 1.0]) < 0.15, axis=1) & (np.abs(v[:, 2] - 0.4) < 0.03)
    assert top.any()
    assert (np.abs(v[:, 2]) < 0.03).sum() > 50
    # an untrimmed re-mesh would contain the unseen box: sanity of the test set-up
    assert (np.all(np.abs(mesh.vertices - [0.3, 1.0, 0.2]) < 0.25, axis=1)).any()


def test_empty_mesh_stays_empty():
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.1, (8, 8, 8))
    v, f = trim_mesh(np.zeros((0, 3)), np.zeros((0, 3), int), np.eye(3)[None], np.eye(4)[None], 10, 10, grid)
    assert v.shape == (0, 3) and f.shape == (0, 3)
