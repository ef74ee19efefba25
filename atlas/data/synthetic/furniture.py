"""Box-built furniture of several NYU40 classes, in a local frame (placed by :mod:`.layout`)."""

from __future__ import annotations

from typing import List, Tuple

import numpy as np

from atlas.data.synthetic.textures import PATTERN_CHECKER, PATTERN_NOISE, PATTERN_PLANKS, PATTERN_STRIPES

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
