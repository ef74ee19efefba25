"""``seen_in_depth``: which world points some frame's depth map saw, against a naive loop and analytic cases."""

from __future__ import annotations

import numpy as np
import pytest

from atlas.geometry.points import seen_in_depth
from atlas.geometry.projection import look_at

K = np.array([[40.0, 0.0, 15.5], [0.0, 40.0, 11.5], [0.0, 0.0, 1.0]])
H, W = 24, 32


def _wall_depth(pose: np.ndarray, wall_x: float) -> np.ndarray:
    """Depth map of the plane x = wall_x seen from ``pose`` (0 where the ray misses it going forward)."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T  # camera rays with z = 1
    world_dirs = rays @ pose[:3, :3].T
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (wall_x - pose[0, 3]) / world_dirs[..., 0]
    return np.where(np.isfinite(s) & (s > 0), s, 0.0)  # z = s because the camera ray has z = 1


def _naive(points, depths, Ks, poses, max_depth, tol):
    out = []
    for p in points:
        hit = False
        for d, k, P in zip(depths, Ks, poses):
            c = np.linalg.inv(P) @ np.append(p, 1.0)
            if c[2] <= 1e-6:
                continue
            uvw = k @ c[:3]
            u, v = int(np.floor(uvw[0] / uvw[2] + 0.5)), int(np.floor(uvw[1] / uvw[2] + 0.5))  # nearest pixel
            if not (0 <= u < d.shape[1] and 0 <= v < d.shape[0]):
                continue
            z = d[v, u]
            if 0 < z <= max_depth and abs(z - c[2]) <= tol:
                hit = True
        out.append(hit)
    return np.array(out)


def test_a_wall_in_front_is_seen_what_lies_behind_or_beside_it_is_not():
    pose = look_at([0.0, 0.0, 1.0], [2.0, 0.0, 1.0])
    depth = _wall_depth(pose, 2.0)[None]
    on_wall = np.array([[2.0, 0.1, 1.05], [2.0, -0.3, 0.8]])
    behind = np.array([[2.5, 0.1, 1.05]])          # hidden by the wall
    in_front = np.array([[1.0, 0.0, 1.0]])         # in free space before the wall
    behind_camera = np.array([[-2.0, 0.0, 1.0]])
    outside = np.array([[2.0, 5.0, 1.0]])          # beside the frustum
    pts = np.concatenate([on_wall, behind, in_front, behind_camera, outside])
    seen = seen_in_depth(pts, depth, K, pose[None], max_depth_m=3.0, tol_m=0.05)
    assert seen.tolist() == [True, True, False, False, False, False]
    # the same wall beyond the depth range is not seen
    assert not seen_in_depth(on_wall, depth, K, pose[None], max_depth_m=1.5, tol_m=0.05).any()
    # nor through an invalid (zero) depth
    assert not seen_in_depth(on_wall, np.zeros_like(depth), K, pose[None], max_depth_m=3.0).any()


def test_against_a_naive_loop_over_points_and_frames():
    rng = np.random.default_rng(0)
    poses = np.stack([look_at([0.0, y, 1.0 + 0.2 * y], [2.0, 0.3 * y, 1.0]) for y in (-0.5, 0.0, 0.7)])
    depths = np.stack([_wall_depth(P, 2.0) for P in poses])
    depths[1, :5] = 0.0  # invalid rows in one frame
    depths[2] += rng.normal(0, 0.03, depths[2].shape)  # a noisy frame
    pts = np.concatenate([np.c_[np.full(300, 2.0), rng.uniform(-1, 1, 300), rng.uniform(0.4, 1.6, 300)],
                          rng.uniform([-1, -2, -1], [3, 2, 3], (300, 3))])
    Ks = np.stack([K] * 3)
    for tol in (0.02, 0.05):
        ref = _naive(pts, depths, Ks, poses, 3.0, tol)
        got = seen_in_depth(pts, depths, Ks, poses, 3.0, tol)
        np.testing.assert_array_equal(got, ref)
    assert 0.1 < got.mean() < 0.9


def test_bad_shapes_are_named():
    with pytest.raises(ValueError, match="depths must be"):
        seen_in_depth(np.zeros((1, 3)), np.zeros((4, 4)), K, np.eye(4)[None], 3.0)
    with pytest.raises(ValueError, match="poses"):
        seen_in_depth(np.zeros((1, 3)), np.zeros((2, 4, 4)), K, np.eye(4)[None], 3.0)
