"""One synthetic scene laid out from a seed: room, wall patches, furniture, camera poses (:func:`build_scene`)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Dict, List, Optional, Tuple

import numpy as np

from atlas.semantics.labels import NYU40_ID
from atlas.data.synthetic.furniture import FURNITURE, _furniture_parts, _rotate_box
from atlas.data.synthetic.mesh import MeshBuilder
from atlas.data.synthetic.room import _camera_path, _make_room, _rect_point_distance, _rects_overlap
from atlas.data.synthetic.textures import (
    PATTERN_CHECKER,
    PATTERN_COLOURFUL,
    PATTERN_NOISE,
    PATTERN_PLANKS,
    PATTERN_STRIPES,
    Material,
    MaterialTable,
    _material,
)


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
                max_edge_m: float = 0.10, l_shape_prob: float = 0.4, occluders: int = 0) -> SceneModel:
    """Lay out one room, furnish it and plan its camera path; deterministic in ``scene_seed``.

    ``occluders`` (default 0: the layout is unchanged) adds up to that many
    free-standing tall pieces after the usual furniture, each either a room
    divider (a thin panel 1.2-2.2 m long, 2-2.3 m high, splitting the room into
    parts) or a bookshelf / cabinet / refrigerator away from the walls: scenes
    where much of what a camera's rays cross is hidden behind something.
    """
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

    # -- optional extra occluders (none by default: no random numbers drawn) ----
    for _ in range(int(occluders)):
        divider = rng.random() < 0.5
        if divider:
            length, thick = float(rng.uniform(1.2, 2.2)), 0.08
            top = float(min(H - 0.25, rng.uniform(2.0, 2.3)))
            mat = new_mat(PATTERN_NOISE, light=True)
            along_x = rng.random() < 0.5
            half = (length / 2, thick / 2) if along_x else (thick / 2, length / 2)
        else:
            kind = str(rng.choice(["bookshelf", "cabinet", "refrigerator"]))
            w, dd, parts, nslots = _furniture_parts(kind, rng)
            slots = [new_mat(FURNITURE[kind][0])] + [new_mat(int(rng.integers(0, 5))) for _ in range(nslots - 1)]
        for _try in range(25):
            centre = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)])
            if divider:
                boxes = [((centre[0] - half[0], centre[1] - half[1], 0.0), (centre[0] + half[0], centre[1] + half[1], top),
                          "otherstructure", 0)]
            else:
                turns = int(rng.integers(0, 4))
                boxes = [(*_rotate_box(lo, hi, turns, centre), name, slot) for lo, hi, name, slot in parts]
            rect = (min(b[0][0] for b in boxes), min(b[0][1] for b in boxes),
                    max(b[1][0] for b in boxes), max(b[1][1] for b in boxes))
            if not room.contains_rect(rect) or any(_rects_overlap(rect, o, 0.05) for o in obstacles):
                continue
            if _rect_point_distance(rect, path_xy).min() < keepout:
                continue
            obstacles.append(rect)
            for lo, hi, name, slot in boxes:
                mb.box(lo, hi, lab[name], mat if divider else slots[slot], skip=["-z"] if lo[2] <= 1e-9 else [])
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
