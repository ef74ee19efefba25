"""Issue "Real captures" 3: ``fix=gravity`` levels a hand-held capture within 2 degrees from its depth.

The scene: a synthetic room filmed by a hand-held camera that is rolled a few
degrees the whole time (as real hand-held captures are, which biases an up
estimated from the cameras alone), the whole world then rotated 115 degrees
about a tilted axis, depth with 1.5 cm noise and a quarter of the pixels
missing, and the floor cut out of 60 % of the frames.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

FLOOR = 2  # NYU40


def _rotation(axis, deg: float) -> np.ndarray:
    a = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    t = np.radians(deg)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(t) * K + (1 - np.cos(t)) * K @ K


def _hand_held_capture(root: Path, seed: int, roll_deg: float = 4.0, num_frames: int = 12, width: int = 64,
                       height: int = 48) -> tuple[Path, np.ndarray, dict[int, np.ndarray]]:
    """The scene folder, the world rotation applied (4, 4) and the true (Z-up) poses per frame."""
    from atlas.data.synthetic import generate_scene
    from atlas.data.synthetic.layout import build_scene
    from atlas.data.synthetic.render import Renderer

    scene = generate_scene(root, seed, name=f"capture{seed}", num_frames=num_frames, width=width, height=height,
                           gt_voxel_sizes_m=None)
    K = np.loadtxt(scene / "intrinsic" / "intrinsic_depth.txt")[:3, :3]
    renderer = Renderer(build_scene(seed, num_frames=num_frames), K, height, width)
    roll = np.eye(3)
    roll[:2, :2] = _rotation([0, 0, 1.0], roll_deg)[:2, :2]  # about the optical axis
    G = np.eye(4)
    G[:3, :3] = _rotation([1.0, 2.0, 3.0], 115.0)
    G[:3, 3] = [0.3, -1.2, 2.0]
    rng = np.random.default_rng(seed)
    truth = {}
    for p in sorted((scene / "pose").glob("*.txt")):
        i = int(p.stem)
        pose = np.loadtxt(p)
        pose[:3, :3] = pose[:3, :3] @ roll
        truth[i] = pose
        frame = renderer.render(pose)
        d = frame["depth"].astype(np.float64) * 1000.0
        d = np.where(d > 0, d + rng.normal(0.0, 15.0, d.shape), 0.0)
        d[rng.random(d.shape) < 0.25] = 0
        if rng.random() < 0.6:
            d[frame["label"] == FLOOR] = 0
        Image.fromarray(np.clip(np.round(d), 0, 65535).astype(np.uint16)).save(scene / "depth" / f"{i}.png")
        Image.fromarray(frame["label"].astype(np.uint16)).save(scene / "label-filt" / f"{i}.png")
        M = G @ pose
        p.write_text("".join(" ".join(repr(float(v)) for v in row) + "\n" for row in M))
    return scene, G, truth


def _tilt_deg(scene: Path, truth: dict[int, np.ndarray]) -> float:
    """Angle between the true up, in the scene's current world, and +Z."""
    i = min(truth)
    world = np.loadtxt(scene / "pose" / f"{i}.txt") @ np.linalg.inv(truth[i])  # current world from the true one
    up = world[:3, :3] @ [0.0, 0.0, 1.0]
    return float(np.degrees(np.arccos(np.clip(up[2], -1.0, 1.0))))


@pytest.mark.parametrize("seed", [1, 3, 5])
def test_fix_gravity_on_a_noisy_hand_held_capture_is_within_2_degrees(tmp_path, seed):
    from atlas.data.check import fix_scene

    scene, _G, truth = _hand_held_capture(tmp_path, seed)
    assert _tilt_deg(scene, truth) > 60
    rep = fix_scene(scene, ["gravity"])
    assert rep.applied == ["gravity"] and "gravity" not in rep.codes(), rep.text()
    assert _tilt_deg(scene, truth) < 2.0
    assert rep.estimates["before"]["estimates"]["up_method"] == "depth planes"


def test_up_from_planes_uses_floor_and_walls_and_the_camera_prior_for_the_sign():
    from atlas.geometry.poses import up_from_planes

    up = _rotation([1.0, -1.0, 0.5], 40.0) @ [0.0, 0.0, 1.0]
    wall_a = np.cross(up, [1.0, 0.0, 0.0])
    wall_b = np.cross(up, wall_a)
    walls = [(wall_a / np.linalg.norm(wall_a), 900), (wall_b / np.linalg.norm(wall_b), 700)]
    prior = _rotation([0.0, 1.0, 0.0], 12.0) @ up  # the cameras' estimate, 12 degrees off
    for planes in ([(-up, 300)] + walls, walls):  # floor normal of either sign; walls alone
        g, info = up_from_planes(planes, prior)
        # the angle from atan2(|g x up|, g . up): arccos of a dot product near 1 cannot resolve 1e-6 degrees
        assert np.degrees(np.arctan2(np.linalg.norm(np.cross(g, up)), g @ up)) < 1e-6, info
    g, _ = up_from_planes(walls[:1], prior)  # one wall direction does not determine up
    assert g is None
