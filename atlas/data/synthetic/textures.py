"""Surface appearance of the synthetic scenes: materials and procedural textures.

A :class:`Material` is a pair of colours mixed by a pattern (stripes, checker,
planks, a colourful noise) and modulated by a tileable value-noise texture
looked up at the in-plane coordinates of axis-aligned surfaces, so the albedo
of a point is the same from every view (:func:`surface_albedo`).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import List, Tuple

import numpy as np

PATTERN_NOISE, PATTERN_STRIPES, PATTERN_CHECKER, PATTERN_PLANKS, PATTERN_COLOURFUL = range(5)


@dataclass
class Material:
    """Appearance of a surface: base colours (RGB in [0, 1]) and a procedural pattern."""

    base: Tuple[float, float, float]
    second: Tuple[float, float, float]
    pattern: int  # one of PATTERN_*
    freq: float  # pattern frequency, cycles per metre
    scale: float  # texture-space scale (texels per metre multiplier)
    offset: Tuple[float, float]  # texture-space offset (texels)
    contrast: float  # amplitude of the noise modulation



TEX_SIZE = 1024  # texels per side of the tileable noise texture
TEX_TEXELS_PER_M = 100.0  # 1 cm texels at scale 1 -> the texture tiles every 10.24 m


def _interp_matrix(size: int, n: int) -> np.ndarray:
    """(size, n) periodic smoothstep interpolation weights from an n-lattice to ``size`` samples."""
    x = (np.arange(size, dtype=np.float64) + 0.5) * n / size
    i0 = np.floor(x).astype(np.int64)
    f = x - i0
    s = f * f * (3.0 - 2.0 * f)
    A = np.zeros((size, n), np.float64)
    A[np.arange(size), i0 % n] += 1.0 - s
    A[np.arange(size), (i0 + 1) % n] += s
    return A


@lru_cache(maxsize=1)
def _noise_texture() -> np.ndarray:
    """A tileable multi-octave value-noise texture, ``(TEX_SIZE * TEX_SIZE, 3)`` float32.

    Row ``v * TEX_SIZE + u`` holds texel ``(u, v)``. Three independent channels,
    each normalised to zero mean and unit standard deviation. Octave periods
    from 256 down to 2 texels (2.56 m .. 2 cm at scale 1), amplitude x0.72 per octave. Fixed seed, so
    identical in every process.
    """
    rng = np.random.default_rng(20200823)
    out = np.zeros((3, TEX_SIZE, TEX_SIZE), np.float64)
    amp = 1.0
    for period in (256, 128, 64, 32, 16, 8, 4, 2):
        n = TEX_SIZE // period
        A = _interp_matrix(TEX_SIZE, n)
        lattice = rng.random((3, n, n))
        out += amp * (A @ lattice @ A.T)  # separable interpolation, (3, T, T)
        amp *= 0.72
    out -= out.mean(axis=(1, 2), keepdims=True)
    out /= out.std(axis=(1, 2), keepdims=True)
    return np.ascontiguousarray(out.transpose(1, 2, 0).reshape(-1, 3).astype(np.float32))


def _sample_texture(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Nearest-texel lookup of the noise texture at texel coordinates ``u, v`` (N,) -> (N, 3)."""
    iu = np.floor(u).astype(np.int64) & (TEX_SIZE - 1)
    iv = np.floor(v).astype(np.int64) & (TEX_SIZE - 1)
    iv *= TEX_SIZE
    iv += iu
    return np.take(_noise_texture(), iv, axis=0)


def plane_coords(points: np.ndarray, axis: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """In-plane coordinates (metres) of points (N, 3) on axis-aligned planes whose normal is along ``axis`` (N,).

    Normal x -> (y, z); normal y -> (x, z); normal z -> (x, y).
    """
    u = np.where(axis == 0, points[:, 1], points[:, 0])
    v = np.where(axis == 2, points[:, 1], points[:, 2])
    return u, v


def surface_albedo(points: np.ndarray, axis: np.ndarray, material: np.ndarray, mats: "MaterialTable") -> np.ndarray:
    """Procedural albedo (N, 3) float32 in [0, 1] at world points (N, 3) metres on planes with normal ``axis``.

    colour = per-material base colour, mixed with a second colour by a pattern
    (stripes, checker, planks) or replaced by a colourful noise, modulated by
    multi-octave value noise looked up at the in-plane coordinates of the hit
    point (a 3D texture for axis-aligned geometry, consistent across views).
    """
    n = len(points)
    if n == 0:
        return np.zeros((0, 3), np.float32)
    pts = np.asarray(points, np.float32)
    um, vm = plane_coords(pts, np.asarray(axis))
    table = mats.packed_t  # (12, M)
    material = np.asarray(material)

    def param(k: int) -> np.ndarray:
        return np.take(table[k], material)

    scale = param(0) * np.float32(TEX_TEXELS_PER_M)
    z = _sample_texture(um * scale + param(1), vm * scale + param(2))  # (N, 3), ~N(0, 1)
    z0, z1, z2 = z[:, 0], z[:, 1], z[:, 2]
    pattern = np.take(mats.pattern, material)
    mix = np.zeros(n, np.float32)
    present = np.bincount(np.asarray(mats.pattern), minlength=5) > 0
    freq = param(3) if present[[PATTERN_STRIPES, PATTERN_CHECKER, PATTERN_PLANKS]].any() else None
    for pat in (PATTERN_STRIPES, PATTERN_CHECKER, PATTERN_PLANKS):
        if not present[pat]:
            continue
        idx = np.flatnonzero(pattern == pat)
        if len(idx) == 0:
            continue
        u, v, f = um[idx], vm[idx], freq[idx]
        if pat == PATTERN_STRIPES:
            mix[idx] = 0.5 + 0.5 * np.sin(np.float32(2 * np.pi) * f * u + 1.5 * z1[idx])
        elif pat == PATTERN_CHECKER:
            mix[idx] = (np.floor(u * f) + np.floor(v * f)) % 2
        else:
            plank = np.floor(v * f)
            jitter = (np.sin(plank * np.float32(12.9898)) * np.float32(43758.5453)) % 1.0
            grain = 0.5 + 0.5 * np.sin(u * np.float32(37.0) + 2.5 * z2[idx] + plank * np.float32(1.7))
            mix[idx] = 0.6 * jitter + 0.4 * grain
    mod = 1.0 + 0.5 * param(4) * z0
    out = np.empty((n, 3), np.float32)
    colourful = np.flatnonzero(pattern == PATTERN_COLOURFUL) if present[PATTERN_COLOURFUL] else None
    for c in range(3):
        base, second = param(6 + c), param(9 + c)
        col = (base + (second - base) * mix) * mod
        if colourful is not None and len(colourful):
            col[colourful] = 0.5 + 0.3 * z[colourful, c] + 0.25 * (base[colourful] - 0.5)
        out[:, c] = col
    return np.clip(out, 0.0, 1.0, out=out)


@dataclass
class MaterialTable:
    """Per-material arrays (M, ...) gathered per pixel in :func:`surface_albedo`."""

    base: np.ndarray
    second: np.ndarray
    pattern: np.ndarray
    freq: np.ndarray
    scale: np.ndarray
    offset: np.ndarray
    contrast: np.ndarray

    @property
    def packed_t(self) -> np.ndarray:
        """(12, M) float32 rows: scale, offset u, offset v, freq, contrast, pattern, base RGB, second RGB."""
        return self._packed_t

    def __post_init__(self) -> None:
        self._packed_t = np.concatenate(
            [
                self.scale[:, None], self.offset, self.freq[:, None], self.contrast[:, None],
                self.pattern[:, None].astype(np.float64), self.base, self.second,
            ],
            axis=1,
        ).astype(np.float32).T.copy()

    @classmethod
    def from_list(cls, mats: List[Material]) -> "MaterialTable":
        return cls(
            base=np.array([m.base for m in mats], np.float32),
            second=np.array([m.second for m in mats], np.float32),
            pattern=np.array([m.pattern for m in mats], np.int32),
            freq=np.array([m.freq for m in mats], np.float32),
            scale=np.array([m.scale for m in mats], np.float64),
            offset=np.array([m.offset for m in mats], np.float64),
            contrast=np.array([m.contrast for m in mats], np.float32),
        )


def _rand_colour(rng: np.random.Generator, lo: float = 0.15, hi: float = 0.95) -> Tuple[float, float, float]:
    return tuple(float(x) for x in rng.uniform(lo, hi, 3))  # type: ignore[return-value]


def _material(rng: np.random.Generator, pattern: int, light: bool = False) -> Material:
    base = _rand_colour(rng, 0.45, 0.95) if light else _rand_colour(rng)
    second = tuple(float(np.clip(c * rng.uniform(0.45, 0.8) + rng.uniform(-0.1, 0.1), 0, 1)) for c in base)
    freq = {PATTERN_STRIPES: rng.uniform(3, 10), PATTERN_CHECKER: rng.uniform(2, 6), PATTERN_PLANKS: rng.uniform(5, 10)}.get(
        pattern, 1.0
    )
    return Material(
        base=base,
        second=second,  # type: ignore[arg-type]
        pattern=pattern,
        freq=float(freq),
        scale=float(rng.uniform(0.6, 1.8)),
        offset=(float(rng.uniform(0, TEX_SIZE)), float(rng.uniform(0, TEX_SIZE))),
        contrast=float(rng.uniform(0.35, 0.7)),
    )
