"""What a real camera does to a sequence's colours, applied to training frames (``dataset.photometric``).

The built-in rooms are rendered with a fixed exposure, no lens falloff and no sensor noise: every
frame agrees with every other on a surface's colour, which real captures never do (auto-exposure and
white-balance drift, vignetting, noise, motion blur). A model trained on the rendered colours alone
learns that agreement is exact. :class:`Photometric` degrades a training sample's frames the way a
hand-held RGB camera does, drawn from the sample's own seeded generator:

* ``exposure``: per-frame gain ``exp(N(0, exposure))`` (auto-exposure; values clip at 1 like a sensor);
* ``white_balance``: per-frame, per-channel gain ``exp(N(0, white_balance))``;
* ``vignetting``: per-sequence lens falloff ``1 - k r^2``, ``k ~ U(0, vignetting)``, ``r`` the distance
  to the image centre over the half-diagonal (1 in the corners);
* ``noise``: per-sequence sensor noise level ``s ~ U(0, noise)``, each pixel and channel
  ``N(0, s^2 (0.25 + x))`` (read noise plus shot noise growing with the signal ``x``);
* ``blur``: the probability that a frame is motion-blurred, averaged over 2-3 taps one pixel apart
  along a random direction;

then the frames are rounded to 8 bits again. Every setting 0 leaves the frames as they are.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping, Optional

import numpy as np
import torch
import torch.nn.functional as F


@dataclass(frozen=True)
class Photometric:
    exposure: float = 0.0
    white_balance: float = 0.0
    vignetting: float = 0.0
    noise: float = 0.0
    blur: float = 0.0

    @staticmethod
    def from_config(cfg: Optional[Mapping[str, Any]]) -> Optional["Photometric"]:
        """None for a missing or all-zero config; a ``ValueError`` names an unknown or negative key."""
        if not cfg:
            return None
        known = set(Photometric.__dataclass_fields__)
        unknown = sorted(set(cfg) - known)
        if unknown:
            raise ValueError(f"dataset.photometric: unknown key(s) {unknown}; known: {sorted(known)}")
        values = {k: float(v) for k, v in cfg.items()}
        if not all(v >= 0 and math.isfinite(v) for v in values.values()) or values.get("blur", 0.0) > 1:
            raise ValueError(f"dataset.photometric: values must be finite and >= 0 (blur a probability <= 1), got {cfg}")
        return Photometric(**values) if any(values.values()) else None

    def __call__(self, images: torch.Tensor, rng: np.random.Generator) -> torch.Tensor:
        """``images (T, 3, H, W)`` float in [0, 1] -> degraded copy, float in [0, 1] on the 8-bit steps."""
        if images.dim() != 4 or images.shape[1] != 3:
            raise ValueError(f"photometric: expected images (T, 3, H, W), got {tuple(images.shape)}")
        T, _, H, W = images.shape
        x = images.float().clone()
        gain = np.ones((T, 3))
        if self.exposure:
            gain *= np.exp(rng.normal(0.0, self.exposure, (T, 1)))
        if self.white_balance:
            gain *= np.exp(rng.normal(0.0, self.white_balance, (T, 3)))
        if self.exposure or self.white_balance:
            x *= torch.as_tensor(gain, dtype=torch.float32)[:, :, None, None]
        if self.vignetting:
            k = float(rng.uniform(0.0, self.vignetting))
            x *= vignette(H, W, k)
        if self.blur:
            for t in np.flatnonzero(rng.random(T) < self.blur):
                taps = int(rng.integers(2, 4))
                angle = float(rng.uniform(0.0, math.pi))
                x[t] = motion_blur(x[t], taps, angle)
        x.clamp_(0.0, 1.0)
        if self.noise:
            s = float(rng.uniform(0.0, self.noise))
            g = torch.Generator().manual_seed(int(rng.integers(0, 2**62)))
            x += torch.randn(x.shape, generator=g) * (s * torch.sqrt(0.25 + x))
            x.clamp_(0.0, 1.0)
        return torch.round(x * 255.0) / 255.0


def vignette(height: int, width: int, strength: float) -> torch.Tensor:
    """``(H, W)`` factors ``1 - strength r^2``, ``r`` = distance of the pixel centre to the image centre / half-diagonal."""
    v = (torch.arange(height, dtype=torch.float64) + 0.5 - height / 2) / (height / 2)
    u = (torch.arange(width, dtype=torch.float64) + 0.5 - width / 2) / (width / 2)
    r2 = (u[None, :] ** 2 * width ** 2 + v[:, None] ** 2 * height ** 2) / (width ** 2 + height ** 2)
    return (1.0 - strength * r2).float()


def motion_blur(image: torch.Tensor, taps: int, angle: float) -> torch.Tensor:
    """The mean of ``taps`` copies of ``image (C, H, W)`` shifted by 0, 1, ... pixels along ``angle`` (edges replicated)."""
    dx, dy = math.cos(angle), math.sin(angle)
    shifts = [(int(round(i * dx)), int(round(i * dy))) for i in range(taps)]
    m = max(max(abs(a), abs(b)) for a, b in shifts)
    if m == 0:
        return image
    padded = F.pad(image[None], (m, m, m, m), mode="replicate")[0]
    H, W = image.shape[-2:]
    acc = torch.zeros_like(image)
    for sx, sy in shifts:
        acc += padded[:, m + sy:m + sy + H, m + sx:m + sx + W]
    return acc / len(shifts)
