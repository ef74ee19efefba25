import os

import numpy as np
import pytest
import torch

from atlas.geometry.grid import VoxelGrid, scale_key
from atlas.runtime.io import atomic_path, load_npz, read_ply, save_npz_atomic, write_ply, write_text_atomic, DataError


def test_voxel_centres_and_world_to_voxel_round_trip():
    g = VoxelGrid((1.0, -2.0, 0.5), 0.1, (4, 3, 2))
    c = g.voxel_centres()
    assert c.shape == (4, 3, 2, 3)
    assert torch.allclose(c[2, 1, 1], torch.tensor([1.2, -1.9, 0.6]))
    ijk = g.world_to_voxel(c)
    assert torch.allclose(ijk[3, 2, 1], torch.tensor([3.0, 2.0, 1.0]), atol=1e-5)
    assert np.allclose(g.voxel_to_world(np.array([3, 2, 1])), [1.3, -1.8, 0.6])


def test_downsample_keeps_origin_and_coincident_centres():
    g = VoxelGrid((0.0, 0.0, 0.0), 0.04, (160, 160, 64))
    c = g.downsample(4)
    assert c.dims == (40, 40, 16) and abs(c.voxel_size_m - 0.16) < 1e-12 and c.origin_m == g.origin_m
    assert torch.allclose(c.voxel_centres()[1, 2, 3], g.voxel_centres()[4, 8, 12])
    assert g.memory_bytes(32) == 32 * 160 * 160 * 64 * 4
    assert scale_key("tsdf", 0.04) == "tsdf_04" and scale_key("tsdf", 0.16) == "tsdf_16"
    assert VoxelGrid.from_dict(g.to_dict()) == g


def test_bad_grid_values_raise():
    with pytest.raises(ValueError):
        VoxelGrid((0, 0, 0), 0.0, (1, 1, 1))
    with pytest.raises(ValueError):
        VoxelGrid((0, 0, 0), 0.1, (0, 1, 1))


def test_atomic_write_keeps_previous_file_on_failure(tmp_path):
    target = tmp_path / "out.txt"
    write_text_atomic(target, "first")
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half-writ")
            raise RuntimeError("disk full")
    assert target.read_text() == "first"
    assert [p.name for p in tmp_path.iterdir()] == ["out.txt"]  # no temporary left behind


def test_output_folder_that_cannot_be_created_is_a_clear_error(tmp_path):
    blocker = tmp_path / "not_a_folder"
    blocker.write_text("a file where a folder should be")
    with pytest.raises(OSError, match="cannot create output folder"):
        write_text_atomic(blocker / "sub" / "x.txt", "data")
    assert blocker.read_text() == "a file where a folder should be"


def test_unwritable_folder_is_a_clear_error(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    os.chmod(ro, 0o500)
    try:
        if os.access(ro, os.W_OK):  # running as root: permissions are not enforced
            pytest.skip("permissions not enforced for this user")
        with pytest.raises(PermissionError, match="not writable"):
            write_text_atomic(ro / "x.txt", "data")
    finally:
        os.chmod(ro, 0o700)


def test_npz_and_ply_round_trip(tmp_path):
    save_npz_atomic(tmp_path / "a.npz", {"tsdf": np.ones((2, 3, 4), np.float32)})
    assert load_npz(tmp_path / "a.npz")["tsdf"].shape == (2, 3, 4)
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(DataError, match="bad.npz"):
        load_npz(tmp_path / "bad.npz")
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float64)
    f = np.array([[0, 1, 2]])
    write_ply(tmp_path / "m.ply", v, f, colors=np.full((3, 3), 200, np.uint8),
              vertex_properties={"label": np.array([1, 2, 3], np.uint16)})
    m = read_ply(tmp_path / "m.ply")
    assert np.allclose(m["vertices"], v) and (m["faces"] == f).all()
    assert (m["label"] == [1, 2, 3]).all() and (m["colors"] == 200).all()


def test_atomic_writes_get_the_umask_mode_not_0600(tmp_path):
    import os

    from atlas.runtime.io import write_text_atomic

    old = os.umask(0o022)
    try:
        write_text_atomic(tmp_path / "a.txt", "x")
    finally:
        os.umask(old)
    assert (tmp_path / "a.txt").stat().st_mode & 0o777 == 0o644


def test_baseline_predictions_use_the_one_schema(tmp_path):
    from atlas.baselines.gt_fusion import save_prediction
    from atlas.geometry.prediction import Prediction
    from atlas.geometry.grid import VoxelGrid, grid_from_arrays

    grid = VoxelGrid((0.5, -1.0, 0.25), 0.08, (4, 5, 6))
    tsdf = np.ones(grid.dims, np.float32)
    npz, _ = save_prediction(Prediction(np.zeros((0, 3)), np.zeros((0, 3), np.int64), tsdf=tsdf, grid=grid), tmp_path, "s")
    with np.load(npz) as f:
        arrays = {k: f[k] for k in f.files}
    assert {"tsdf", "origin_m", "voxel_size_m", "dims"} <= set(arrays)
    assert grid_from_arrays(arrays) == grid
