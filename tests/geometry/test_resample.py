"""GT resampling (:func:`atlas.geometry.resample.resample_gt`) equals the plain rule computed the slow way: three
dense ``grid_sample`` passes (nearest tsdf, trilinear tsdf, nearest labels) and a select, bit for bit."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from atlas.geometry import native
from atlas.geometry.grid import VoxelGrid
from atlas.geometry.resample import _grid_sample, _to_sample_coords, resample_gt


def _dense_reference(scene_grid, tsdf, labels, sample_grid, sample_to_world):
    """Nearest everywhere, trilinear where the nearest value is near the surface, 1 / 0 outside: every voxel
    sampled by grid_sample in each of the three ways."""
    tsdf_t = torch.as_tensor(np.asarray(tsdf, dtype=np.float32))
    ijk = _to_sample_coords(scene_grid, sample_grid, sample_to_world)
    dims = torch.tensor(tsdf_t.shape, dtype=ijk.dtype)
    idx = torch.round(ijk)
    inside = ((idx >= 0) & (idx <= dims - 1)).all(-1)
    nearest = torch.where(inside, _grid_sample(tsdf_t, idx, "nearest", 1.0), torch.ones(()))
    linear = _grid_sample(tsdf_t, ijk, "bilinear", 1.0)
    out = torch.where(nearest.abs() < 1, linear, nearest).clamp(-1, 1)
    lab = None
    if labels is not None:
        lab = _grid_sample(torch.as_tensor(labels.astype(np.float32)), idx, "nearest", 0.0).round().long()
        lab = torch.where(inside, lab, torch.zeros_like(lab))
    return out, lab


def _turn(rng):
    a = rng.uniform(0, 2 * math.pi)
    T = np.eye(4)
    T[:2, :2] = [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]
    T[:3, 3] = rng.uniform(-0.5, 1.5, 3)
    return T


@pytest.mark.parametrize("use_native", [False, None])  # the PyTorch gather, and the compiled one where it builds
@pytest.mark.parametrize("band", [0.1, 0.9])  # a thin surface band (the usual case) and a volume mostly near it
def test_resample_equals_the_dense_reference(band, use_native):
    rng = np.random.default_rng(3)
    scene = VoxelGrid((0.3, -0.5, 0.0), 0.08, (30, 26, 14))
    near = rng.random(scene.dims) < band
    tsdf = np.where(near, rng.uniform(-0.99, 0.99, scene.dims), rng.choice([-1.0, 1.0], scene.dims)).astype(np.float32)
    labels = rng.integers(0, 41, scene.dims).astype(np.uint8)
    sample = VoxelGrid((0.0, 0.0, 0.0), 0.08, (24, 20, 12))
    for _ in range(4):
        T = _turn(rng)
        got = resample_gt(scene, tsdf, labels, sample, T, use_native=use_native)
        want = _dense_reference(scene, tsdf, labels, sample, T)
        assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1])
        assert got[0].dtype == torch.float32 and got[1].dtype == torch.int64
    # no labels; a sample grid entirely outside the scene
    far = sample.with_origin((100.0, 0.0, 0.0))
    t, lab = resample_gt(scene, tsdf, None, far, np.eye(4), use_native=use_native)
    assert lab is None and (t == 1).all()


@pytest.mark.skipif(native.kernel() is None, reason="no C compiler")
def test_the_compiled_gather_equals_the_pytorch_path_bit_for_bit():
    """The compiled nearest-neighbour gather gives the PyTorch path's tsdf and labels exactly: turned and shifted
    sample grids half outside the scene, sample voxels of other sizes, coordinates exactly half way between voxels
    (rounded half to even by both), labels or none, and float16 volumes as stored."""
    rng = np.random.default_rng(12)
    scene = VoxelGrid((0.3, -0.5, 0.0), 0.08, (30, 26, 14))
    near = rng.random(scene.dims) < 0.2
    tsdf = np.where(near, rng.uniform(-0.99, 0.99, scene.dims), rng.choice([-1.0, 1.0], scene.dims)).astype(np.float16)
    labels = rng.integers(0, 41, scene.dims).astype(np.uint8)
    cases = [(VoxelGrid((0.0, 0.0, 0.0), size, dims), _turn(rng))
             for size, dims in ((0.08, (24, 20, 12)), (0.16, (12, 10, 6)), (0.04, (20, 16, 8))) for _ in range(3)]
    halfway = np.eye(4)
    halfway[:3, 3] = (0.3 + 0.04, -0.5 + 0.04, 0.04)  # every sample centre half a scene voxel past one
    cases.append((VoxelGrid((0.0, 0.0, 0.0), 0.08, (24, 20, 12)), halfway))
    seen = {"outside": 0, "near": 0}
    for sample, T in cases:
        for lab in (labels, None):
            want = resample_gt(scene, tsdf, lab, sample, T, use_native=False)
            got = resample_gt(scene, tsdf, lab, sample, T, use_native=True)
            assert torch.equal(got[0], want[0])
            assert (got[1] is None and want[1] is None) or torch.equal(got[1], want[1])
            seen["outside"] += int((want[0] == 1).sum())
            seen["near"] += int((want[0].abs() < 1).sum())
    assert seen["outside"] > 1000 and seen["near"] > 1000  # voxels outside the scene and near its surfaces


def test_sample_coordinates_are_the_scene_voxel_coordinates_of_the_sample_centres():
    """The affine shortcut of _to_sample_coords = the centres mapped to the scene world, in scene voxel units."""
    rng = np.random.default_rng(7)
    scene = VoxelGrid((0.3, -0.5, 0.1), 0.08, (30, 26, 14))
    for size in (0.04, 0.08, 0.16):
        sample = VoxelGrid(tuple(rng.uniform(-1, 1, 3)), size, (9, 7, 5))
        T = _turn(rng)
        centres = sample.voxel_centres(dtype=torch.float64)
        world = centres @ torch.as_tensor(T[:3, :3]).T + torch.as_tensor(T[:3, 3])
        want = scene.world_to_voxel(world)
        got = _to_sample_coords(scene, sample, T)
        assert got.shape == (9, 7, 5, 3) and got.dtype == torch.float64
        assert torch.allclose(got, want, rtol=0, atol=1e-9)
