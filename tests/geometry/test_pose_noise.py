"""Poses perturbed by small random turns and shifts (atlas.geometry.pose_noise)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from atlas.geometry.pose_noise import axis_angle_matrix, perturb_poses


def _random_poses(n: int, seed: int = 0) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.normal(size=(n, 3, 3)))
    q *= np.sign(np.linalg.det(q))[:, None, None]  # proper rotations
    P = np.tile(np.eye(4), (n, 1, 1))
    P[:, :3, :3] = q
    P[:, :3, 3] = rng.uniform(-3, 3, (n, 3))
    return torch.as_tensor(P, dtype=torch.float32)


def _angle_deg(R: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip((np.trace(R, axis1=-2, axis2=-1) - 1) / 2, -1, 1)))


def test_axis_angle_matrix_against_the_matrix_exponential() -> None:
    rng = np.random.default_rng(1)
    axes = rng.normal(size=(50, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = rng.uniform(-math.pi, math.pi, 50)
    R = axis_angle_matrix(axes, angles)
    for a, t, r in zip(axes, angles, R):  # the slow reference: exp of the skew matrix
        k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
        np.testing.assert_allclose(r, torch.linalg.matrix_exp(torch.as_tensor(k * t)).numpy(), atol=1e-12)
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.tile(np.eye(3), (50, 1, 1)), atol=1e-12)
    # analytic: a quarter turn about z takes x to y
    np.testing.assert_allclose(axis_angle_matrix(np.array([[0, 0, 1.0]]), np.array([math.pi / 2]))[0] @ [1, 0, 0],
                               [0, 1, 0], atol=1e-12)


def test_rotation_about_the_camera_centre_with_the_set_spread() -> None:
    P = _random_poses(4000)
    out = perturb_poses(P, 0.5, 0.0, np.random.default_rng(5))
    assert out.dtype == P.dtype and out.shape == P.shape
    torch.testing.assert_close(out[:, :3, 3], P[:, :3, 3])  # rotation only: every centre stays
    rel = out[:, :3, :3].double().numpy() @ P[:, :3, :3].double().numpy().transpose(0, 2, 1)
    assert np.sqrt(np.mean(_angle_deg(rel) ** 2)) == pytest.approx(0.5, rel=0.05)  # RMS angle = the setting
    np.testing.assert_allclose(out[:, 3].numpy(), P[:, 3].numpy())  # still rigid transforms
    np.testing.assert_allclose(np.linalg.det(out[:, :3, :3].double().numpy()), 1.0, atol=1e-5)


def test_translation_spread_and_a_fixed_generator_repeats() -> None:
    P = _random_poses(4000, seed=2)
    out = perturb_poses(P, 0.0, 0.02, np.random.default_rng(9))
    torch.testing.assert_close(out[:, :3, :3], P[:, :3, :3])
    shift = (out[:, :3, 3] - P[:, :3, 3]).double().numpy()
    assert shift.std() == pytest.approx(0.02, rel=0.05)
    assert abs(shift.mean()) < 0.002
    torch.testing.assert_close(perturb_poses(P, 0.0, 0.02, np.random.default_rng(9)), out)
    assert torch.equal(perturb_poses(P, 0.0, 0.0, np.random.default_rng(9)), P)


def test_bad_input_is_named() -> None:
    with pytest.raises(ValueError, match=r"\(T, 4, 4\)"):
        perturb_poses(torch.eye(4), 1.0, 0.0, np.random.default_rng(0))
    with pytest.raises(ValueError, match="translation_m must be finite and >= 0"):
        perturb_poses(_random_poses(2), 1.0, -0.01, np.random.default_rng(0))
    with pytest.raises(ValueError, match="rotation_deg"):
        perturb_poses(_random_poses(2), float("nan"), 0.0, np.random.default_rng(0))
