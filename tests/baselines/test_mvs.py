"""Plane-sweep MVS: warping against a per-pixel reference, a fronto-parallel plane, a tiny scene end to end."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from atlas.baselines.mvs import (census_cost, ncc_cost, plane_depths, plane_sweep_depth, select_sources,
                                 warp_to_reference)


def _texture(h, w, seed=0):
    rng = np.random.default_rng(seed)
    t = rng.random((h, w))
    # a little smoothing so that bilinear sampling is meaningful
    t = (t + np.roll(t, 1, 0) + np.roll(t, 1, 1) + np.roll(np.roll(t, 1, 0), 1, 1)) / 4
    return torch.tensor(t, dtype=torch.float32)


def _pose(R=np.eye(3), t=(0.0, 0.0, 0.0)):
    P = np.eye(4)
    P[:3, :3] = R
    P[:3, 3] = t
    return torch.tensor(P)


def test_plane_depths_uniform_in_inverse_depth():
    d = plane_depths(0.5, 4.0, 8)
    inv = 1 / d
    steps = inv[1:] - inv[:-1]
    assert torch.allclose(steps, steps[0].expand(7), atol=1e-12)
    assert d[0] == pytest.approx(0.5) and d[-1] == pytest.approx(4.0)
    with pytest.raises(ValueError):
        plane_depths(2.0, 1.0, 8)


def test_warp_matches_a_per_pixel_reference():
    H, W = 12, 16
    K = torch.tensor([[20.0, 0, 7.5], [0, 20.0, 5.5], [0, 0, 1]], dtype=torch.float64)
    src = _texture(H, W, 1)
    c, s = np.cos(0.1), np.sin(0.1)
    P_ref = _pose(t=(0.1, -0.2, 0.0))
    P_src = _pose(np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]), t=(0.25, -0.15, 0.05))
    depths = torch.tensor([1.5, 3.0], dtype=torch.float64)
    warped, valid = warp_to_reference(src, H, W, K, P_ref, K, P_src, depths)
    Kn, Pr, Ps = K.numpy(), P_ref.numpy(), P_src.numpy()
    img = src.numpy()
    for k, d in enumerate(depths.numpy()):
        for v in range(0, H, 3):
            for u in range(0, W, 3):
                x_ref = d * np.linalg.inv(Kn) @ [u, v, 1.0]
                x_w = Pr[:3, :3] @ x_ref + Pr[:3, 3]
                x_s = Ps[:3, :3].T @ (x_w - Ps[:3, 3])
                us, vs = (Kn @ x_s)[:2] / x_s[2]
                inside = 0 <= us <= W - 1 and 0 <= vs <= H - 1
                assert bool(valid[k, v, u]) == inside
                if inside:
                    u0, v0 = int(np.floor(us)), int(np.floor(vs))
                    u1, v1 = min(u0 + 1, W - 1), min(v0 + 1, H - 1)
                    a, b = us - u0, vs - v0
                    ref = ((1 - a) * (1 - b) * img[v0, u0] + a * (1 - b) * img[v0, u1]
                           + (1 - a) * b * img[v1, u0] + a * b * img[v1, u1])
                    assert abs(float(warped[k, v, u]) - ref) < 1e-4


def test_costs_are_zero_for_identical_patches():
    img = _texture(20, 24)
    same = img[None].repeat(2, 1, 1)
    assert float(ncc_cost(img, same).abs().max()) < 1e-3
    assert float(census_cost(img, same).max()) == 0.0
    # an affine change of brightness leaves both costs (almost) unchanged
    assert float(ncc_cost(img, 0.5 * same + 0.2)[:, 3:-3, 3:-3].abs().max()) < 1e-3
    assert float(census_cost(img, 0.5 * same + 0.2).max()) == 0.0


@pytest.mark.parametrize("cost", ["ncc", "census"])
def test_fronto_parallel_plane_is_recovered(cost):
    # reference and source look along +z; the source sits 0.2 m to the right (+x). A plane at z = 2 m
    # then appears shifted by f * b / z = 60 * 0.2 / 2 = 6 pixels to the left in the source image.
    H, W, f, b, Z = 48, 64, 60.0, 0.2, 2.0
    K = torch.tensor([[f, 0, W / 2 - 0.5], [0, f, H / 2 - 0.5], [0, 0, 1]], dtype=torch.float64)
    ref = _texture(H, W + 6, 2)[:, :W]
    wide = _texture(H, W + 6, 2)
    src = wide[:, 6:]  # src(u') = ref(u' + 6)
    depth, best = plane_sweep_depth(ref, [src], K, _pose(), [_pose(t=(b, 0, 0))], depth_min_m=0.8,
                                    depth_max_m=6.0, num_planes=48, cost=cost, max_cost=0.5)
    inner = depth[6:-6, 6:-12]  # away from the borders and the columns the source does not see
    ok = inner > 0
    assert ok.float().mean() > 0.9
    assert float((inner[ok] - Z).abs().median()) < 0.02


def test_source_selection_needs_a_baseline():
    P = np.repeat(np.eye(4)[None], 6, 0)
    for i in range(6):
        P[i, 0, 3] = 0.02 * i  # 2 cm steps
    assert select_sources(P, 0, num_sources=2, min_baseline_m=0.05) == [3, 4]
    P[5, :3, :3] = np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]])  # turned 90 degrees: excluded
    assert 5 not in select_sources(P, 2, num_sources=5, min_baseline_m=0.01)


@pytest.mark.slow
def test_mvs_reconstructs_a_tiny_room(tiny_scenes):
    from atlas.baselines.mvs import mvs_reconstruct
    from atlas.data.prepare import load_scene_gt
    from atlas.evaluation.scene_eval import SceneEvaluator

    scene = tiny_scenes / "synth_0001"
    grid, _, _ = load_scene_gt(scene, 0.16)
    pred = mvs_reconstruct(str(scene), grid, width=96, frame_step=3, num_planes=32)
    assert len(pred.faces) > 50 and pred.tsdf.shape == grid.dims
    ev = SceneEvaluator(str(scene), 0.16, depth_metrics=False)
    s = ev.evaluate_all(pred, ["occlusion_mask"])["occlusion_mask"]
    assert s["prec"] > 0.5 and s["acc"] < 0.25
