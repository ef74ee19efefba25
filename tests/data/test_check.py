"""The pose-convention checker catches planted mistakes on a synthetic room and fix= repairs them."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from atlas.data.check import check_scene, fix_scene, main
from atlas.geometry.poses import estimate_up, nearest_rotation, rotation_between
from atlas.geometry.projection import GL_TO_CV
from atlas.runtime.io import DataError

#: Z-up world -> Y-up world (what a Y-up tool would store): z becomes y
Z_TO_Y_UP = np.array([[1.0, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1]])


def _scale(M, s):
    M = M.copy()
    M[:3, 3] *= s
    return M


PLANTS = {
    "inverted": (lambda M, i: np.linalg.inv(M), "inverted"),
    "opengl": (lambda M, i: M @ GL_TO_CV, "opengl"),
    "y_up": (lambda M, i: Z_TO_Y_UP @ M, "gravity"),
    "centimetres": (lambda M, i: _scale(M, 100.0), "scale"),
    "scale_x37": (lambda M, i: _scale(M, 1 / 37.0), "scale"),
    "inverted_millimetres": (lambda M, i: np.linalg.inv(_scale(M, 1000.0)), "inverted"),
    "nan_pose": (lambda M, i: M * np.nan if i == 3 else M, "nonfinite"),
}


def _plant(src: Path, dst: Path, fn, depth: bool = True) -> Path:
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("gt", "*.ply") if depth else shutil.ignore_patterns("gt", "*.ply", "depth"))
    for p in (dst / "pose").glob("*.txt"):
        M = fn(np.loadtxt(p), int(p.stem))
        p.write_text("".join(" ".join(repr(float(v)) for v in row) + "\n" for row in M))
    return dst


def _poses(scene: Path) -> np.ndarray:
    ids = sorted(int(p.stem) for p in (scene / "pose").glob("*.txt"))
    return np.stack([np.loadtxt(scene / "pose" / f"{i}.txt") for i in ids])


def _rot_err_deg(A, B):
    c = (np.trace(A[:3, :3].T @ B[:3, :3]) - 1) / 2
    return np.degrees(np.arccos(np.clip(c, -1, 1)))


@pytest.fixture(scope="module")
def room(tiny_scenes):
    return tiny_scenes / "synth_0000"


def test_a_correct_scene_passes(room):
    rep = check_scene(room)
    assert rep.ok and rep.findings == [], rep.text()
    assert rep.estimates["scale"] == 1.0 and rep.estimates["up_tilt_deg"] < 5


@pytest.mark.parametrize("name", list(PLANTS))
def test_planted_mistake_is_caught_and_fixed(room, tmp_path, name):
    fn, code = PLANTS[name]
    scene = _plant(room, tmp_path / name, fn)
    rep = check_scene(scene)
    assert code in rep.codes(), rep.text()
    if name == "nan_pose":
        assert rep.ok and rep.num_valid == 23  # skipped, not an error
        return
    assert not rep.ok and f"fix={rep.fixable()[0]}" in rep.text()
    if name == "inverted_millimetres":
        assert "scale" in rep.codes()
    fixed = fix_scene(scene, ["all"])
    assert fixed.ok and fixed.findings == [], fixed.text()
    truth, got = _poses(room), _poses(scene)
    if name == "y_up":  # up comes from the cameras: right to a degree, positions to a few cm
        assert max(_rot_err_deg(a, b) for a, b in zip(truth, got)) < 2.0
        assert np.abs(truth[:, :3, 3] - got[:, :3, 3]).max() < 0.1
    elif name == "scale_x37":
        assert np.abs(truth[:, :3, 3] - got[:, :3, 3]).max() < 0.03 * np.abs(truth[:, :3, 3]).max()
    else:
        np.testing.assert_allclose(got, truth, atol=1e-9)
    assert (scene / "pose_original").is_dir()
    originals = np.stack([np.loadtxt(scene / "pose_original" / f"{i}.txt") for i in range(len(truth))])
    np.testing.assert_allclose(originals, np.stack([fn(M, i) for i, M in enumerate(truth)]), atol=1e-9)


@pytest.mark.slow
def test_reconstruction_refuses_a_y_up_scene_until_fixed(room, tmp_path):
    from atlas.inference.reconstruction import reconstruct_scene
    from atlas.plugins.testing import build_model

    scene = _plant(room, tmp_path / "y_up", PLANTS["y_up"][0])
    model = build_model()
    with pytest.raises(DataError, match=r"gravity: world up is \+Y") as err:
        reconstruct_scene(model, str(scene), num_frames=6, chunk_frames=3, log=lambda *_: None)
    assert "fix=gravity" in str(err.value)
    assert main([f"scene={scene}", "fix=gravity"]) == 0
    logs = []
    rec = reconstruct_scene(model, str(scene), num_frames=6, chunk_frames=3, log=logs.append)
    assert rec.num_frames == 6 and rec.volumes["tsdf"].shape == rec.grid.dims
    assert json.loads((scene / "check.json").read_text())["ok"]


def test_rotation_problems(room, tmp_path):
    scene = _plant(room, tmp_path / "scaled", lambda M, i: np.vstack([np.hstack([1.1 * M[:3, :3], M[:3, 3:]]), M[3:]]))
    rep = check_scene(scene)
    assert rep.codes()[0] == "nonrigid" and rep.errors[0].fix == "rotation"
    assert fix_scene(scene, ["rotation"]).ok
    np.testing.assert_allclose(_poses(scene), _poses(room), atol=2e-6)  # the files' 6 decimals
    scene = _plant(room, tmp_path / "mirror", lambda M, i: M @ np.diag([1.0, -1, 1, 1]))
    rep = check_scene(scene)
    assert rep.codes() == ["nonrigid"] and rep.errors[0].fix is None and "reflection" in rep.text()


def test_without_depth(room, tmp_path):
    scene = _plant(room, tmp_path / "y_up", PLANTS["y_up"][0], depth=False)
    assert "gravity" in check_scene(scene).codes()
    scene = _plant(room, tmp_path / "km", lambda M, i: _scale(M, 1e4), depth=False)
    rep = check_scene(scene)
    assert "scale" in rep.codes() and not rep.ok and "km" in rep.text()
    rep = fix_scene(scene, [], scale=1e-4)
    assert rep.ok, rep.text()
    np.testing.assert_allclose(_poses(scene), _poses(room), atol=1e-9)


def test_intrinsics_of_another_image_size_and_empty_scene(room, tmp_path):
    scene = _plant(room, tmp_path / "k", lambda M, i: M)
    K = np.loadtxt(scene / "intrinsic" / "intrinsic_color.txt")
    K[:2] *= 2.5
    np.savetxt(scene / "intrinsic" / "intrinsic_color.txt", K)
    rep = check_scene(scene)
    assert "intrinsics" in rep.codes() and not rep.ok and "another size" in rep.text()
    assert str(scene / "color" / "0.jpg") in rep.text()
    empty = tmp_path / "empty"
    (empty / "pose").mkdir(parents=True)
    rep = check_scene(empty)
    assert rep.codes() == ["empty"] and not rep.ok
    assert main([f"scene={empty}"]) == 1


def test_geometry_helpers():
    for a, b in [([1, 0, 0], [0, 0, 1]), ([0, 1, 0], [0, 0, 1]), ([0, 0, -1], [0, 0, 1]), ([1, 2, 3], [-1, 0.5, 2])]:
        R = rotation_between(np.array(a, float), np.array(b, float))
        np.testing.assert_allclose(R @ (np.array(a) / np.linalg.norm(a)), np.array(b) / np.linalg.norm(b), atol=1e-12)
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.isclose(np.linalg.det(R), 1)
    Q = rotation_between(np.array([1.0, 0, 0]), np.array([0.0, 1, 0]))
    np.testing.assert_allclose(nearest_rotation(3.0 * Q), Q, atol=1e-12)
    # upright cameras (no roll) with any yaw and pitch: up is exactly the world's up
    rng = np.random.default_rng(0)
    up = np.array([0.3, -0.2, 0.9])
    up /= np.linalg.norm(up)
    G = rotation_between(np.array([0.0, 0, 1]), up)
    poses = []
    for _ in range(20):
        yaw, pitch = rng.uniform(-np.pi, np.pi), rng.uniform(-0.6, 0.3)
        fwd = np.array([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)])
        right = np.cross(fwd, [0, 0, 1.0])
        right /= np.linalg.norm(right)
        down = np.cross(fwd, right)
        P = np.eye(4)
        P[:3, :3] = G @ np.stack([right, down, fwd], 1)
        poses.append(P)
    g, upright, determined = estimate_up(np.stack(poses))
    np.testing.assert_allclose(g, up, atol=1e-9)
    assert upright > 0.8 and determined
    # cameras that never turn: the mean up vector, flagged as not determined
    g, _, determined = estimate_up(np.stack([poses[0]] * 5))
    np.testing.assert_allclose(g, -poses[0][:3, 1], atol=1e-12)
    assert not determined
