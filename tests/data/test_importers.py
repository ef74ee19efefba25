"""Importers: COLMAP (text, binary), transforms.json and ARKit exports of a synthetic scene give its true poses."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation

from atlas.data.importers import (
    import_arkit,
    import_colmap,
    import_transforms,
    write_colmap_model,
    write_transforms,
)
from atlas.data.importers.arkit import Y_UP_TO_Z_UP
from atlas.data.importers.colmap import quaternion_to_rotation, rotation_to_quaternion
from atlas.data.importers.common import GL_TO_CV
from atlas.data.scene import SceneFolder
from atlas.runtime.io import DataError


@pytest.fixture(scope="module")
def synth(tiny_scenes):
    """(scene, frame ids, true poses (T,4,4), K, (w, h)) of a tiny synthetic room.

    The pose files hold 6 decimals, so their rotations are orthonormal only to
    about 1e-6; the true poses are made exactly rigid (nearest rotation) first.
    """
    from atlas.geometry.poses import nearest_rotation

    scene = SceneFolder(tiny_scenes / "synth_0001")
    ids = scene.frame_ids
    poses = scene.poses()
    for P in poses:
        P[:3, :3] = nearest_rotation(P[:3, :3])
    return scene, ids, poses, scene.intrinsics_color, scene.color_size


def _image_folder(scene, ids, folder: Path, stem: str = "frame_{:05d}") -> list:
    folder.mkdir(parents=True, exist_ok=True)
    names = []
    for i in ids:
        name = stem.format(i) + ".jpg"
        shutil.copyfile(scene.color_path(i), folder / name)
        names.append(name)
    return names


def _imported_poses(out: Path, n: int) -> np.ndarray:
    s = SceneFolder(out)
    assert s.frame_ids == list(range(n))
    return s.poses()


def test_quaternions_against_scipy():
    rng = np.random.default_rng(0)
    rots = list(Rotation.random(200, random_state=1).as_matrix())
    rots += [np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1]), np.eye(3)]  # half turns: w = 0
    for R in rots:
        q = rotation_to_quaternion(R)
        x, y, z, w = Rotation.from_matrix(R).as_quat()
        ref = np.array([w, x, y, z]) * (1 if w >= 0 else -1)
        assert np.allclose(q, ref, atol=1e-12) or np.allclose(q, -ref, atol=1e-12)
        np.testing.assert_allclose(quaternion_to_rotation(q), R, atol=1e-12)
    q = rng.normal(size=4)
    np.testing.assert_allclose(quaternion_to_rotation(q), Rotation.from_quat(np.r_[q[1:], q[0]]).as_matrix(), atol=1e-12)


@pytest.mark.parametrize("binary", [False, True])
def test_colmap_model_imports_to_the_true_poses(synth, tmp_path, binary):
    scene, ids, poses, K, size = synth
    names = _image_folder(scene, ids, tmp_path / "proj" / "images")
    order = np.random.default_rng(3).permutation(len(ids))  # COLMAP lists images in its own order
    write_colmap_model(tmp_path / "proj" / "sparse" / "0", [names[k] for k in order], poses[order], K, size, binary=binary)
    out = import_colmap(tmp_path / "proj", tmp_path / "scene")
    got = _imported_poses(out, len(ids))
    assert np.abs(got - poses).max() < 1e-6
    np.testing.assert_allclose(SceneFolder(out).intrinsics_color, K, atol=1e-12)
    record = json.loads((out / "import.json").read_text())
    assert record["format"] == f"colmap ({'binary' if binary else 'text'})" and record["frames"][0]["name"] == names[0]
    assert (out / "color" / "0.jpg").read_bytes() == scene.color_path(ids[0]).read_bytes()


def test_colmap_text_by_hand(tmp_path):
    """An analytic case: a quarter turn about z, an image with no 2D points (empty line), two cameras."""
    img = tmp_path / "images"
    img.mkdir()
    for n in ("a.png", "b.png"):
        Image.fromarray(np.zeros((20, 30, 3), np.uint8)).save(img / n)
    model = tmp_path / "sparse" / "0"
    model.mkdir(parents=True)
    (model / "cameras.txt").write_text("# comment\n1 SIMPLE_PINHOLE 30 20 25 15 10\n2 OPENCV 30 20 24 26 14 9 0 0 0 0\n")
    c, s = np.cos(np.pi / 4), np.sin(np.pi / 4)  # q for +90 degrees about z
    (model / "images.txt").write_text(f"# images\n2 {c} 0 0 {s} 1 2 3 2 b.png\n\n1 1 0 0 0 0 0 0 1 a.png\n10.0 5.0 -1\n")
    out = import_colmap(tmp_path, tmp_path / "scene")
    scene = SceneFolder(out)
    np.testing.assert_allclose(scene.read_pose(0), np.eye(4), atol=1e-12)
    Rz = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    np.testing.assert_allclose(scene.read_pose(1)[:3, :3], Rz.T, atol=1e-12)
    np.testing.assert_allclose(scene.read_pose(1)[:3, 3], -Rz.T @ [1, 2, 3], atol=1e-12)
    # two cameras: per-frame intrinsics, read by SceneFolder and by the frame loader
    np.testing.assert_allclose(scene.color_intrinsics(0), [[25, 0, 15], [0, 25, 10], [0, 0, 1]])
    np.testing.assert_allclose(scene.color_intrinsics(1), [[24, 0, 14], [0, 26, 9], [0, 0, 1]])
    from atlas.data.scenes import load_frames

    fr = load_frames(scene, [0, 1], (15, 10))
    np.testing.assert_allclose(fr["intrinsics"][1].numpy(), [[12, 0, 7], [0, 13, 4.5], [0, 0, 1]], rtol=1e-6)


def test_colmap_bad_input(synth, tmp_path):
    scene, ids, poses, K, size = synth
    names = _image_folder(scene, ids[:3], tmp_path / "p" / "images")
    model = tmp_path / "p" / "sparse" / "0"
    write_colmap_model(model, names, poses[:3], K, (size[0] * 2, size[1] * 2))  # camera of another resolution
    with pytest.raises(DataError, match=r"frame_00000\.jpg: image is 96x72 but its camera says 192x144"):
        import_colmap(tmp_path / "p", tmp_path / "out")
    assert not (tmp_path / "out").exists() and not list(tmp_path.glob(".out*"))
    (model / "cameras.txt").write_text(f"1 OPENCV {size[0]} {size[1]} 70 70 48 36 0.1 0 0 0\n")
    with pytest.raises(DataError, match="image_undistorter"):
        import_colmap(tmp_path / "p", tmp_path / "out", undistort=False)
    (model / "cameras.txt").write_text(f"1 OPENCV_FISHEYE {size[0]} {size[1]} 70 70 48 36 0.1 0 0 0\n")
    with pytest.raises(DataError, match="not supported"):
        import_colmap(tmp_path / "p", tmp_path / "out")
    (model / "cameras.txt").write_text(f"1 RADIAL {size[0]} {size[1]} 70 48 36 0 0\n")  # undistorted RADIAL is fine
    assert SceneFolder(import_colmap(tmp_path / "p", tmp_path / "out")).intrinsics_color[0, 0] == 70
    (model / "images.txt").write_text("# no images\n")
    with pytest.raises(DataError, match="empty scene"):
        import_colmap(tmp_path / "p", tmp_path / "out2")
    (model / "images.txt").unlink()
    (model / "images.bin").write_bytes(b"\x05\x00\x00\x00\x00\x00\x00\x00\x01\x00")  # 5 images, then nothing
    (model / "cameras.txt").unlink()
    (model / "cameras.bin").write_bytes(np.uint64(0).tobytes())
    with pytest.raises(DataError, match="truncated"):
        import_colmap(tmp_path / "p", tmp_path / "out2")
    assert not (tmp_path / "out2").exists()


def test_transforms_json_imports_to_the_true_poses(synth, tmp_path):
    scene, ids, poses, K, size = synth
    names = _image_folder(scene, ids, tmp_path / "ns" / "images")
    (tmp_path / "ns" / "depth").mkdir()
    for i in ids:
        shutil.copyfile(scene.path / "depth" / f"{i}.png", tmp_path / "ns" / "depth" / f"{i}.png")
    write_transforms(tmp_path / "ns" / "transforms.json", [f"images/{n}" for n in names], poses, K, size,
                     depth_paths=[f"depth/{i}.png" for i in ids])
    out = import_transforms(tmp_path / "ns" / "transforms.json", tmp_path / "scene")
    got = _imported_poses(out, len(ids))
    assert np.abs(got - poses).max() < 1e-6
    s = SceneFolder(out)
    np.testing.assert_allclose(s.intrinsics_color, K, atol=1e-12)
    np.testing.assert_array_equal(s.read_depth(5), scene.read_depth(ids[5]))
    # the stored matrices really are OpenGL: camera z points backwards
    stored = json.loads((tmp_path / "ns" / "transforms.json").read_text())["frames"][0]["transform_matrix"]
    np.testing.assert_allclose(np.asarray(stored)[:3, 2], -poses[0, :3, 2], atol=1e-12)
    # the imported scene passes the pose check (depth included)
    from atlas.data.check import check_scene

    assert check_scene(out).ok


def test_transforms_camera_angle_and_bad_input(tmp_path):
    Image.fromarray(np.zeros((40, 60, 3), np.uint8)).save(tmp_path / "r_0.png")
    M = np.eye(4)
    M[:3, 3] = [1, 2, 3]
    (tmp_path / "transforms.json").write_text(json.dumps({"camera_angle_x": 2 * np.arctan(0.5),
                                                          "frames": [{"file_path": "./r_0", "transform_matrix": M.tolist()}]}))
    out = import_transforms(tmp_path, tmp_path / "scene")
    s = SceneFolder(out)
    np.testing.assert_allclose(s.intrinsics_color, [[60, 0, 30], [0, 60, 20], [0, 0, 1]], atol=1e-9)  # fl = w/2 / tan(angle/2)
    np.testing.assert_allclose(s.read_pose(0), M @ GL_TO_CV, atol=1e-12)
    (tmp_path / "transforms.json").write_text(json.dumps({"fl_x": 50, "cx": 90, "cy": 20, "frames": [
        {"file_path": "r_0.png", "transform_matrix": M.tolist()}]}))
    with pytest.raises(DataError, match=r"r_0\.png: principal point \(90\.0, 20\.0\) lies outside the 60x40 image"):
        import_transforms(tmp_path, tmp_path / "scene2")
    (tmp_path / "transforms.json").write_text(json.dumps({"fl_x": 50, "k1": 0.2, "camera_model": "OPENCV_FISHEYE", "frames": [
        {"file_path": "r_0.png", "transform_matrix": M.tolist()}]}))
    with pytest.raises(DataError, match="fisheye"):
        import_transforms(tmp_path, tmp_path / "scene2")
    (tmp_path / "transforms.json").write_text(json.dumps({"fl_x": 50, "k1": 0.2, "frames": [
        {"file_path": "r_0.png", "transform_matrix": M.tolist()}]}))
    assert json.loads((import_transforms(tmp_path, tmp_path / "scene3") / "import.json").read_text())["frames"][0]["undistorted"] == {"k1": 0.2}
    (tmp_path / "transforms.json").write_text(json.dumps({"fl_x": 50, "frames": []}))
    with pytest.raises(DataError, match="empty scene"):
        import_transforms(tmp_path, tmp_path / "scene2")
    assert not (tmp_path / "scene2").exists()


@pytest.mark.parametrize("layout", ["row", "column", "nested"])
def test_arkit_export_imports_to_the_true_poses(synth, tmp_path, layout):
    scene, ids, poses, K, size = synth
    folder = tmp_path / "arkit"
    names = _image_folder(scene, ids, folder)
    for name, P, in zip(names, poses):
        ar = np.linalg.inv(Y_UP_TO_Z_UP) @ P @ GL_TO_CV  # what ARKit reports: Y-up world, OpenGL camera
        Kfull = K.copy()
        Kfull[:2] *= 4  # intrinsics of a 4x larger capture
        if layout == "row":
            pose, intr = ar.reshape(-1).tolist(), Kfull.reshape(-1).tolist()
        elif layout == "column":
            pose, intr = ar.T.reshape(-1).tolist(), Kfull.T.reshape(-1).tolist()
        else:
            pose, intr = ar.T.tolist(), Kfull.T.tolist()  # simd: a list of columns
        (folder / name).with_suffix(".json").write_text(json.dumps({
            "cameraPoseARFrame": pose, "intrinsics": intr, "imageResolution": {"width": size[0] * 4, "height": size[1] * 4}}))
    out = import_arkit(folder, tmp_path / "scene")
    got = _imported_poses(out, len(ids))
    assert np.abs(got - poses).max() < 1e-6
    np.testing.assert_allclose(SceneFolder(out).intrinsics_color, K, atol=1e-9)
    expected = "row-major" if layout == "row" else "column-major" + (" (nested)" if layout == "nested" else "")
    assert f"pose {expected}" in json.loads((out / "import.json").read_text())["conversions"][0]


def test_arkit_bad_input(tmp_path):
    Image.fromarray(np.zeros((30, 40, 3), np.uint8)).save(tmp_path / "f0.jpg")
    (tmp_path / "f0.json").write_text(json.dumps({"cameraPoseARFrame": np.eye(4).reshape(-1).tolist()}))
    with pytest.raises(DataError, match=r"f0\.json: needs a pose"):
        import_arkit(tmp_path, tmp_path / "s")
    (tmp_path / "f0.json").write_text(json.dumps({"cameraPoseARFrame": list(range(16)), "intrinsics": [30, 0, 20, 0, 30, 15, 0, 0, 1]}))
    with pytest.raises(DataError, match="not a pose"):
        import_arkit(tmp_path, tmp_path / "s")
    (tmp_path / "f0.json").unlink()
    with pytest.raises(DataError, match="empty scene"):
        import_arkit(tmp_path, tmp_path / "s")
    assert not (tmp_path / "s").exists()


def test_prepare_data_command_line_imports_and_checks(synth, tmp_path):
    """``prepare_data.py dataset=colmap`` through Hydra's config (in-process)."""
    from hydra import compose, initialize_config_dir

    from atlas.data.prepare_cli import run

    scene, ids, poses, K, size = synth
    names = _image_folder(scene, ids, tmp_path / "proj" / "images")
    write_colmap_model(tmp_path / "proj" / "sparse" / "0", names, poses, K, size)
    conf = str(Path(__file__).resolve().parents[2] / "conf" / "tools")
    with initialize_config_dir(config_dir=conf, version_base="1.3"):
        cfg = compose("prepare_data", overrides=["dataset=colmap", f"path={tmp_path / 'proj'}", f"out={tmp_path / 'scene'}"])
        assert run(cfg) == 0
        assert np.abs(SceneFolder(tmp_path / "scene").poses() - poses).max() < 1e-6
        cfg = compose("prepare_data", overrides=["dataset=nope", "path=x", "out=y"])
        assert run(cfg) == 2


def _pattern(x, y):
    return 127.5 + 100 * np.sin(8 * x) * np.cos(6 * y)


def test_undistortion_against_an_analytic_pattern(tmp_path):
    """A pattern defined on undistorted coordinates, imaged through a distorting lens, comes back."""
    from atlas.data.importers.common import distort_normalized, undistort_image

    W, H = 120, 90
    K = np.array([[100.0, 0, 61.0], [0, 104.0, 44.0], [0, 0, 1]])
    d = {"k1": -0.2, "k2": 0.05, "p1": 0.001, "p2": -0.002}
    # OpenCV's equations written out for one point (a scalar reference for the vectorised model)
    x, y = 0.3, -0.2
    r2 = x * x + y * y
    ref = (x * (1 - 0.2 * r2 + 0.05 * r2 ** 2) + 2 * 0.001 * x * y - 0.002 * (r2 + 2 * x * x),
           y * (1 - 0.2 * r2 + 0.05 * r2 ** 2) + 0.001 * (r2 + 2 * y * y) + 2 * -0.002 * x * y)
    np.testing.assert_allclose(distort_normalized(np.array(x), np.array(y), d), ref, rtol=1e-12)
    # the distorted photograph: invert the lens per pixel by fixed-point iteration (slow and obvious)
    vd, ud = np.mgrid[0:H, 0:W].astype(float)
    xd, yd = (ud - K[0, 2]) / K[0, 0], (vd - K[1, 2]) / K[1, 1]
    xu, yu = xd.copy(), yd.copy()
    for _ in range(100):
        fx, fy = distort_normalized(xu, yu, d)
        xu, yu = xu + (xd - fx), yu + (yd - fy)
    assert np.abs(np.stack(distort_normalized(xu, yu, d)) - np.stack([xd, yd])).max() < 1e-10
    photo = np.repeat(np.clip(np.round(_pattern(xu, yu)), 0, 255).astype(np.uint8)[..., None], 3, -1)
    flat = undistort_image(photo, K, d)
    v, u = np.mgrid[0:H, 0:W].astype(float)
    want = _pattern((u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1])
    inner = (slice(10, H - 10), slice(10, W - 10))
    assert np.abs(flat[..., 0][inner] - want[inner]).max() < 6  # bilinear resampling of a rounded image
    assert np.abs(flat[..., 0][inner] - want[inner]).mean() < 1.0
    assert np.abs(photo[..., 0][inner].astype(float) - want[inner]).mean() > 3  # the lens did matter
    # through the COLMAP importer: an OPENCV camera with this distortion
    (tmp_path / "images").mkdir()
    Image.fromarray(photo).save(tmp_path / "images" / "a.png")
    (tmp_path / "cameras.txt").write_text(f"1 OPENCV {W} {H} 100 104 61 44 -0.2 0.05 0.001 -0.002\n")
    (tmp_path / "images.txt").write_text("1 1 0 0 0 0 0 0 1 a.png\n\n")
    out = import_colmap(tmp_path, tmp_path / "scene")
    np.testing.assert_array_equal(SceneFolder(out).read_color(0), flat)
    assert json.loads((out / "import.json").read_text())["frames"][0]["undistorted"]["k1"] == -0.2


def test_a_plugin_dataset_with_from_raw_is_usable_by_prepare_data(tmp_path):
    """prepare_data.py looks importers up in atlas.datasets, so a plugin's dataset works the same way."""
    from hydra import compose, initialize_config_dir

    from atlas.data import DATASETS
    from atlas.data.prepare_cli import run
    from atlas.data.scenes import SceneDataset

    calls = []

    class PluginScenes(SceneDataset):
        @staticmethod
        def from_raw(path, out, overwrite=False, unknown_option=None):
            calls.append((path, out, overwrite, unknown_option))
            raise DataError(f"{path}: nothing to import")

    DATASETS.add("test_plugin_capture", PluginScenes)
    try:
        conf = str(Path(__file__).resolve().parents[2] / "conf" / "tools")
        with initialize_config_dir(config_dir=conf, version_base="1.3"):
            cfg = compose("prepare_data", overrides=["dataset=test_plugin_capture", "path=somewhere", f"out={tmp_path / 's'}"])
            assert run(cfg) == 1  # its DataError is reported, exit code 1
    finally:
        DATASETS._objects.pop("test_plugin_capture", None)
    assert calls == [("somewhere", str(tmp_path / "s"), False, None)]
