import math

import numpy as np
import pytest

from atlas.data.placement import resample_gt, rotation_z, sample_placement
from atlas.geometry.grid import VoxelGrid


def _scene():
    rng = np.random.default_rng(0)
    grid = VoxelGrid((0.3, -0.5, 0.0), 0.1, (12, 10, 6))
    tsdf = rng.uniform(-1, 1, grid.dims).astype(np.float32)
    labels = rng.integers(0, 41, grid.dims).astype(np.uint8)
    return grid, tsdf, labels


def test_identity_resampling_reproduces_the_volume():
    grid, tsdf, labels = _scene()
    t, lab = resample_gt(grid, tsdf, labels, grid, np.eye(4))
    assert np.allclose(t.numpy(), tsdf, atol=1e-6)
    assert (lab.numpy() == labels).all()


def test_outside_is_unobserved_and_ignored():
    grid, tsdf, labels = _scene()
    shifted = grid.with_origin((grid.origin_m[0] + 100.0, grid.origin_m[1], grid.origin_m[2]))
    t, lab = resample_gt(grid, tsdf, labels, shifted, np.eye(4))
    assert (t == 1).all() and (lab == 0).all()


def test_quarter_turn_matches_rot90():
    grid, tsdf, labels = _scene()
    # square grid rotated by 90 degrees about its own centre maps voxels onto voxels
    sq = VoxelGrid((0.0, 0.0, 0.0), 0.1, (8, 8, 4))
    rng = np.random.default_rng(1)
    vol = rng.uniform(-1, 1, sq.dims).astype(np.float32)
    centre = np.array(sq.origin_m) + 0.1 * (np.array(sq.dims) - 1) / 2
    world_to_sample = rotation_z(math.pi / 2, centre)
    t, _ = resample_gt(sq, vol, None, sq, np.linalg.inv(world_to_sample))
    # sample voxel (i, j) sees the scene at R^-1 (p - c) + c, i.e. scene voxel (j, 7 - i)
    expected = np.rot90(vol, k=1, axes=(0, 1))
    assert np.isclose(t[2, 5, 1].item(), vol[5, 7 - 2, 1], atol=1e-5)
    assert np.allclose(t.numpy(), expected, atol=1e-5)


def test_trilinear_near_surface_keeps_subvoxel_zero_crossing():
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.1, (4, 4, 20))
    z = grid.voxel_centres()[..., 2].numpy()
    tsdf = np.clip((z - 1.03) / 0.3, -1, 1).astype(np.float32)  # plane at z = 1.03
    sample = grid.with_origin((0.0, 0.0, 0.05))  # half-voxel shift
    t, _ = resample_gt(grid, tsdf, None, sample, np.eye(4))
    zs = sample.voxel_centres()[..., 2].numpy()
    near = np.abs(zs - 1.03) < 0.15
    assert np.allclose(t.numpy()[near], (zs[near] - 1.03) / 0.3, atol=1e-5)


def test_training_placement_stays_within_padded_bounds_and_validation_is_centred():
    lo, hi = np.array([0.0, 0.0, 0.0]), np.array([6.0, 5.0, 2.8])
    extent = (2.56, 2.56, 2.56)
    rng = np.random.default_rng(0)
    for _ in range(20):
        T, origin = sample_placement(lo, hi, extent, rng, rotate=False)
        assert np.allclose(T, np.eye(4))
        assert (origin[:2] >= lo[:2] - 1.0 - 1e-9).all() and (origin[:2] + 2.56 <= hi[:2] + 1.0 + 1e-9).all()
        assert origin[2] >= -0.25 - 1e-9
    T, origin = sample_placement(lo, hi, extent, None)
    assert np.allclose(T, np.eye(4))
    assert np.allclose(origin[:2] + 1.28, (lo[:2] + hi[:2]) / 2) and np.isclose(origin[2], -0.25)
    T, _ = sample_placement(lo, hi, extent, np.random.default_rng(3))
    R = T[:3, :3]
    assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(R[2, 2], 1.0)


def test_training_grids_start_down_to_pad_below_max_under_the_scene_validation_at_pad_below():
    """Reconstruction grids start far below the floor; training grids must too, or the floor's height is learnt."""
    lo, hi = np.array([0.0, 0.0, 0.0]), np.array([6.0, 5.0, 2.8])
    extent = (2.56, 2.56, 2.56)
    rng = np.random.default_rng(0)
    z = np.array([sample_placement(lo, hi, extent, rng, rotate=False, pad_below_max_m=1.5)[1][2] for _ in range(400)])
    # uniform between 1.5 m below the floor and where the grid's top meets the ceiling (2.8 - 2.56 = 0.24)
    assert z.min() >= -1.5 - 1e-9 and z.max() <= 0.24 + 1e-9
    assert z.min() < -1.4 and z.max() > 0.14 and abs(z.mean() - (-1.5 + 0.24) / 2) < 0.06
    _, origin = sample_placement(lo, hi, extent, None, pad_below_max_m=1.5)
    assert np.isclose(origin[2], -0.25)  # validation: unchanged
    old = [sample_placement(lo, hi, extent, np.random.default_rng(7), rotate=False)[1]]
    same = [sample_placement(lo, hi, extent, np.random.default_rng(7), rotate=False, pad_below_max_m=None)[1]]
    assert np.allclose(old, same)


def test_the_dataset_refuses_a_bad_pad_below(tmp_path):
    from atlas.data.scenes import SceneDataset
    from atlas.data.synthetic import generate_scenes

    generate_scenes(tmp_path, 1, seed=3, gt_voxel_sizes_m=[0.16], num_frames=4, width=32, height=24)
    with pytest.raises(ValueError, match="pad_below_m"):
        SceneDataset(str(tmp_path), pad_below_m=[1.0, 0.5], voxel_size_m=0.16, grid_dims=(8, 8, 8))


def test_an_unknown_frame_selection_is_refused(tmp_path):
    import pytest

    from atlas.data.scenes import SceneDataset

    with pytest.raises(ValueError, match="frame_selection"):
        SceneDataset(root=str(tmp_path), frame_selection="crop")  # measured and removed (docs/results.md)
    with pytest.raises(ValueError, match="frame_selection"):
        SceneDataset(root=str(tmp_path), frame_selection="stretch")  # measured and removed (docs/results.md)


def test_the_sample_cache_changes_nothing_but_what_is_read_again(tiny_scenes):
    """Samples with the cache (volumes and frames kept after their first read) equal those without, tensor for
    tensor, over repeated draws of the same scenes; the cache holds what was read and stays within its bytes."""
    import torch

    from atlas.data.scenes import SceneDataset

    kw = dict(root=str(tiny_scenes), scenes=["synth_0000", "synth_0001"], split="train", num_frames=6,
              image_size=(48, 36), voxel_size_m=0.16, grid_dims=(16, 16, 8), gt_voxel_sizes_m=[0.16, 0.32],
              frame_selection="random")
    cached, plain = SceneDataset(**kw), SceneDataset(cache_mb=0, **kw)
    for i in range(6):
        torch.manual_seed(i)
        a = cached[i]
        torch.manual_seed(i)
        b = plain[i]
        assert a.keys() == b.keys()
        for k, v in a.items():
            if torch.is_tensor(v):
                assert torch.equal(v, b[k]), k
            else:
                assert v == b[k], k
    assert len(plain.cache) == 0 and len(cached.cache) > 0
    assert cached.cache.bytes <= cached.cache.max_bytes


def test_bytes_lru_evicts_the_least_recently_used():
    from atlas.data.scenes import _BytesLRU

    lru = _BytesLRU(10)
    lru.put("a", 1, 4)
    lru.put("b", 2, 4)
    assert lru.get("a") == 1  # a is now the most recent
    lru.put("c", 3, 4)  # 12 > 10: b goes
    assert lru.get("b") is None and lru.get("a") == 1 and lru.get("c") == 3 and lru.bytes == 8
    lru.put("big", 4, 11)  # larger than the whole budget: not kept, nothing evicted
    assert lru.get("big") is None and len(lru) == 2
    lru.put("a", 5, 2)  # replacing a value updates the bytes
    assert lru.get("a") == 5 and lru.bytes == 6


def test_scene_bounds_are_the_extent_of_the_observed_voxels(tiny_scenes):
    """``_bounds``: the world positions of the first and last observed GT voxel along each axis
    (what ``np.argwhere(tsdf < 1)``'s min and max give)."""
    import numpy as np

    from atlas.data.scenes import SceneDataset

    ds = SceneDataset(root=str(tiny_scenes), scenes=["synth_0000"], split="train", num_frames=4, image_size=(48, 36),
                      voxel_size_m=0.16, grid_dims=(16, 16, 8), gt_voxel_sizes_m=[0.16])
    grid, tsdf, _ = ds._gt("synth_0000", 0.16)
    observed = np.argwhere(tsdf < 1)
    lo, hi = ds._bounds("synth_0000")
    np.testing.assert_array_equal(lo, grid.voxel_to_world(observed.min(0)))
    np.testing.assert_array_equal(hi, grid.voxel_to_world(observed.max(0)))
