"""Training poses perturbed as a real capture's are (atlas.data.pose_noise)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from atlas.data.pose_noise import PoseNoise, axis_angle_matrix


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
    noise = PoseNoise(rotation_deg=1.0)
    out = noise(P, np.random.default_rng(5))
    level = np.random.default_rng(5).uniform()  # the sample's level: the first draw
    assert out.dtype == P.dtype and out.shape == P.shape
    # rotation only: every centre stays, every frame turns by its own small angle
    torch.testing.assert_close(out[:, :3, 3], P[:, :3, 3])
    rel = out[:, :3, :3].double().numpy() @ P[:, :3, :3].double().numpy().transpose(0, 2, 1)
    ang = _angle_deg(rel)
    assert np.sqrt(np.mean(ang ** 2)) == pytest.approx(level * 1.0, rel=0.05)
    np.testing.assert_allclose(out[:, 3].numpy(), P[:, 3].numpy())  # still rigid transforms
    np.testing.assert_allclose(np.linalg.det(out[:, :3, :3].double().numpy()), 1.0, atol=1e-5)


def test_translation_spread_and_a_fixed_generator_repeats() -> None:
    P = _random_poses(4000, seed=2)
    noise = PoseNoise(translation_m=0.02)
    out = noise(P, np.random.default_rng(9))
    level = np.random.default_rng(9).uniform()
    torch.testing.assert_close(out[:, :3, :3], P[:, :3, :3])
    shift = (out[:, :3, 3] - P[:, :3, 3]).double().numpy()
    assert shift.std() == pytest.approx(level * 0.02, rel=0.05)
    assert abs(shift.mean()) < 0.002
    torch.testing.assert_close(noise(P, np.random.default_rng(9)), out)


def test_config_errors_name_the_key() -> None:
    assert PoseNoise.from_config(None) is None
    assert PoseNoise.from_config({}) is None
    assert PoseNoise.from_config({"rotation_deg": 0, "translation_m": 0.0}) is None
    assert PoseNoise.from_config({"rotation_deg": 0.5}) == PoseNoise(0.5, 0.0)
    with pytest.raises(ValueError, match="unknown key.*'rotation'"):
        PoseNoise.from_config({"rotation": 1.0})
    with pytest.raises(ValueError, match="finite and >= 0"):
        PoseNoise.from_config({"translation_m": -0.01})
    with pytest.raises(ValueError, match=r"\(T, 4, 4\)"):
        PoseNoise(1.0)(torch.eye(4), np.random.default_rng(0))


def test_the_dataset_perturbs_training_poses_only(tmp_path) -> None:
    from atlas.data.scenes import SceneDataset
    from atlas.data.synthetic import generate_scenes

    generate_scenes(tmp_path, 1, seed=3, gt_voxel_sizes_m=[0.16], num_frames=6, width=32, height=24)
    kw = dict(num_frames=3, image_size=(32, 24), voxel_size_m=0.16, grid_dims=(16, 16, 8), gt_voxel_sizes_m=[0.16])
    plain = SceneDataset(str(tmp_path), **kw)
    noisy = SceneDataset(str(tmp_path), pose_noise={"rotation_deg": 2.0, "translation_m": 0.05}, **kw)
    torch.manual_seed(1)
    a = plain[0]
    torch.manual_seed(1)
    b = noisy[0]
    # the same frames, placement and ground truth: only the poses the features are placed with move
    assert torch.equal(a["images"], b["images"])
    for key in a:
        if key.startswith("tsdf") or key.startswith("labels"):
            assert torch.equal(a[key], b[key]), key
    assert not torch.equal(a["cam_to_world"], b["cam_to_world"])
    rel = b["cam_to_world"][:, :3, :3].double().numpy() @ a["cam_to_world"][:, :3, :3].double().numpy().transpose(0, 2, 1)
    assert 0 < _angle_deg(rel).max() < 10
    val_plain = SceneDataset(str(tmp_path), split="val", **kw)[0]
    val_noisy = SceneDataset(str(tmp_path), split="val", pose_noise={"rotation_deg": 2.0}, **kw)[0]
    assert torch.equal(val_plain["cam_to_world"], val_noisy["cam_to_world"])


def test_a_given_level_skips_the_draw() -> None:
    """``level`` fixes the sample's level (benchmarks/pose_noise_cue.py perturbs at exactly its settings)."""
    P = _random_poses(4000, seed=3)
    out = PoseNoise(rotation_deg=0.5, translation_m=0.01)(P, np.random.default_rng(4), level=1.0)
    rel = out[:, :3, :3].double().numpy() @ P[:, :3, :3].double().numpy().transpose(0, 2, 1)
    assert np.sqrt(np.mean(_angle_deg(rel) ** 2)) == pytest.approx(0.5, rel=0.05)
    assert (out[:, :3, 3] - P[:, :3, 3]).double().numpy().std() == pytest.approx(0.01, rel=0.05)
    assert torch.equal(PoseNoise(0.5)(P, np.random.default_rng(4), level=0.0), P)
