"""Procedural indoor scenes rendered into ScanNet's export layout.

Each scene is a rectangular or L-shaped room (walls, floor, ceiling, door /
window / picture patches on the walls) furnished with box-built furniture of
several NYU40 classes, scanned by a simulated hand-held camera. Everything is
a function of one integer seed, so the same seed gives byte-identical files.

Conventions (as everywhere in atlas):

* World frame: metric (metres), Z up; the floor is at ``z = 0`` and the room
  sits at a random position in x, y (code must not assume a fixed origin).
* Poses are camera-to-world 4x4 matrices of an OpenCV camera (x right, y down,
  z forward). Pixel ``(u, v)`` (integer column, row) looks along
  ``K^-1 (u, v, 1)`` -- the same convention as :class:`MeshRaycaster`.
* Intrinsics: ``fx = fy = 0.9 * width``, ``cx = width / 2``, ``cy = height / 2``.

Files written per scene ``<out>/synth_XXXX/`` (ScanNet's exporter layout)::

    color/<i>.jpg                 (H, W, 3) RGB, JPEG quality 90
    depth/<i>.png                 (H, W) uint16 millimetres along the camera z axis, 0 = no hit
    label-filt/<i>.png            (H, W) uint16 NYU40 id of the surface seen, 0 = none
    pose/<i>.txt                  4x4 camera-to-world, 4 lines of 4 numbers
    intrinsic/intrinsic_color.txt, intrinsic_depth.txt     4x4, K in the top-left 3x3
    intrinsic/extrinsic_color.txt, extrinsic_depth.txt     4x4 identity
    synth_XXXX_vh_clean_2.labels.ply   GT mesh: float x,y,z, uchar red,green,blue, ushort label
    gt/tsdf_XX.npz                optional ground truth volumes (:mod:`atlas.data.prepare`)
    scene.json                    index, written last: the scene is complete only once it exists

Command line::

    python -m atlas.data.synthetic out=DIR num_scenes=N seed=S [width=320 height=240 ...]
"""

from __future__ import annotations

import io
import json
import math
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from ..io import DataError, PathLike, write_bytes_atomic, write_ply
from .labels import NYU40_ID

GENERATOR_VERSION = 1
DEFAULT_GT_VOXEL_SIZES_M: Tuple[float, ...] = (0.08, 0.16, 0.32)

#: options of :func:`generate_scene` with their defaults (also the CLI keys)
DEFAULT_OPTIONS: Dict[str, Any] = {
    "width": 320,
    "height": 240,
    "num_frames": None,  # None: drawn per scene in [min_frames, max_frames]
    "min_frames": 80,
    "max_frames": 150,
    "max_edge_m": 0.10,
    "l_shape_prob": 0.4,
    "jpeg_quality": 90,
}


# ---------------------------------------------------------------------------
# mesh building
# ---------------------------------------------------------------------------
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


PATTERN_NOISE, PATTERN_STRIPES, PATTERN_CHECKER, PATTERN_PLANKS, PATTERN_COLOURFUL = range(5)


@dataclass
class MeshBuilder:
    """Collects axis-aligned planar patches (parallelograms) and turns them into triangle meshes.

    :meth:`build` subdivides every patch into a grid of cells with edges of at
    most ``max_edge_m``, diagonals included (the GT mesh) or leaves it as two triangles (the mesh
    used for ray casting: the same surface, far fewer triangles). Every vertex
    belongs to exactly one patch, so it has one label, one material and one
    plane axis (the axis of the patch normal).
    """

    patches: List[Tuple[np.ndarray, np.ndarray, np.ndarray, int, int]] = field(default_factory=list)

    def quad(self, origin: Sequence[float], u: Sequence[float], v: Sequence[float], label: int, material: int) -> None:
        """Add the parallelogram ``origin + a u + b v`` (a, b in [0, 1], metres) with normal along ``u x v``."""
        self.patches.append((np.asarray(origin, np.float64), np.asarray(u, np.float64), np.asarray(v, np.float64), int(label), int(material)))

    def transform(self, T: np.ndarray) -> None:
        """Apply a rigid 4x4 transform to every patch (in place)."""
        R, t = T[:3, :3], T[:3, 3]
        self.patches = [(R @ o + t, R @ u, R @ v, lab, mat) for o, u, v, lab, mat in self.patches]

    def box(self, lo: Sequence[float], hi: Sequence[float], label: int, material: int, skip: Sequence[str] = ()) -> None:
        """Add an axis-aligned box ``[lo, hi]`` (metres) with outward normals.

        ``skip`` names faces to leave out: ``"-x" "+x" "-y" "+y" "-z" "+z"``.
        """
        x0, y0, z0 = lo
        x1, y1, z1 = hi
        dx, dy, dz = x1 - x0, y1 - y0, z1 - z0
        faces = {
            "-z": ((x0, y0, z0), (0, dy, 0), (dx, 0, 0)),
            "+z": ((x0, y0, z1), (dx, 0, 0), (0, dy, 0)),
            "-y": ((x0, y0, z0), (dx, 0, 0), (0, 0, dz)),
            "+y": ((x0, y1, z0), (0, 0, dz), (dx, 0, 0)),
            "-x": ((x0, y0, z0), (0, 0, dz), (0, dy, 0)),
            "+x": ((x1, y0, z0), (0, dy, 0), (0, 0, dz)),
        }
        for name, (o, u, v) in faces.items():
            if name not in skip:
                self.quad(np.array(o), np.array(u, float), np.array(v, float), label, material)

    def build(self, max_edge_m: Optional[float] = None) -> Dict[str, np.ndarray]:
        """Triangulate: ``vertices`` (V,3) float64 metres, ``faces`` (F,3) int64 (normals along
        ``u x v``), per-face ``face_label`` uint16 / ``face_material`` int32 / ``face_axis`` int8
        (axis of the normal), per-vertex ``vertex_label``, ``vertex_material``, ``vertex_axis``.

        ``max_edge_m=None``: two triangles per patch.
        """
        verts, faces, flab, fmat, fax, vlab, vmat, vax = [], [], [], [], [], [], [], []
        nv_total = 0
        for origin, u, v, label, material in self.patches:
            if max_edge_m is None:
                nu = nv = 1
            else:
                side = max_edge_m / math.sqrt(2.0)  # so that the cell diagonals are <= max_edge_m too
                nu = max(1, int(math.ceil(np.linalg.norm(u) / side - 1e-9)))
                nv = max(1, int(math.ceil(np.linalg.norm(v) / side - 1e-9)))
            A, B = np.meshgrid(np.linspace(0.0, 1.0, nu + 1), np.linspace(0.0, 1.0, nv + 1), indexing="ij")
            pv = origin + A.reshape(-1, 1) * u + B.reshape(-1, 1) * v
            idx = np.arange((nu + 1) * (nv + 1)).reshape(nu + 1, nv + 1)
            v00, v10 = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel()
            v11, v01 = idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
            tris = np.concatenate([np.stack([v00, v10, v11], 1), np.stack([v00, v11, v01], 1)], 0)
            axis = int(np.argmax(np.abs(np.cross(u, v))))
            verts.append(pv)
            faces.append(tris + nv_total)
            nv_total += len(pv)
            flab.append(np.full(len(tris), label, np.uint16))
            fmat.append(np.full(len(tris), material, np.int32))
            fax.append(np.full(len(tris), axis, np.int8))
            vlab.append(np.full(len(pv), label, np.uint16))
            vmat.append(np.full(len(pv), material, np.int32))
            vax.append(np.full(len(pv), axis, np.int8))
        return {
            "vertices": np.concatenate(verts, 0),
            "faces": np.concatenate(faces, 0).astype(np.int64),
            "face_label": np.concatenate(flab),
            "face_material": np.concatenate(fmat),
            "face_axis": np.concatenate(fax),
            "vertex_label": np.concatenate(vlab),
            "vertex_material": np.concatenate(vmat),
            "vertex_axis": np.concatenate(vax),
        }


# ---------------------------------------------------------------------------
# procedural texture
# ---------------------------------------------------------------------------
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


# ---------------------------------------------------------------------------
# scene layout
# ---------------------------------------------------------------------------
# furniture class (NYU40 name) -> (texture pattern, probability of standing against a wall, relative frequency)
FURNITURE = {
    "bed": (PATTERN_CHECKER, 1.0, 1.0),
    "sofa": (PATTERN_NOISE, 0.9, 1.0),
    "table": (PATTERN_PLANKS, 0.2, 1.5),
    "desk": (PATTERN_PLANKS, 0.9, 1.0),
    "chair": (PATTERN_NOISE, 0.2, 2.0),
    "bookshelf": (PATTERN_PLANKS, 1.0, 1.2),
    "cabinet": (PATTERN_STRIPES, 1.0, 1.2),
    "refrigerator": (PATTERN_NOISE, 1.0, 0.6),
    "dresser": (PATTERN_STRIPES, 1.0, 0.8),
    "night stand": (PATTERN_PLANKS, 1.0, 0.8),
    "box": (PATTERN_NOISE, 0.3, 1.0),
    "counter": (PATTERN_CHECKER, 1.0, 0.5),
}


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


Part = Tuple[Tuple[float, float, float], Tuple[float, float, float], str, int]  # lo, hi (local), class, material slot


def _furniture_parts(kind: str, rng: np.random.Generator) -> Tuple[float, float, List[Part], int]:
    """Boxes of one piece of furniture in its local frame.

    Local frame: footprint ``[-w/2, w/2] x [-d/2, d/2]``, floor at z = 0, the
    back (the side that goes against a wall) at ``+y``. Returns ``(w, d, parts,
    num_material_slots)``; each part is ``(lo, hi, class name, slot)``.
    """
    parts: List[Part] = []
    U = rng.uniform

    def add(lo, hi, name=kind, slot=0):
        parts.append((tuple(float(x) for x in lo), tuple(float(x) for x in hi), name, slot))

    if kind == "bed":
        w, d, h = U(1.0, 1.8), U(1.9, 2.1), U(0.4, 0.55)
        add((-w / 2, -d / 2, 0), (w / 2, d / 2, h))
        add((-w / 2, d / 2 - 0.06, h), (w / 2, d / 2, U(0.9, 1.2)), slot=1)
        npil = 2 if w > 1.3 else 1
        pw = (w - 0.2) / npil - 0.05
        for k in range(npil):
            x0 = -w / 2 + 0.1 + k * (pw + 0.05)
            add((x0, d / 2 - 0.5, h), (x0 + pw, d / 2 - 0.12, h + 0.14), "pillow", 2)
        return w, d, parts, 3
    if kind == "sofa":
        w, d = U(1.6, 2.4), U(0.8, 1.0)
        seat, back, arm = U(0.4, 0.46), U(0.8, 0.9), 0.15
        add((-w / 2 + arm, -d / 2, 0), (w / 2 - arm, d / 2 - 0.2, seat))
        add((-w / 2, d / 2 - 0.2, 0), (w / 2, d / 2, back))
        add((-w / 2, -d / 2, 0), (-w / 2 + arm, d / 2 - 0.2, 0.6))
        add((w / 2 - arm, -d / 2, 0), (w / 2, d / 2 - 0.2, 0.6))
        return w, d, parts, 1
    if kind in ("table", "desk"):
        if kind == "table":
            w, d, h = U(0.8, 1.8), U(0.6, 1.0), U(0.72, 0.78)
        else:
            w, d, h = U(1.0, 1.6), U(0.5, 0.8), U(0.72, 0.76)
        add((-w / 2, -d / 2, h - 0.04), (w / 2, d / 2, h))
        if kind == "table":
            leg = 0.05
            for sx in (-1, 1):
                for sy in (-1, 1):
                    cx, cy = sx * (w / 2 - leg), sy * (d / 2 - leg)
                    add((cx - leg / 2, cy - leg / 2, 0), (cx + leg / 2, cy + leg / 2, h - 0.04))
        else:
            add((-w / 2, -d / 2 + 0.02, 0), (-w / 2 + 0.03, d / 2 - 0.02, h - 0.04))
            add((w / 2 - 0.4, -d / 2 + 0.02, 0), (w / 2, d / 2 - 0.02, h - 0.04), slot=1)
        return w, d, parts, 2
    if kind == "chair":
        w = d = U(0.4, 0.5)
        seat, top, leg = U(0.43, 0.48), U(0.85, 1.0), 0.04
        add((-w / 2, -d / 2, seat - 0.04), (w / 2, d / 2, seat))
        for sx in (-1, 1):
            for sy in (-1, 1):
                cx, cy = sx * (w / 2 - leg), sy * (d / 2 - leg)
                add((cx - leg / 2, cy - leg / 2, 0), (cx + leg / 2, cy + leg / 2, seat - 0.04))
        add((-w / 2, d / 2 - 0.04, seat), (w / 2, d / 2, top), slot=1)
        return w, d, parts, 2
    if kind == "bookshelf":
        w, d, h = U(0.6, 1.2), U(0.3, 0.4), U(1.6, 2.2)
        t = 0.03
        add((-w / 2, -d / 2, 0), (-w / 2 + t, d / 2, h))
        add((w / 2 - t, -d / 2, 0), (w / 2, d / 2, h))
        add((-w / 2 + t, d / 2 - t, 0), (w / 2 - t, d / 2, h))
        nshelf = max(3, int(h / 0.36))
        gap = h / nshelf
        for k in range(nshelf + 1):
            z = min(k * gap, h - t)
            add((-w / 2 + t, -d / 2, z), (w / 2 - t, d / 2 - t, z + t))
            if k < nshelf and rng.random() < 0.75:
                bw = U(0.4, 0.95) * (w - 2 * t)
                x0 = -w / 2 + t + U(0, w - 2 * t - bw)
                add((x0, -d / 2 + U(0.02, 0.08), z + t), (x0 + bw, d / 2 - t, z + t + U(0.6, 0.85) * (gap - t)), "books", 1)
        return w, d, parts, 2
    if kind in ("cabinet", "refrigerator", "dresser", "night stand", "counter"):
        dims = {
            "cabinet": ((0.5, 1.2), (0.4, 0.6), (0.8, 2.0)),
            "refrigerator": ((0.6, 0.9), (0.6, 0.75), (1.6, 1.9)),
            "dresser": ((0.8, 1.4), (0.45, 0.55), (0.8, 1.1)),
            "night stand": ((0.4, 0.55), (0.35, 0.45), (0.5, 0.65)),
            "counter": ((1.2, 2.5), (0.55, 0.65), (0.88, 0.94)),
        }[kind]
        w, d, h = (U(*r) for r in dims)
        add((-w / 2, -d / 2, 0), (w / 2, d / 2, h))
        if kind in ("cabinet", "refrigerator"):
            hz = h * U(0.45, 0.6)
            add((w / 2 - 0.1, -d / 2 - 0.03, hz - 0.15), (w / 2 - 0.07, -d / 2, hz + 0.15), slot=1)
        return w, d, parts, 2
    if kind == "box":
        w, d = U(0.25, 0.6), U(0.25, 0.6)
        add((-w / 2, -d / 2, 0), (w / 2, d / 2, U(0.2, 0.6)))
        return w, d, parts, 1
    raise ValueError(f"unknown furniture kind {kind!r}")


def _rotate_box(lo, hi, quarter_turns: int, centre_xy) -> Tuple[np.ndarray, np.ndarray]:
    """World box of a local box rotated by ``quarter_turns * 90`` degrees about z and moved to ``centre_xy``."""
    c, s = [(1, 0), (0, 1), (-1, 0), (0, -1)][quarter_turns % 4]
    R = np.array([[c, -s], [s, c]], np.float64)
    corners = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [lo[0], hi[1]], [hi[0], hi[1]]], np.float64) @ R.T
    lo_w = np.array([*(corners.min(0) + centre_xy), lo[2]])
    hi_w = np.array([*(corners.max(0) + centre_xy), hi[2]])
    return lo_w, hi_w


@dataclass
class Room:
    """Room geometry in the room's local frame (floor rectangle(s) starting at (0, 0))."""

    outline: np.ndarray  # (P, 2) counter-clockwise corners
    floor_rects: List[Tuple[float, float, float, float]]  # (x0, y0, x1, y1)
    height: float
    notch: Optional[Tuple[float, float, float, float]]  # removed corner rectangle of an L-shape
    walk_rect: Tuple[float, float, float, float]  # rectangle inside the room the camera path stays in

    @property
    def bbox(self) -> Tuple[float, float, float, float]:
        return (float(self.outline[:, 0].min()), float(self.outline[:, 1].min()), float(self.outline[:, 0].max()), float(self.outline[:, 1].max()))

    def contains_rect(self, r: Tuple[float, float, float, float], margin: float = 0.01) -> bool:
        x0, y0, x1, y1 = self.bbox
        if r[0] < x0 + margin or r[1] < y0 + margin or r[2] > x1 - margin or r[3] > y1 - margin:
            return False
        if self.notch is not None and _rects_overlap(r, self.notch, margin):
            return False
        return True


def _rects_overlap(a, b, clearance: float = 0.0) -> bool:
    return not (a[2] + clearance <= b[0] or b[2] + clearance <= a[0] or a[3] + clearance <= b[1] or b[3] + clearance <= a[1])


def _make_room(rng: np.random.Generator, l_shape_prob: float) -> Room:
    H = float(rng.uniform(2.4, 3.0))
    if rng.random() < l_shape_prob:
        W, D = float(rng.uniform(4.5, 8.0)), float(rng.uniform(4.5, 8.0))
        nw, nd = float(rng.uniform(0.3, 0.5)) * W, float(rng.uniform(0.3, 0.5)) * D
        outline = np.array([(0, 0), (W, 0), (W, D - nd), (W - nw, D - nd), (W - nw, D), (0, D)], np.float64)
        rects = [(0.0, 0.0, W, D - nd), (0.0, D - nd, W - nw, D)]
        strip_a, strip_b = (0.0, 0.0, W, D - nd), (0.0, 0.0, W - nw, D)
        area = lambda r: (r[2] - r[0]) * (r[3] - r[1])  # noqa: E731
        walk = strip_a if area(strip_a) >= area(strip_b) else strip_b
        return Room(outline, rects, H, (W - nw, D - nd, W, D), walk)
    W, D = float(rng.uniform(3.0, 8.0)), float(rng.uniform(3.0, 8.0))
    outline = np.array([(0, 0), (W, 0), (W, D), (0, D)], np.float64)
    return Room(outline, [(0.0, 0.0, W, D)], H, None, (0.0, 0.0, W, D))


def _camera_path(room: Room, num_frames: int, rng: np.random.Generator) -> Tuple[np.ndarray, np.ndarray]:
    """Camera-to-world poses (T, 4, 4) in the room frame, plus the path's xy samples (for furniture keep-out).

    A hand-held scan: an elliptic loop inside ``room.walk_rect`` at least
    ~0.8 m from the walls, a few cm between frames (a partial loop in big
    rooms), height 1.25-1.75 m with a small bob, looking forwards and
    diagonally outwards with a wide slow yaw sweep, pitched about 6-31 degrees
    down, slight roll.
    """
    x0, y0, x1, y1 = room.walk_rect
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    a_max = max(0.15, (x1 - x0) / 2 - 0.8)
    b_max = max(0.15, (y1 - y0) / 2 - 0.8)
    shrink = rng.uniform(0.55, 0.9)
    a, b = a_max * shrink, b_max * shrink
    perimeter = math.pi * (3 * (a + b) - math.sqrt((3 * a + b) * (a + 3 * b)))
    step = rng.uniform(0.035, 0.07)
    frac = min(1.0, num_frames * step / perimeter)
    t0 = rng.uniform(0, 2 * math.pi)
    direction = 1 if rng.random() < 0.5 else -1
    s = np.arange(num_frames) / max(1, num_frames - 1)
    theta = t0 + direction * 2 * math.pi * frac * s
    wob_phase = rng.uniform(0, 2 * math.pi)
    wob = 1.0 + 0.08 * np.sin(3 * theta + wob_phase)
    px = cx + a * wob * np.cos(theta)
    py = cy + b * wob * np.sin(theta)
    h0 = rng.uniform(1.25, 1.75)
    pz = h0 + 0.04 * np.sin(2 * math.pi * s * rng.uniform(2, 5) + rng.uniform(0, 6.3))
    # heading along the path; look diagonally outwards-forwards and sweep wide both ways
    heading = np.unwrap(np.arctan2(np.gradient(py), np.gradient(px))) if num_frames > 1 else theta + direction * math.pi / 2
    outward_bias = np.radians(rng.uniform(25, 60))
    amp = np.radians(rng.uniform(50, 85))
    cycles = rng.uniform(1.0, 2.5)
    yaw = heading - direction * outward_bias + amp * np.sin(2 * math.pi * cycles * s + rng.uniform(0, 6.3))
    pitch = np.radians(rng.uniform(12, 25)) + np.radians(6) * np.sin(2 * math.pi * s * rng.uniform(1, 3) + rng.uniform(0, 6.3))
    roll = np.radians(2.5) * np.sin(2 * math.pi * s * rng.uniform(1, 3) + rng.uniform(0, 6.3))
    poses = np.zeros((num_frames, 4, 4))
    for k in range(num_frames):
        f = np.array([math.cos(yaw[k]) * math.cos(pitch[k]), math.sin(yaw[k]) * math.cos(pitch[k]), -math.sin(pitch[k])])
        r = np.cross(f, [0.0, 0.0, 1.0])
        r /= np.linalg.norm(r)
        dwn = np.cross(f, r)
        # roll about the optical axis
        cr, sr = math.cos(roll[k]), math.sin(roll[k])
        r, dwn = cr * r + sr * dwn, -sr * r + cr * dwn
        poses[k, :3, 0], poses[k, :3, 1], poses[k, :3, 2] = r, dwn, f
        poses[k, :3, 3] = (px[k], py[k], pz[k])
        poses[k, 3, 3] = 1.0
    # dense samples of the path (without the bob) for the furniture keep-out test
    th = t0 + direction * 2 * math.pi * frac * np.linspace(0, 1, 4 * num_frames)
    wd = 1.0 + 0.08 * np.sin(3 * th + wob_phase)
    path_xy = np.stack([cx + a * wd * np.cos(th), cy + b * wd * np.sin(th)], 1)
    return poses, path_xy


def _rect_point_distance(r, pts: np.ndarray) -> np.ndarray:
    c = np.array([(r[0] + r[2]) / 2, (r[1] + r[3]) / 2])
    h = np.array([(r[2] - r[0]) / 2, (r[3] - r[1]) / 2])
    return np.linalg.norm(np.maximum(np.abs(pts - c) - h, 0.0), axis=1)


@dataclass
class SceneModel:
    """A synthetic scene: mesh with per-face labels and materials, camera poses (world frame)."""

    mesh: Dict[str, np.ndarray]  # GT mesh, edges <= max_edge_m (see MeshBuilder.build)
    render_mesh: Dict[str, np.ndarray]  # the same surface, two triangles per patch, for ray casting
    materials: MaterialTable
    poses: np.ndarray  # (T, 4, 4) camera-to-world
    light_m: np.ndarray  # (3,) point light position
    room_min_m: np.ndarray
    room_max_m: np.ndarray
    num_objects: int


def build_scene(scene_seed: int, num_frames: Optional[int] = None, min_frames: int = 80, max_frames: int = 150,
                max_edge_m: float = 0.10, l_shape_prob: float = 0.4) -> SceneModel:
    """Lay out one room, furnish it and plan its camera path; deterministic in ``scene_seed``."""
    rng = np.random.default_rng(int(scene_seed))
    if num_frames is None:
        num_frames = int(rng.integers(min_frames, max_frames + 1))
    else:
        rng.integers(0, 2)  # keep the random stream the same length either way
    room = _make_room(rng, l_shape_prob)
    H = room.height
    poses, path_xy = _camera_path(room, int(num_frames), rng)
    keepout = 0.55

    mats: List[Material] = []

    def new_mat(pattern: int, light: bool = False) -> int:
        mats.append(_material(rng, pattern, light))
        return len(mats) - 1

    mb = MeshBuilder()
    lab = NYU40_ID
    # -- structure -----------------------------------------------------------
    wall_mat = new_mat(PATTERN_STRIPES if rng.random() < 0.4 else PATTERN_NOISE, light=True)
    floor_mat = new_mat(PATTERN_PLANKS if rng.random() < 0.5 else PATTERN_CHECKER)
    ceil_mat = new_mat(PATTERN_NOISE, light=True)
    for (x0, y0, x1, y1) in room.floor_rects:
        mb.quad((x0, y0, 0.0), (x1 - x0, 0, 0), (0, y1 - y0, 0), lab["floor"], floor_mat)
        mb.quad((x0, y0, H), (0, y1 - y0, 0), (x1 - x0, 0, 0), lab["ceiling"], ceil_mat)
    P = len(room.outline)
    walls = []
    for k in range(P):
        p0, p1 = room.outline[k], room.outline[(k + 1) % P]
        e = p1 - p0
        length = float(np.linalg.norm(e))
        d = e / length
        inward = np.array([-d[1], d[0]])
        walls.append((p0, d, inward, length))
        mb.quad((p0[0], p0[1], 0.0), (0, 0, H), (e[0], e[1], 0.0), lab["wall"], wall_mat)

    obstacles: List[Tuple[float, float, float, float]] = []
    # -- wall patches: doors, windows, pictures -------------------------------
    used: Dict[int, List[Tuple[float, float]]] = {k: [] for k in range(P)}
    patch_specs = [("door", 1.0 if rng.random() < 0.8 else 0.0), ("window", rng.uniform(0, 2.5)), ("picture", rng.uniform(0, 3.5))]
    for kind, count in patch_specs:
        for _ in range(int(round(count))):
            if kind == "door":
                pw, ph, z0, depth = rng.uniform(0.8, 1.0), rng.uniform(2.0, min(2.1, H - 0.2)), 0.0, 0.04
            elif kind == "window":
                pw, ph, z0, depth = rng.uniform(0.8, 1.5), rng.uniform(0.9, 1.3), rng.uniform(0.8, 1.0), 0.03
            else:
                pw, ph, depth = rng.uniform(0.4, 1.0), rng.uniform(0.3, 0.8), 0.02
                z0 = rng.uniform(1.3, 1.7) - ph / 2
            for _try in range(10):
                k = int(rng.integers(0, P))
                p0, d, inward, length = walls[k]
                if length < pw + 0.4:
                    continue
                s0 = float(rng.uniform(0.2, length - pw - 0.2))
                if any(not (s0 + pw + 0.1 <= a or b + 0.1 <= s0) for a, b in used[k]):
                    continue
                used[k].append((s0, s0 + pw))
                q0, q1 = p0 + d * s0, p0 + d * (s0 + pw)
                i0, i1 = q0 + inward * depth, q1
                lo = (min(q0[0], q1[0], i0[0], i1[0]), min(q0[1], q1[1], i0[1], i1[1]), z0)
                hi = (max(q0[0], q1[0], i0[0], i1[0]), max(q0[1], q1[1], i0[1], i1[1]), z0 + ph)
                ax = int(np.argmax(np.abs(inward)))
                back = ("+" if inward[ax] < 0 else "-") + "xy"[ax]
                skip = [back] + (["-z"] if z0 <= 1e-9 else [])
                patt = {"door": PATTERN_PLANKS, "window": PATTERN_CHECKER, "picture": PATTERN_COLOURFUL}[kind]
                mb.box(lo, hi, lab[kind], new_mat(patt), skip=skip)
                if kind == "door":  # keep the door's swing area free of furniture
                    far = q0 + inward * 0.9, q1 + inward * 0.9
                    xs = [q0[0], q1[0], far[0][0], far[1][0]]
                    ys = [q0[1], q1[1], far[0][1], far[1][1]]
                    obstacles.append((min(xs), min(ys), max(xs), max(ys)))
                break

    # -- furniture -------------------------------------------------------------
    kinds = list(FURNITURE)
    weights = np.array([FURNITURE[k][2] for k in kinds])
    weights = weights / weights.sum()
    x0, y0, x1, y1 = room.bbox
    area = sum((r[2] - r[0]) * (r[3] - r[1]) for r in room.floor_rects)
    target = int(np.clip(round(area / rng.uniform(2.5, 4.0)), 4, 14))
    # make sure a tall occluder is attempted first
    order = [str(rng.choice(["bookshelf", "cabinet", "refrigerator"]))]
    order += [str(kinds[int(i)]) for i in rng.choice(len(kinds), size=target - 1, p=weights)]
    num_objects = 0
    for kind in order:
        pattern, wall_prob, _ = FURNITURE[kind]
        w, dd, parts, nslots = _furniture_parts(kind, rng)
        slots = [new_mat(pattern)] + [new_mat(int(rng.integers(0, 5))) for _ in range(nslots - 1)]
        against = rng.random() < wall_prob
        for _try in range(25):
            if against:
                k = int(rng.integers(0, P))
                p0, d, inward, length = walls[k]
                if length < w + 0.1:
                    continue
                s0 = float(rng.uniform(w / 2 + 0.03, length - w / 2 - 0.03))
                centre = p0 + d * s0 + inward * (dd / 2 + 0.05)  # clear of wall patches (<= 4 cm deep)
                # local +y (back) must point outwards: (-sin a, cos a) = -inward
                turns = int(round(math.atan2(inward[0], -inward[1]) / (math.pi / 2))) % 4
            else:
                centre = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)])
                turns = int(rng.integers(0, 4))
            boxes = [(*_rotate_box(lo, hi, turns, centre), name, slot) for lo, hi, name, slot in parts]
            fx0 = min(b[0][0] for b in boxes)
            fy0 = min(b[0][1] for b in boxes)
            fx1 = max(b[1][0] for b in boxes)
            fy1 = max(b[1][1] for b in boxes)
            rect = (fx0, fy0, fx1, fy1)
            if not room.contains_rect(rect):
                continue
            if any(_rects_overlap(rect, o, 0.05) for o in obstacles):
                continue
            if _rect_point_distance(rect, path_xy).min() < keepout:
                continue
            obstacles.append(rect)
            for lo, hi, name, slot in boxes:
                mb.box(lo, hi, lab[name], slots[slot], skip=["-z"] if lo[2] <= 1e-9 else [])
            num_objects += 1
            break

    # -- place the room in the world: random quarter turn and xy offset ------
    turns = int(rng.integers(0, 4))
    c, s = [(1, 0), (0, 1), (-1, 0), (0, -1)][turns]
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:2, 3] = rng.uniform(-6.0, 6.0, 2)
    mb.transform(T)
    mesh = mb.build(max_edge_m)
    render_mesh = mb.build(None)
    poses = T[None] @ poses
    light = T[:3, :3] @ np.array([(x0 + x1) / 2, (y0 + y1) / 2, H - 0.3]) + T[:3, 3]
    return SceneModel(
        mesh=mesh,
        render_mesh=render_mesh,
        materials=MaterialTable.from_list(mats),
        poses=poses,
        light_m=light,
        room_min_m=mesh["vertices"].min(0),
        room_max_m=mesh["vertices"].max(0),
        num_objects=num_objects,
    )


# ---------------------------------------------------------------------------
# rendering
# ---------------------------------------------------------------------------
def camera_intrinsics(width: int, height: int) -> np.ndarray:
    """K (3, 3) of the synthetic camera: fx = fy = 0.9 * width, principal point (width/2, height/2)."""
    return np.array([[0.9 * width, 0.0, width / 2.0], [0.0, 0.9 * width, height / 2.0], [0.0, 0.0, 1.0]])


def shade(points: np.ndarray, normals: np.ndarray, cam_centre: np.ndarray, light_m: np.ndarray) -> np.ndarray:
    """Lambertian shading factor (N,) float32 of world points (N, 3) with face normals (N, 3).

    A point light at ``light_m`` (world, metres) with a soft distance fall-off,
    plus ambient; normals are flipped to face the camera centre.
    """
    P = np.ascontiguousarray(np.asarray(points, np.float32).T)
    Nn = np.ascontiguousarray(np.asarray(normals, np.float32).T)
    cx, cy, cz = (np.float32(v) for v in cam_centre)
    lx, ly, lz = (np.float32(v) for v in light_m)
    lxv, lyv, lzv = lx - P[0], ly - P[1], lz - P[2]
    facing = (cx - P[0]) * Nn[0] + (cy - P[1]) * Nn[1] + (cz - P[2]) * Nn[2]
    ndotl = lxv * Nn[0] + lyv * Nn[1] + lzv * Nn[2]
    ndotl = np.where(facing < 0, -ndotl, ndotl)
    d2 = lxv * lxv + lyv * lyv + lzv * lzv + np.float32(1e-6)
    lam = np.maximum(ndotl, np.float32(0.0)) / np.sqrt(d2)
    return np.float32(0.35) + np.float32(0.75) * lam / (np.float32(1.0) + np.float32(0.05) * d2)


class Renderer:
    """Renders a :class:`SceneModel` with :class:`~atlas.geometry.raycast.MeshRaycaster`'s ray-casting scene.

    Camera rays are precomputed once per image size: pixel ``(u, v)`` looks along
    ``K^-1 (u, v, 1)`` (camera z component 1, so the ray parameter is the depth).
    """

    def __init__(self, model: "SceneModel", intrinsics: np.ndarray, height: int, width: int) -> None:
        import open3d as o3d

        from ..geometry.raycast import MeshRaycaster

        self._o3d = o3d
        self.model = model
        self.height, self.width = int(height), int(width)
        self.intrinsics = np.asarray(intrinsics, np.float64)
        self.raycaster = MeshRaycaster(model.render_mesh["vertices"], model.render_mesh["faces"])
        u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
        pix = np.stack([u, v, np.ones_like(u)], -1).reshape(-1, 3)
        self._dirs_cam_t = np.ascontiguousarray((pix @ np.linalg.inv(self.intrinsics).T).T.astype(np.float32))  # (3, HW)
        self._rays = np.empty((height * width, 6), np.float32)

    def render(self, cam_to_world: np.ndarray) -> Dict[str, np.ndarray]:
        """Ray cast one view.

        Returns ``color`` (H,W,3) uint8, ``depth`` (H,W) float32 metres along the
        camera z axis (0 = no hit), ``label`` (H,W) uint16 NYU40 (0 = no hit),
        ``face_id`` (H,W) int64 (-1 = no hit).
        """
        H, W = self.height, self.width
        T = np.asarray(cam_to_world, np.float64)
        origin = T[:3, 3].astype(np.float32)
        R = T[:3, :3].astype(np.float32)
        d = self._dirs_cam_t  # (3, HW) camera-frame directions
        rays = self._rays
        rays[:, :3] = origin
        for a in range(3):  # world directions, component by component (fast on contiguous rows)
            rays[:, 3 + a] = R[a, 0] * d[0] + R[a, 1] * d[1] + R[a, 2] * d[2]
        dirs = rays[:, 3:]
        ans = self.raycaster.scene.cast_rays(self._o3d.core.Tensor.from_numpy(rays))
        t_hit = ans["t_hit"].numpy()
        hit = np.isfinite(t_hit)
        all_hit = bool(hit.all())
        t = t_hit if all_hit else np.where(hit, t_hit, np.float32(0.0))
        face = ans["primitive_ids"].numpy().astype(np.int64)
        if not all_hit:
            face[~hit] = -1
        fh = np.maximum(face, 0)  # misses are zeroed below
        pts = dirs * t[:, None]
        pts += origin
        nrm = ans["primitive_normals"].numpy()
        mesh = self.model.render_mesh
        albedo = surface_albedo(pts, np.take(mesh["face_axis"], fh), np.take(mesh["face_material"], fh), self.model.materials)
        col = albedo * shade(pts, nrm, T[:3, 3], self.model.light_m)[:, None]
        color = np.clip(col * 255.0 + 0.5, 0, 255).astype(np.uint8)
        label = np.take(mesh["face_label"], fh)
        if not all_hit:
            color[~hit] = 0
            label[~hit] = 0
        depth = t.astype(np.float32)
        return {
            "color": color.reshape(H, W, 3),
            "depth": depth.reshape(H, W),
            "label": label.reshape(H, W),
            "face_id": face.reshape(H, W),
        }


def format_matrix(M: np.ndarray) -> str:
    """A 4x4 (or 3x3) matrix as ScanNet writes it: one row per line, space separated."""
    return "".join(" ".join(f"{float(v):.6f}" for v in row) + "\n" for row in np.asarray(M))


def _parse_matrix(text: str) -> np.ndarray:
    return np.array([[float(v) for v in line.split()] for line in text.strip().splitlines()], np.float64)


def _png_bytes(array: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(array).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def _jpeg_bytes(array: np.ndarray, quality: int) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(array).save(buf, format="JPEG", quality=int(quality))
    return buf.getvalue()


# ---------------------------------------------------------------------------
# scenes on disk
# ---------------------------------------------------------------------------
def scene_name(index: int) -> str:
    return f"synth_{int(index):04d}"


def scene_seed_for(seed: int, index: int) -> int:
    """The seed of scene ``index`` of a dataset with base ``seed``: depends only on (seed, index)."""
    return int(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, int(index)]).generate_state(1, np.uint64)[0] >> 1)


def _generator_record(scene_seed: int, options: Dict[str, Any]) -> Dict[str, Any]:
    opts = {k: options[k] for k in sorted(DEFAULT_OPTIONS)}
    return json.loads(json.dumps({"name": "atlas.data.synthetic", "version": GENERATOR_VERSION, "scene_seed": int(scene_seed), "options": opts}))


def _read_index(scene_dir: Path) -> Optional[Dict[str, Any]]:
    try:
        return json.loads((scene_dir / "scene.json").read_text())
    except (OSError, ValueError):
        return None


def _remove_stale_outputs(scene_dir: Path, num_frames: int) -> None:
    """Before regenerating: delete frames with an index >= num_frames and the GT volumes of an earlier generation."""
    for sub, ext in (("color", ".jpg"), ("depth", ".png"), ("label-filt", ".png"), ("pose", ".txt")):
        folder = scene_dir / sub
        if not folder.is_dir():
            continue
        for p in folder.iterdir():
            if p.suffix == ext and p.stem.isdigit() and int(p.stem) >= num_frames:
                p.unlink()
    gt = scene_dir / "gt"
    if gt.is_dir():
        for p in gt.glob("tsdf_*.npz"):
            p.unlink()


def generate_scene(
    out_dir: PathLike,
    scene_seed: int,
    name: Optional[str] = None,
    gt_voxel_sizes_m: Optional[Sequence[float]] = DEFAULT_GT_VOXEL_SIZES_M,
    overwrite: bool = False,
    **options: Any,
) -> Path:
    """Render one synthetic scene into ``out_dir / name`` (default name ``synth_<scene_seed>``).

    Args:
        out_dir: dataset folder; the scene goes into a sub-folder.
        scene_seed: the only source of randomness of the scene.
        name: scene folder name.
        gt_voxel_sizes_m: voxel sizes (metres) of the ground truth TSDF to prepare
            (:func:`atlas.data.prepare.prepare_scene_gt`), or None / [] for none.
        overwrite: regenerate even when a complete scene with the same parameters exists.
        **options: see :data:`DEFAULT_OPTIONS` (width, height, num_frames, min_frames,
            max_frames, max_edge_m, l_shape_prob, jpeg_quality).

    Returns:
        The scene folder. A complete scene (``scene.json`` present, written last,
        with the same generator parameters and the requested GT sizes) is skipped.
    """
    unknown = set(options) - set(DEFAULT_OPTIONS)
    if unknown:
        raise TypeError(f"unknown synthetic scene options: {sorted(unknown)}")
    opts = {**DEFAULT_OPTIONS, **options}
    name = name or f"synth_{int(scene_seed)}"
    scene_dir = Path(out_dir) / name
    record = _generator_record(scene_seed, opts)
    gt_sizes = [float(v) for v in (gt_voxel_sizes_m or [])]

    index = None if overwrite else _read_index(scene_dir)
    if index is not None and index.get("generator") == record:
        have = [float(v) for v in index.get("gt_voxel_sizes_m", [])]
        if all(any(abs(h - v) < 1e-9 for h in have) for v in gt_sizes):
            return scene_dir
        _prepare(scene_dir, gt_sizes, record)
        return scene_dir

    # (re)generate: first make sure the scene no longer looks complete
    (scene_dir / "scene.json").unlink(missing_ok=True)
    width, height = int(opts["width"]), int(opts["height"])
    model = build_scene(
        scene_seed,
        num_frames=opts["num_frames"],
        min_frames=int(opts["min_frames"]),
        max_frames=int(opts["max_frames"]),
        max_edge_m=float(opts["max_edge_m"]),
        l_shape_prob=float(opts["l_shape_prob"]),
    )
    _remove_stale_outputs(scene_dir, len(model.poses))
    K = camera_intrinsics(width, height)
    K4 = np.eye(4)
    K4[:3, :3] = K
    k_text = format_matrix(K4)
    K = _parse_matrix(k_text)[:3, :3]  # render with exactly what the files say
    for sub in ("color", "depth", "label-filt", "pose", "intrinsic"):
        (scene_dir / sub).mkdir(parents=True, exist_ok=True)
    write_bytes_atomic(scene_dir / "intrinsic" / "intrinsic_color.txt", k_text.encode())
    write_bytes_atomic(scene_dir / "intrinsic" / "intrinsic_depth.txt", k_text.encode())
    eye = format_matrix(np.eye(4)).encode()
    write_bytes_atomic(scene_dir / "intrinsic" / "extrinsic_color.txt", eye)
    write_bytes_atomic(scene_dir / "intrinsic" / "extrinsic_depth.txt", eye)

    mesh = model.mesh
    renderer = Renderer(model, K, height, width)
    quality = int(opts["jpeg_quality"])

    def write_frame(i: int, frame: Dict[str, np.ndarray], pose_text: str) -> None:
        depth_mm = np.clip(np.round(frame["depth"].astype(np.float64) * 1000.0), 0, 65535).astype(np.uint16)
        write_bytes_atomic(scene_dir / "color" / f"{i}.jpg", _jpeg_bytes(frame["color"], quality))
        write_bytes_atomic(scene_dir / "depth" / f"{i}.png", _png_bytes(depth_mm))
        write_bytes_atomic(scene_dir / "label-filt" / f"{i}.png", _png_bytes(frame["label"]))
        write_bytes_atomic(scene_dir / "pose" / f"{i}.txt", pose_text.encode())

    with ThreadPoolExecutor(max_workers=2) as pool:
        futures = []
        for i, pose in enumerate(model.poses):
            pose_text = format_matrix(pose)
            pose = _parse_matrix(pose_text)
            frame = renderer.render(pose)
            futures.append(pool.submit(write_frame, i, frame, pose_text))
            if len(futures) > 8:
                futures.pop(0).result()
        # GT mesh: colours = albedo under a uniform light
        albedo = surface_albedo(mesh["vertices"], mesh["vertex_axis"].astype(np.int64), mesh["vertex_material"], model.materials)
        colors = np.clip(albedo * 255.0 + 0.5, 0, 255).astype(np.uint8)
        mesh_future = pool.submit(
            write_ply,
            scene_dir / f"{name}_vh_clean_2.labels.ply",
            mesh["vertices"],
            mesh["faces"],
            colors,
            {"label": mesh["vertex_label"].astype(np.uint16)},
        )
        for f in futures:
            f.result()
        mesh_future.result()
    # exactly what the PLY holds (float32 positions), so re-preparing from the file gives the same labels
    gt_mesh = {"vertices": mesh["vertices"].astype(np.float32).astype(np.float64), "faces": mesh["faces"], "label": mesh["vertex_label"]}
    _prepare(scene_dir, gt_sizes, record, gt_mesh)
    return scene_dir


def _prepare(scene_dir: Path, gt_sizes: List[float], record: Dict[str, Any], gt_mesh: Optional[Dict[str, np.ndarray]] = None) -> None:
    """Prepare the GT volumes (if asked) and write ``scene.json`` last."""
    from .prepare import prepare_scene_gt, write_scene_index

    if gt_sizes:
        prepare_scene_gt(scene_dir, gt_sizes, extra_index={"generator": record}, gt_mesh=gt_mesh)
    else:
        write_scene_index(scene_dir, extra={"generator": record})


def generate_scenes(
    out_dir: PathLike,
    num_scenes: int,
    seed: int = 0,
    first_index: int = 0,
    gt_voxel_sizes_m: Optional[Sequence[float]] = DEFAULT_GT_VOXEL_SIZES_M,
    overwrite: bool = False,
    verbose: bool = False,
    **options: Any,
) -> List[Path]:
    """Generate scenes ``synth_XXXX`` for indices ``first_index .. first_index + num_scenes - 1``.

    Scene ``i`` depends only on ``(seed, i)`` (:func:`scene_seed_for`), so a
    re-run with the same seed gives byte-identical files, and complete scenes
    are skipped. Returns the scene folders.
    """
    out = Path(out_dir)
    paths = []
    for i in range(int(first_index), int(first_index) + int(num_scenes)):
        t0 = time.perf_counter()
        p = generate_scene(out, scene_seed_for(seed, i), name=scene_name(i), gt_voxel_sizes_m=gt_voxel_sizes_m, overwrite=overwrite, **options)
        if verbose:
            print(f"{p}  ({time.perf_counter() - t0:.2f} s)", flush=True)
        paths.append(p)
    return paths


# ---------------------------------------------------------------------------
# command line
# ---------------------------------------------------------------------------
CLI_HELP = """\
usage: python -m atlas.data.synthetic out=DIR num_scenes=N seed=S [key=value ...]

Render procedural indoor scenes in ScanNet's export layout (synth_XXXX folders).

  out=DIR               dataset folder (required)
  num_scenes=N          number of scenes (default 1)
  seed=S                base seed; scene i depends only on (seed, i) (default 0)
  first_index=I         index of the first scene (default 0)
  width=320 height=240  image size in pixels
  num_frames=N          frames per scene (default: drawn in [min_frames, max_frames])
  min_frames=80 max_frames=150
  max_edge_m=0.10       longest GT-mesh edge, metres
  l_shape_prob=0.4      probability of an L-shaped room
  jpeg_quality=90
  gt_voxel_sizes_m=0.08,0.16,0.32   GT TSDF scales to prepare ("none" for none)
  overwrite=false       regenerate complete scenes too
"""


def _parse_value(key: str, text: str) -> Any:
    low = text.strip().lower()
    if key == "gt_voxel_sizes_m":
        if low in ("", "none", "null", "[]"):
            return []
        return [float(v) for v in low.strip("[]()").split(",") if v.strip()]
    if key == "out":
        return text
    if low in ("none", "null"):
        return None
    if low in ("true", "false"):
        return low == "true"
    for conv in (int, float):
        try:
            return conv(text)
        except ValueError:
            pass
    return text


def main(argv: Optional[Sequence[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if any(a in ("-h", "--help", "help") for a in argv):
        print(CLI_HELP, end="")
        return 0
    kwargs: Dict[str, Any] = {}
    allowed = {"out", "num_scenes", "seed", "first_index", "gt_voxel_sizes_m", "overwrite", *DEFAULT_OPTIONS}
    for a in argv:
        if "=" not in a:
            print(f"error: expected key=value, got {a!r}\n\n{CLI_HELP}", file=sys.stderr, end="")
            return 2
        k, v = a.split("=", 1)
        k = k.lstrip("-+")
        if k not in allowed:
            print(f"error: unknown option {k!r}\n\n{CLI_HELP}", file=sys.stderr, end="")
            return 2
        kwargs[k] = _parse_value(k, v)
    if "out" not in kwargs:
        print(f"error: out=DIR is required\n\n{CLI_HELP}", file=sys.stderr, end="")
        return 2
    out = kwargs.pop("out")
    num = int(kwargs.pop("num_scenes", 1))
    seed = int(kwargs.pop("seed", 0))
    try:
        generate_scenes(out, num, seed, verbose=True, **kwargs)
    except DataError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
