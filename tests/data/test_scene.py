"""Reading scene folders in ScanNet's export layout (atlas.data.scene) and its bad-input errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from atlas.data.scene import SceneFolder, read_matrix_file
from atlas.runtime.io import DataError

W, H = 16, 12


def _matrix_text(M: np.ndarray) -> str:
    return "".join(" ".join(f"{v:f}" for v in row) + "\n" for row in M)


def make_scene(root: Path, num_frames: int = 12, name: str = "scene0000_00") -> Path:
    """A minimal hand-written scene folder: frames 0..num_frames-1, identity-ish poses."""
    d = root / name
    for sub in ("color", "depth", "label-filt", "pose", "intrinsic"):
        (d / sub).mkdir(parents=True)
    K = np.eye(4)
    K[0, 0] = K[1, 1] = 14.0
    K[0, 2], K[1, 2] = W / 2, H / 2
    (d / "intrinsic" / "intrinsic_color.txt").write_text(_matrix_text(K))
    (d / "intrinsic" / "intrinsic_depth.txt").write_text(_matrix_text(K))
    rng = np.random.default_rng(0)
    for i in range(num_frames):
        T = np.eye(4)
        T[:3, 3] = (0.1 * i, 0.0, 1.5)
        (d / "pose" / f"{i}.txt").write_text(_matrix_text(T))
        Image.fromarray(rng.integers(0, 255, (H, W, 3), dtype=np.uint8)).save(d / "color" / f"{i}.jpg", quality=90)
        Image.fromarray(np.full((H, W), 1000 + i, np.uint16)).save(d / "depth" / f"{i}.png")
        Image.fromarray(np.full((H, W), i % 41, np.uint16)).save(d / "label-filt" / f"{i}.png")
    return d


def test_reads_frames_sorted_numerically(tmp_path: Path) -> None:
    d = make_scene(tmp_path)
    s = SceneFolder(d)
    assert s.frame_ids == list(range(12))  # 10, 11 after 9, not after 1
    assert s.num_invalid_poses == 0 and len(s) == 12
    assert s.intrinsics_color.shape == (3, 3) and s.intrinsics_depth[0, 0] == 14.0
    c = s.read_color(3)
    assert c.shape == (H, W, 3) and c.dtype == np.uint8
    depth = s.read_depth(10)
    assert depth.dtype == np.float32 and depth.shape == (H, W)
    np.testing.assert_allclose(depth, 1.010, rtol=1e-6)
    assert s.read_label(5).max() == 5
    T = s.read_pose(11)
    assert T.dtype == np.float64 and T.shape == (4, 4) and T[0, 3] == pytest.approx(1.1)
    assert s.color_size == (W, H) and s.depth_size == (W, H)
    assert s.poses().shape == (12, 4, 4)
    assert s.gt_mesh_path is None
    (d / "scene0000_00_vh_clean_2.labels.ply").write_bytes(b"ply\n")
    assert s.gt_mesh_path == d / "scene0000_00_vh_clean_2.labels.ply"


def test_invalid_poses_are_skipped_and_counted(tmp_path: Path) -> None:
    d = make_scene(tmp_path)
    bad = np.full((4, 4), -np.inf)
    (d / "pose" / "3.txt").write_text(_matrix_text(bad))  # ScanNet's lost-tracking marker
    nan = np.eye(4)
    nan[0, 3] = np.nan
    (d / "pose" / "7.txt").write_text(_matrix_text(nan))
    s = SceneFolder(d)
    assert s.num_invalid_poses == 2
    assert 3 not in s.frame_ids and 7 not in s.frame_ids and len(s.frame_ids) == 10
    with pytest.raises(DataError, match="frame 3"):
        s.read_color(3)


def test_pose_not_4x4_raises_naming_file(tmp_path: Path) -> None:
    d = make_scene(tmp_path)
    (d / "pose" / "4.txt").write_text(_matrix_text(np.eye(3)))
    with pytest.raises(DataError, match=r"pose[/\\]4\.txt.*4x4"):
        SceneFolder(d)
    (d / "pose" / "4.txt").write_text("1 0 0 0\n0 1 0 zero\n0 0 1 0\n0 0 0 1\n")
    with pytest.raises(DataError, match=r"pose[/\\]4\.txt.*non-numeric"):
        SceneFolder(d)
    (d / "pose" / "4.txt").write_text("1 0 0 0\n0 1 0\n0 0 1 0\n0 0 0 1\n")
    with pytest.raises(DataError, match=r"4\.txt"):
        SceneFolder(d)


def test_corrupt_images_raise_naming_file(tmp_path: Path) -> None:
    d = make_scene(tmp_path)
    (d / "color" / "2.jpg").write_bytes(b"this is not a jpeg")
    data = (d / "color" / "5.jpg").read_bytes()
    (d / "color" / "5.jpg").write_bytes(data[: len(data) // 2])  # truncated
    (d / "depth" / "6.png").write_bytes(b"\x89PNG\r\n\x1a\n broken")
    s = SceneFolder(d)
    with pytest.raises(DataError, match=r"color[/\\]2\.jpg"):
        s.read_color(2)
    with pytest.raises(DataError, match=r"color[/\\]5\.jpg"):
        s.read_color(5)
    with pytest.raises(DataError, match=r"depth[/\\]6\.png"):
        s.read_depth(6)
    (d / "depth" / "8.png").unlink()
    with pytest.raises(DataError, match=r"depth[/\\]8\.png.*not found"):
        s.read_depth(8)
    Image.fromarray(np.zeros((H, W, 3), np.uint8)).save(d / "depth" / "9.png")
    with pytest.raises(DataError, match=r"depth[/\\]9\.png.*16-bit"):
        s.read_depth(9)


def test_missing_folder_and_no_valid_frames(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="does not exist"):
        SceneFolder(tmp_path / "nope")
    d = make_scene(tmp_path, num_frames=2)
    for i in range(2):
        (d / "pose" / f"{i}.txt").write_text(_matrix_text(np.full((4, 4), np.nan)))
    with pytest.raises(DataError, match="no valid frames"):
        SceneFolder(d)
    empty = tmp_path / "empty"
    (empty / "pose").mkdir(parents=True)
    with pytest.raises(DataError, match="no valid frames"):
        SceneFolder(empty)
    (tmp_path / "nopose").mkdir()
    with pytest.raises(DataError, match="pose"):
        SceneFolder(tmp_path / "nopose")


def test_missing_intrinsics_raise(tmp_path: Path) -> None:
    d = make_scene(tmp_path, num_frames=2)
    (d / "intrinsic" / "intrinsic_depth.txt").unlink()
    s = SceneFolder(d)
    with pytest.raises(DataError, match=r"intrinsic_depth\.txt.*not found"):
        _ = s.intrinsics_depth
    assert s.intrinsics_color.shape == (3, 3)


def test_read_matrix_file_accepts_3x3_when_asked(tmp_path: Path) -> None:
    p = tmp_path / "k.txt"
    p.write_text("1 0 2\n0 1 3\n0 0 1\n")
    assert read_matrix_file(p, shapes=((4, 4), (3, 3))).shape == (3, 3)
    with pytest.raises(DataError, match="k.txt"):
        read_matrix_file(p)


def test_reads_a_synthetic_scene(tmp_path: Path) -> None:
    from atlas.data.synthetic import generate_scenes

    (p,) = generate_scenes(tmp_path, 1, seed=0, width=32, height=24, num_frames=3, gt_voxel_sizes_m=[])
    s = SceneFolder(p)
    assert s.frame_ids == [0, 1, 2]
    assert s.read_color(0).shape == (24, 32, 3)
    assert s.read_depth(0).max() > 0.3
    assert s.gt_mesh_path == p / "synth_0000_vh_clean_2.labels.ply"
