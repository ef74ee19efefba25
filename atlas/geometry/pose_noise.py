"""Camera poses perturbed as a real capture's might be: small random turns and shifts per frame.

A real capture's poses come from SLAM, structure from motion or a motion-capture rig calibrated against
the camera, and are off by a fraction of a degree and a centimetre or so; the built-in rooms' are exact.
:func:`perturb_poses` turns every frame about its own centre by ``N(0, rotation_deg^2)`` degrees about a
uniformly random axis and shifts the centre by ``N(0, translation_m^2)`` metres per axis.
``benchmarks/pose_noise_cue.py`` measures what that does to the photo-consistency cue and to the models
(docs/results.md, "Real captures").
"""

from __future__ import annotations

import math

import numpy as np
import torch

__all__ = ["axis_angle_matrix", "perturb_poses"]


def axis_angle_matrix(axes: np.ndarray, angles_rad: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(N, 3, 3)`` about unit ``axes (N, 3)`` by ``angles_rad (N,)`` (Rodrigues' formula)."""
    a = np.asarray(axes, np.float64)
    t = np.asarray(angles_rad, np.float64)[:, None, None]
    k = np.zeros((len(a), 3, 3))
    k[:, 0, 1], k[:, 0, 2], k[:, 1, 2] = -a[:, 2], a[:, 1], -a[:, 0]
    k = k - k.transpose(0, 2, 1)
    return np.eye(3)[None] + np.sin(t) * k + (1.0 - np.cos(t)) * (k @ k)


def perturb_poses(cam_to_world: torch.Tensor, rotation_deg: float, translation_m: float,
                  rng: np.random.Generator) -> torch.Tensor:
    """``cam_to_world (T, 4, 4)`` -> a perturbed copy (same dtype): each frame rotated about its camera centre by
    ``N(0, rotation_deg^2)`` degrees about a random axis, its centre shifted by ``N(0, translation_m^2)`` m per axis."""
    if cam_to_world.dim() != 3 or tuple(cam_to_world.shape[1:]) != (4, 4):
        raise ValueError(f"perturb_poses: expected cam_to_world (T, 4, 4), got {tuple(cam_to_world.shape)}")
    for name, v in (("rotation_deg", rotation_deg), ("translation_m", translation_m)):
        if not (math.isfinite(float(v)) and float(v) >= 0):
            raise ValueError(f"perturb_poses: {name} must be finite and >= 0, got {v!r}")
    T = cam_to_world.shape[0]
    axes = rng.normal(size=(T, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True).clip(min=1e-12)
    angles = np.radians(rng.normal(0.0, float(rotation_deg), T))
    shifts = rng.normal(0.0, float(translation_m), (T, 3))
    P = cam_to_world.double().numpy().copy()
    P[:, :3, :3] = axis_angle_matrix(axes, angles) @ P[:, :3, :3]
    P[:, :3, 3] += shifts
    return torch.as_tensor(P, dtype=cam_to_world.dtype)
