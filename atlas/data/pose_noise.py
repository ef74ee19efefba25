"""Camera poses perturbed as a real capture's are, applied to training samples (``dataset.pose_noise``).

The built-in rooms come with exact poses: every frame's rays meet the surface they see at the same
point, to a fraction of a pixel. A real capture's poses come from SLAM, structure from motion or a
motion-capture rig calibrated against the camera, and are off by a fraction of a degree and a
centimetre or so. The photo-consistency cue compares the frames' features at the pixel, so such errors
cost it much of its agreement. The census cue alone on the held-out rooms scores F 0.92 with exact
poses, 0.76 with 0.5 degrees and 1 cm per frame and 0.54 with 1 degree and 2 cm
(``benchmarks/pose_noise_cue.py``), and a 3D CNN that only saw exact poses never learns to clean that
up. :class:`PoseNoise` perturbs a training sample's poses, drawn from the sample's own seeded
generator; the ground truth stays where it is:

* per sample, a level ``s ~ U(0, 1)`` (some samples nearly exact, some at the full setting);
* per frame, a rotation about the camera centre by an angle ``N(0, (s rotation_deg)^2)`` degrees about a
  uniformly random axis, and a shift of the centre by ``N(0, (s translation_m)^2)`` metres per axis.

Validation samples and reconstruction never change.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping, Optional

import numpy as np
import torch

__all__ = ["PoseNoise", "axis_angle_matrix"]


def axis_angle_matrix(axes: np.ndarray, angles_rad: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(N, 3, 3)`` about unit ``axes (N, 3)`` by ``angles_rad (N,)`` (Rodrigues' formula)."""
    a = np.asarray(axes, np.float64)
    t = np.asarray(angles_rad, np.float64)[:, None, None]
    k = np.zeros((len(a), 3, 3))
    k[:, 0, 1], k[:, 0, 2], k[:, 1, 2] = -a[:, 2], a[:, 1], -a[:, 0]
    k = k - k.transpose(0, 2, 1)
    return np.eye(3)[None] + np.sin(t) * k + (1.0 - np.cos(t)) * (k @ k)


@dataclass(frozen=True)
class PoseNoise:
    rotation_deg: float = 0.0
    translation_m: float = 0.0

    @staticmethod
    def from_config(cfg: Optional[Mapping[str, Any]]) -> Optional["PoseNoise"]:
        """None for a missing or all-zero config; a ``ValueError`` names an unknown or negative key."""
        if not cfg:
            return None
        known = set(PoseNoise.__dataclass_fields__)
        unknown = sorted(set(cfg) - known)
        if unknown:
            raise ValueError(f"dataset.pose_noise: unknown key(s) {unknown}; known: {sorted(known)}")
        values = {k: float(v) for k, v in cfg.items()}
        if not all(v >= 0 and math.isfinite(v) for v in values.values()):
            raise ValueError(f"dataset.pose_noise: values must be finite and >= 0, got {dict(cfg)}")
        return PoseNoise(**values) if any(values.values()) else None

    def __call__(self, cam_to_world: torch.Tensor, rng: np.random.Generator,
                 level: Optional[float] = None) -> torch.Tensor:
        """``cam_to_world (T, 4, 4)`` -> a perturbed copy (same dtype): rotated about each camera's centre, shifted.

        ``level``: the sample's level (a fraction of the settings); None draws it from ``U(0, 1)`` first.
        """
        if cam_to_world.dim() != 3 or tuple(cam_to_world.shape[1:]) != (4, 4):
            raise ValueError(f"pose_noise: expected cam_to_world (T, 4, 4), got {tuple(cam_to_world.shape)}")
        T = cam_to_world.shape[0]
        level = float(rng.uniform(0.0, 1.0)) if level is None else float(level)
        axes = rng.normal(size=(T, 3))
        axes /= np.linalg.norm(axes, axis=1, keepdims=True).clip(min=1e-12)
        angles = np.radians(rng.normal(0.0, level * self.rotation_deg, T))
        shifts = rng.normal(0.0, level * self.translation_m, (T, 3))
        P = cam_to_world.double().numpy().copy()
        P[:, :3, :3] = axis_angle_matrix(axes, angles) @ P[:, :3, :3]
        P[:, :3, 3] += shifts
        return torch.as_tensor(P, dtype=cam_to_world.dtype)
