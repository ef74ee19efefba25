"""Room outlines (rectangular or L-shaped) and the hand-held camera path through them."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import List, Optional, Tuple

import numpy as np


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
