"""The ray cue with a pixel mask (colourless pixels left out) against a naive per-voxel loop, and the mask itself."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from geometry_helpers import small_scene

from atlas.accumulators import ACCUMULATORS
from atlas.accumulators.ray_cue import resize_valid_mask
from atlas.data.pixel_mask import colourless_from_max, colourless_pixels
from atlas.geometry.ray_cost import ray_cost_tsdf


def _naive_masked(F, valid, Ks, Ps, grid):
    """Mean and variance over the frames whose *valid* nearest pixel sees each voxel, and that count."""
    T, C, h, w = F.shape
    X, Y, Z = grid.dims
    s, s2, n = np.zeros((C, X, Y, Z)), np.zeros((C, X, Y, Z)), np.zeros((1, X, Y, Z))
    for t in range(T):
        w2c = np.linalg.inv(Ps[t])
        for i, j, k in np.ndindex(X, Y, Z):
            p = np.asarray(grid.origin_m) + grid.voxel_size_m * np.array([i, j, k])
            c = w2c[:3, :3] @ p + w2c[:3, 3]
            if c[2] <= 0:
                continue
            q = Ks[t] @ c
            ui, vi = math.floor(q[0] / q[2] + 0.5), math.floor(q[1] / q[2] + 0.5)
            if not (0 <= ui < w and 0 <= vi < h) or not valid[t, vi, ui]:
                continue
            s[:, i, j, k] += F[t, :, vi, ui]
            s2[:, i, j, k] += F[t, :, vi, ui] ** 2
            n[0, i, j, k] += 1
    mean = s / np.maximum(n, 1)
    return mean, np.clip(s2 / np.maximum(n, 1) - mean**2, 0, None), n


@pytest.mark.parametrize("seed", [0, 1])
def test_masked_moments_match_naive_loop(seed):
    feats, Ks, Ps, grid = small_scene(seed=seed)
    valid = torch.as_tensor(np.random.default_rng(seed + 7).random((5, 6, 8)) < 0.7)
    mean_ref, var_ref, n_ref = _naive_masked(feats.double().numpy(), valid.numpy(), Ks.numpy(), Ps.numpy(), grid)
    acc = ACCUMULATORS.build({"name": "ray_cue", "mean": True, "variance": True, "ray": False})
    acc.reset(grid)
    with torch.no_grad():
        acc.add(feats[:2], Ks[:2], Ps[:2], valid=valid[:2])
        acc.add(feats[2:], Ks[2:], Ps[2:], valid=valid[2:])
    vol, weight = acc.result()
    assert np.array_equal(weight.numpy(), n_ref)
    assert np.allclose(vol[:3].numpy(), mean_ref, atol=1e-5)
    assert np.allclose(vol[3:].numpy(), var_ref, atol=1e-4)


def test_all_valid_mask_gives_the_unmasked_volume():
    feats, Ks, Ps, grid = small_scene(seed=3)
    out = []
    for valid in (None, torch.ones(6, 8, dtype=torch.bool)):
        acc = ACCUMULATORS.build({"name": "ray_cue", "mean": True, "variance": True, "ray": True, "ray_width": 4,
                                  "ray_min_views": 1})
        acc.reset(grid)
        with torch.no_grad():
            acc.add(feats, Ks, Ps, valid=valid)
        out.append(acc.result())
    assert torch.allclose(out[0].features, out[1].features, atol=1e-6)
    assert torch.equal(out[0].weight, out[1].weight)


def test_a_wholly_invalid_frame_counts_for_nothing():
    feats, Ks, Ps, grid = small_scene(seed=4)
    valid = torch.ones(5, 6, 8, dtype=torch.bool)
    valid[1] = False
    cfg = {"name": "ray_cue", "mean": True, "variance": True, "ray": False}
    a, b = ACCUMULATORS.build(cfg), ACCUMULATORS.build(cfg)
    keep = [0, 2, 3, 4]
    with torch.no_grad():
        a.reset(grid)
        a.add(feats, Ks, Ps, valid=valid)
        b.reset(grid)
        b.add(feats[keep], Ks[keep], Ps[keep])
    ra, rb = a.result(), b.result()
    assert torch.equal(ra.weight, rb.weight)
    assert torch.allclose(ra.features, rb.features, atol=1e-5)


def test_mixing_masked_and_unmasked_frames_is_refused():
    feats, Ks, Ps, grid = small_scene()
    acc = ACCUMULATORS.build({"name": "ray_cue", "mean": True, "variance": True, "ray": False})
    acc.reset(grid)
    acc.add(feats[:2], Ks[:2], Ps[:2], valid=torch.ones(6, 8, dtype=torch.bool))
    with pytest.raises(ValueError, match="valid mask"):
        acc.add(feats[2:], Ks[2:], Ps[2:])
    with pytest.raises(ValueError, match="valid must be"):
        resize_valid_mask(torch.ones(2, 6, 8, dtype=torch.bool), 3, (6, 8), "cpu")


def test_invalid_rays_give_no_depth():
    feats, Ks, Ps, grid = small_scene(seed=2)
    cost = feats.new_zeros(grid.dims).uniform_()
    count = torch.full(grid.dims, 5.0)
    args = (cost, count, grid, Ks, Ps, (6, 8))
    tsdf, weight = ray_cost_tsdf(*args, min_views=1, depth_min_m=0.05, depth_max_m=2.0)
    none, w0 = ray_cost_tsdf(*args, min_views=1, depth_min_m=0.05, depth_max_m=2.0,
                             valid=torch.zeros(5, 6, 8, dtype=torch.bool))
    assert weight.sum() > 0 and w0.sum() == 0 and (none == 1).all()
    with pytest.raises(ValueError, match="valid"):
        ray_cost_tsdf(*args, valid=torch.ones(5, 3, 4, dtype=torch.bool))


def test_resize_valid_mask_resizes_by_area_and_nearest():
    v = torch.zeros(1, 4, 4, dtype=torch.bool)
    v[0, :2, :2] = True  # one quarter
    v[0, 2, 2] = True  # a quarter of a 2x2 block: below half
    down = resize_valid_mask(v, 1, (2, 2), "cpu")
    assert down.tolist() == [[[True, False], [False, False]]]
    up = resize_valid_mask(down, 1, (4, 4), "cpu")
    assert up[0, :2, :2].all() and not up[0, 2:, :].any()


def test_colourless_pixels_are_the_dark_border_not_dark_content():
    rng = np.random.default_rng(0)
    frames = torch.rand(12, 3, 10, 12, generator=torch.Generator().manual_seed(0)) * 0.8 + 0.1
    frames[:, :, :2, :3] = 0.02  # a fixed black corner (undistortion border)
    for t in range(12):  # a dark object moving across the image
        x = int(rng.integers(0, 10))
        frames[t, :, 5:8, x:x + 2] = 0.0
    brightest = frames.amax(dim=(0, 1))
    mask = colourless_from_max(brightest, 12)
    expect = torch.zeros(10, 12, dtype=torch.bool)
    expect[:2, :3] = True
    assert torch.equal(mask, expect)
    assert not colourless_from_max(brightest, 5).any()  # too few frames to tell

    calls = []

    def loader(scene, ids, size):
        calls.append(list(ids))
        return {"images": frames[ids]}

    got = colourless_pixels(None, list(range(12)), (12, 10), chunk_frames=5, loader=loader)
    assert torch.equal(got, expect) and calls == [[0, 1, 2, 3, 4], [5, 6, 7, 8, 9], [10, 11]]
    frames[:, :, :2, :3] = 0.5
    assert colourless_pixels(None, list(range(12)), (12, 10), loader=loader) is None
