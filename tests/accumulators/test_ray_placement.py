"""The learned ray-placement accumulator against slow references and analytic cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from geometry_helpers import look_at

from atlas.accumulators import ACCUMULATORS
from atlas.accumulators.mean import MeanAccumulator
from atlas.accumulators.ray_placement import (
    RayPlacementAccumulator,
    bin_centres,
    depth_to_bin_position,
    weighted_backproject,
)
from atlas.geometry.grid import VoxelGrid

H, W = 12, 16
K_MAP = np.array([[14.0, 0.0, 7.3], [0.0, 14.0, 5.4], [0.0, 0.0, 1.0]])  # no ray on a pixel edge


def _cameras(targets_eyes):
    K = torch.as_tensor(np.stack([K_MAP] * len(targets_eyes)), dtype=torch.float32)
    P = torch.as_tensor(np.stack([look_at(e, t) for e, t in targets_eyes]), dtype=torch.float32)
    return K, P


def _scene(seed=0, T=3, C=4, n=16):
    g = torch.Generator().manual_seed(seed)
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.25, (8, 7, 5))
    eyes = [((-1.0137, 0.6113 + 0.5071 * t, 0.7219), (1.53, 1.01, 0.52)) for t in range(T)]
    K, P = _cameras(eyes)
    feats = torch.randn(T, C, H, W, generator=g, dtype=torch.float64)
    probs = torch.softmax(torch.randn(T, n, H, W, generator=g, dtype=torch.float64), dim=1)
    return grid, K, P, feats, probs


def _naive(feats, probs, K, P, grid, dmin, dmax):
    """Per-voxel, per-frame Python loop: (S (N, C), W (N,), count (N,)) with np.interp on log centres."""
    T, C, h, w = feats.shape
    n = probs.shape[1]
    logc = np.log(bin_centres(n, dmin, dmax).numpy())
    X, Y, Z = grid.dims
    S = np.zeros((X * Y * Z, C))
    Wt = np.zeros(X * Y * Z)
    cnt = np.zeros(X * Y * Z)
    for t in range(T):
        w2c = np.linalg.inv(P[t].double().numpy())
        Kt = K[t].double().numpy()
        for i in range(X):
            for j in range(Y):
                for k in range(Z):
                    p = np.asarray(grid.origin_m) + grid.voxel_size_m * np.array([i, j, k])
                    c = w2c[:3, :3] @ p + w2c[:3, 3]
                    if c[2] <= 0:
                        continue
                    u = Kt[0, 0] * c[0] / c[2] + Kt[0, 2]
                    v = Kt[1, 1] * c[1] / c[2] + Kt[1, 2]
                    pu, pv = math.floor(u + 0.5), math.floor(v + 0.5)
                    if not (0 <= pu < w and 0 <= pv < h):
                        continue
                    pdist = probs[t, :, pv, pu].numpy()
                    wt = n * np.interp(np.log(c[2]), logc, pdist)  # clamps to the edge bins outside
                    idx = (i * Y + j) * Z + k
                    S[idx] += wt * feats[t, :, pv, pu].numpy()
                    Wt[idx] += wt
                    cnt[idx] += 1
    return S, Wt, cnt


def test_bins_are_log_spaced_and_positions_interpolate():
    c = bin_centres(64, 0.2, 5.0)
    assert c[0].item() == pytest.approx(0.2) and c[-1].item() == pytest.approx(5.0)
    ratios = c[1:] / c[:-1]
    assert torch.allclose(ratios, ratios[0].expand_as(ratios))
    t = depth_to_bin_position(c.float(), 64, 0.2, 5.0)
    assert torch.allclose(t, torch.arange(64, dtype=torch.float32), atol=1e-4)
    mid = torch.sqrt(c[10] * c[11]).float()  # geometric midpoint: halfway in log depth
    assert depth_to_bin_position(mid[None], 64, 0.2, 5.0).item() == pytest.approx(10.5, abs=1e-4)
    assert depth_to_bin_position(torch.tensor([0.01, 100.0]), 64, 0.2, 5.0).tolist() == [0.0, 63.0]
    with pytest.raises(ValueError, match="min_depth_m"):
        bin_centres(8, 2.0, 1.0)
    with pytest.raises(ValueError, match="num_bins"):
        bin_centres(1, 0.2, 5.0)


def test_weighted_backprojection_matches_naive_loop():
    grid, K, P, feats, probs = _scene(n=16)
    count = torch.zeros(grid.num_voxels, dtype=torch.float64)
    S, Wt = weighted_backproject(feats, probs, K, P, grid, 0.3, 4.0, count=count)
    S_ref, W_ref, c_ref = _naive(feats, probs, K, P, grid, 0.3, 4.0)
    assert c_ref.sum() > 50  # the cameras see a good part of the grid
    np.testing.assert_allclose(S.numpy(), S_ref, rtol=1e-5, atol=1e-5)  # float32 projection
    np.testing.assert_allclose(Wt.numpy(), W_ref, rtol=1e-5, atol=1e-5)  # float32 projection
    np.testing.assert_array_equal(count.numpy(), c_ref)


def test_gradients_match_finite_differences():
    grid, K, P, feats, probs = _scene(seed=1, T=2, C=2, n=6)
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.5, (4, 4, 3))
    feats = feats[:, :, ::3, ::4].contiguous().requires_grad_(True)
    probs = probs[:, :, ::3, ::4].contiguous()
    probs = (probs / probs.sum(1, keepdim=True)).requires_grad_(True)
    K4 = K.clone()
    K4[:, 0] /= 4
    K4[:, 1] /= 3

    def f(a, b):
        return weighted_backproject(a, b, K4, P, grid, 0.3, 4.0)

    assert f(feats, probs)[1].sum() > 0
    assert torch.autograd.gradcheck(f, (feats, probs), eps=1e-6, atol=1e-6)


def test_uniform_distribution_reduces_to_mean():
    grid, K, P, feats, _ = _scene(seed=2, T=4, C=5)
    feats = feats.float()
    n = 16
    rp = RayPlacementAccumulator(in_channels=5, num_bins=n)
    rp.fixed_probs = torch.full((4, n, H, W), 1.0 / n)
    rp.reset(grid)
    rp.add(feats, K, P)
    vol, cnt = rp.result()
    mean = MeanAccumulator()
    mean.reset(grid)
    mean.add(feats, K, P)
    vol_m, cnt_m = mean.result()
    assert vol.shape == (6, *grid.dims)
    torch.testing.assert_close(vol[:5], vol_m, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(cnt, cnt_m)
    seen = cnt[0] > 0
    torch.testing.assert_close(vol[5][seen], torch.full_like(vol[5][seen], math.log(2.0)))
    assert (vol[5][~seen] == 0).all()
    # an untrained head (last layer at zero) places uniformly: the same volume
    rp2 = RayPlacementAccumulator(num_bins=n)
    rp2.out_channels(5)
    rp2.reset(grid)
    with torch.no_grad():
        rp2.add(feats, K, P)
    torch.testing.assert_close(rp2.result().features, vol, rtol=1e-5, atol=1e-6)


def test_one_hot_at_true_depth_concentrates_on_the_surface():
    """Cameras facing a wall at depth d (a bin centre) with all probability on d's bin."""
    vs = 0.1
    n, dmin, dmax = 64, 0.2, 5.0
    centres = bin_centres(n, dmin, dmax)
    kbin = int(torch.argmin((centres - 2.0).abs()))
    d = float(centres[kbin])  # ~2 m; neighbouring centres are ~10 cm away
    # wall plane x = x_wall, cameras on x = 0 looking along +x
    x_wall = 0.05 + vs * 25  # a voxel-centre plane
    eyes = [((x_wall - d, 1.0 + 0.2 * t, 1.0), (x_wall, 1.0 + 0.2 * t, 1.0)) for t in range(3)]
    K, P = _cameras(eyes)
    grid = VoxelGrid((0.05, -0.6, -0.6), vs, (32, 36, 32))
    T = len(eyes)
    feats = torch.ones(T, 3, H, W)
    onehot = torch.zeros(T, n, H, W)
    onehot[:, kbin] = 1.0
    rp = RayPlacementAccumulator(in_channels=3, num_bins=n, min_depth_m=dmin, max_depth_m=dmax)
    rp.fixed_probs = onehot
    rp.reset(grid)
    rp.add(feats, K, P)
    vol, cnt = rp.result()
    X, Y, Z = grid.dims
    xs = grid.origin_m[0] + vs * torch.arange(X, dtype=torch.float64)
    dist = (xs - x_wall).abs().view(X, 1, 1).expand(X, Y, Z)
    seen = cnt[0] > 0
    placed = vol[0] > 0  # a feature channel: 1 where any weight arrived, 0 elsewhere
    placement = vol[3]
    assert seen.sum() > 5 * placed.sum()  # whole rays are seen ...
    assert placed.any()
    assert dist[placed].max() < 1.5 * vs  # ... but features land only next to the wall
    # every wall voxel of the central part of the view gets the feature
    wall = (dist < 1e-6) & seen
    assert placed[wall].float().mean() > 0.9
    # and the placement channel peaks there: most of the weight sits on the wall voxels
    w_sum = torch.expm1(placement) * cnt[0].clamp(min=1)
    assert w_sum[dist < 0.5 * vs].sum() / w_sum.sum() > 0.8
    torch.testing.assert_close(vol[:3][:, placed], torch.ones(3, int(placed.sum())))


def test_in_place_chunked_equals_one_shot_and_memory_is_fixed():
    grid, K, P, feats, probs = _scene(seed=3, T=4, C=3)
    feats, probs = feats.float(), probs.float()
    one = RayPlacementAccumulator(in_channels=3, num_bins=16)
    one.fixed_probs = probs
    one.reset(grid)
    one.add(feats, K, P)
    ref = one.result()
    acc = RayPlacementAccumulator(in_channels=3, num_bins=16)
    acc.reset(grid)
    ptrs = None
    with torch.no_grad():
        for a in range(0, 4, 2):
            acc.fixed_probs = probs[a:a + 2]
            acc.add(feats[a:a + 2], K[a:a + 2], P[a:a + 2])
            now = (acc._sum.data_ptr(), acc._wsum.data_ptr(), acc._count.data_ptr())
            assert ptrs is None or now == ptrs  # updated in place
            ptrs = now
    out = acc.result()
    torch.testing.assert_close(out.features, ref.features, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(out.weight, ref.weight)


def test_training_gradient_reaches_features_and_depth_head():
    grid, K, P, feats, _ = _scene(seed=4, T=3, C=4)
    feats = feats.float().requires_grad_(True)
    rp = RayPlacementAccumulator(in_channels=4, num_bins=16, hidden_channels=8)
    rp.reset(grid)
    rp.add(feats, K, P)
    vol, _ = rp.result()
    (vol * torch.randn_like(vol)).sum().backward()
    assert feats.grad is not None and feats.grad.abs().sum() > 0
    assert rp.head.conv2.weight.grad.abs().sum() > 0  # the placement is learned from the volume loss


def test_depth_loss_is_cross_entropy_against_two_hot_targets():
    n = 8
    rp = RayPlacementAccumulator(in_channels=2, num_bins=n, min_depth_m=0.5, max_depth_m=4.0, depth_loss=True,
                                 depth_loss_weight=0.5)
    logits = torch.zeros(1, n, 2, 2, requires_grad=True)
    depth = torch.full((1, 4, 4), 0.0)
    depth[0, :2, :2] = 1.0  # one valid pixel at feature resolution (top-left)
    ce = rp._depth_ce(logits, depth)
    assert ce.item() == pytest.approx(math.log(n))  # uniform logits: log(n) whatever the target
    c = bin_centres(n, 0.5, 4.0)
    between = float(0.25 * math.log(c[2]) + 0.75 * math.log(c[3]))
    depth[0, :2, :2] = math.exp(between)  # 3/4 of the way from bin 2 to bin 3 in log depth
    lg = torch.randn(1, n, 2, 2)
    logp = torch.log_softmax(lg[0, :, 0, 0], 0)
    expected = -(0.25 * logp[2] + 0.75 * logp[3])
    assert rp._depth_ce(lg, depth).item() == pytest.approx(expected.item(), rel=1e-4)
    # through add(): collected under grad, returned once, weighted
    grid, K, P, feats, _ = _scene(seed=5, T=2, C=2)
    rp.reset(grid)
    depths = torch.full((2, 2 * H, 2 * W), 2.0)
    rp.add(feats.float(), K, P, depths=depths)
    losses = rp.aux_losses()
    assert set(losses) == {"ray_placement/depth"}
    assert losses["ray_placement/depth"].item() == pytest.approx(0.5 * math.log(n), rel=1e-5)  # head starts uniform
    assert rp.aux_losses() == {}
    with pytest.warns(RuntimeWarning, match="load_depth"):
        rp.add(feats.float(), K, P)


def test_registered_and_validates_input():
    assert "ray_placement" in ACCUMULATORS.names()
    acc = ACCUMULATORS.build({"name": "ray_placement", "num_bins": 8})
    assert acc.out_channels(32) == 33
    with pytest.raises(ValueError, match="32 feature channels"):
        acc.out_channels(16)
    with pytest.raises(RuntimeError, match="before reset"):
        acc.add(torch.zeros(1, 32, 4, 4), torch.eye(3)[None], torch.eye(4)[None])
    acc.reset(VoxelGrid((0, 0, 0), 0.1, (4, 4, 4)))
    acc.fixed_probs = torch.ones(1, 3, 4, 4)
    with pytest.raises(ValueError, match="fixed_probs"):
        acc.add(torch.zeros(1, 32, 4, 4), torch.eye(3)[None], torch.eye(4)[None])
    with pytest.raises(ValueError, match="eps"):
        RayPlacementAccumulator(eps=0)


def test_load_depths_resamples_onto_the_resized_images(tiny_scenes):
    from atlas.data.scene import SceneFolder
    from atlas.data.scenes import load_depths, load_frames

    scene = SceneFolder(tiny_scenes / "synth_0000")
    ids = scene.frame_ids[:2]
    frames = load_frames(scene, ids, (48, 36))  # half the 96x72 originals
    d = load_depths(scene, ids, frames["intrinsics"].numpy(), (48, 36))
    assert d.shape == (2, 36, 48) and d.dtype == torch.float32
    full = scene.read_depth(ids[0])
    # K is scaled by 1/2 with the image (the project's convention): colour pixel (u, v) looks along depth pixel (2u, 2v)
    np.testing.assert_array_equal(d[0].numpy(), full[::2, ::2])


@pytest.mark.slow
def test_trains_with_depth_loss_and_reconstructs(tiny_scenes, tmp_path):
    from conftest import compose_train, tiny_overrides

    from atlas.model.module import AtlasModel
    from atlas.inference.reconstruction import reconstruct_scene
    from atlas.training.run import run_training

    cfg = compose_train(tiny_overrides(tiny_scenes, tmp_path / "train", "accumulator=ray_placement",
                                       "accumulator.num_bins=16", "accumulator.depth_loss=true",
                                       "++data.dataset.load_depth=true"))
    ckpt = run_training(cfg)
    metrics = next((tmp_path / "train" / "csv").rglob("metrics.csv")).read_text()
    assert "train/ray_placement/depth" in metrics
    model = AtlasModel.load_from_checkpoint(ckpt, map_location="cpu", weights_only=True)
    assert model.accumulator.head is not None and model.decoder.in_channels == model.backbone.out_channels + 1
    rec = reconstruct_scene(model, str(tiny_scenes / "synth_0002"), num_frames=8, chunk_frames=3, log=lambda *_: None)
    assert np.isfinite(rec.volumes["tsdf"]).all()


def test_occluder_option_adds_tall_free_standing_pieces_and_default_is_unchanged():
    from atlas.semantics.labels import NYU40_ID
    from atlas.data.synthetic.layout import build_scene

    for seed in (3, 11):
        base = build_scene(seed, num_frames=5)
        same = build_scene(seed, num_frames=5, occluders=0)
        np.testing.assert_array_equal(base.mesh["vertices"], same.mesh["vertices"])
        np.testing.assert_array_equal(base.poses, same.poses)
        occ = build_scene(seed, num_frames=5, occluders=4)
        assert occ.num_objects > base.num_objects
        tall_ids = [NYU40_ID[k] for k in ("otherstructure", "bookshelf", "cabinet", "refrigerator")]
        assert np.isin(occ.mesh["face_label"], tall_ids).sum() > np.isin(base.mesh["face_label"], tall_ids).sum()
