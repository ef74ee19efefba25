"""Ground-truth volumes (atlas.data.prepare): grid fitting, fused TSDF, label radius, files, idempotence."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from atlas.data.prepare import (
    grid_from_bounds,
    label_points,
    load_scene_gt,
    prepare_scene_gt,
    scene_grid,
)
from atlas.data.scene import SceneFolder
from atlas.data.synthetic import generate_scenes
from atlas.runtime.io import DataError, read_ply

SIZES = [0.08, 0.16]


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("prep")
    (p,) = generate_scenes(out, 1, seed=3, width=96, height=72, num_frames=20, gt_voxel_sizes_m=SIZES)
    return p


def _mesh_distance(scene_dir: Path):
    import open3d as o3d

    mesh = read_ply(next(scene_dir.glob("*_vh_clean_2.labels.ply")))
    rs = o3d.t.geometry.RaycastingScene()
    rs.add_triangles(o3d.core.Tensor(mesh["vertices"].astype(np.float32)), o3d.core.Tensor(mesh["faces"].astype(np.uint32)))
    return lambda pts: rs.compute_distance(o3d.core.Tensor(np.asarray(pts, np.float32))).numpy()


def _observed_points(scene: SceneFolder, max_depth: float = 3.0) -> np.ndarray:
    from atlas.data.prepare import backproject_depth

    return np.concatenate([backproject_depth(scene.read_depth(i), scene.intrinsics_depth, scene.read_pose(i), max_depth, 3)
                           for i in scene.frame_ids])


def test_files_and_grid(scene_dir: Path) -> None:
    grids = {}
    for vs in SIZES:
        f = np.load(scene_dir / "gt" / f"tsdf_{int(round(vs * 100)):02d}.npz")
        assert {"tsdf", "labels", "origin_m", "voxel_size_m", "dims", "trunc_vox", "max_depth_m"} <= set(f.files)
        assert f["labels"].dtype == np.uint8 and f["tsdf"].dtype in (np.float16, np.float32)
        assert float(f["trunc_vox"]) == 3.0 and float(f["max_depth_m"]) == 3.0
        grid, tsdf, labels = load_scene_gt(scene_dir, vs)
        assert tsdf.dtype == np.float32 and tsdf.shape == grid.dims == labels.shape
        assert tsdf.min() >= -1 and tsdf.max() <= 1 and (tsdf < 1).any() and (tsdf == 1).any()
        grids[vs] = grid
    fine, coarse = grids[0.08], grids[0.16]
    assert fine.origin_m == coarse.origin_m  # same origin at all scales
    assert all(d % 8 == 0 for d in fine.dims)
    for o in fine.origin_m:  # a multiple of the coarsest voxel size
        assert abs(o / 0.16 - round(o / 0.16)) < 1e-6
    assert coarse.dims == tuple(-(-d // 2) for d in fine.dims)
    # the grid covers every observed point
    pts = _observed_points(SceneFolder(scene_dir))
    ijk = fine.world_to_voxel(pts)
    assert (ijk > -0.5).all() and (ijk < np.array(fine.dims) - 0.5).all()
    index = json.loads((scene_dir / "scene.json").read_text())
    assert index["gt_voxel_sizes_m"] == SIZES and index["num_frames"] == 20
    assert index["generator"]["name"] == "atlas.data.synthetic"


def test_scene_grid_alone(scene_dir: Path) -> None:
    g = scene_grid(scene_dir, 0.04, coarsest_factor=8, margin_m=0.1)
    assert all(d % 8 == 0 for d in g.dims)
    assert all(abs(o / 0.32 - round(o / 0.32)) < 1e-6 for o in g.origin_m)
    g3 = grid_from_bounds([0.05, 0.05, 0.05], [1.0, 2.0, 0.5], 0.04, coarsest_factor=3, margin_m=0.0)
    assert all(d % 24 == 0 for d in g3.dims)
    assert g3.origin_m == (0.0, 0.0, 0.0)


def test_surface_voxels_small_and_free_space_minus_one(scene_dir: Path) -> None:
    scene = SceneFolder(scene_dir)
    grid, tsdf, _ = load_scene_gt(scene_dir, 0.08)
    pts = _observed_points(scene)
    ijk = np.round(grid.world_to_voxel(pts)).astype(int)
    at_surface = np.abs(tsdf[ijk[:, 0], ijk[:, 1], ijk[:, 2]])
    # the nearest voxel centre lies within half a voxel diagonal (7 cm) of the surface: |sdf| <~ 7 / 24
    assert np.median(at_surface) < 0.2
    assert np.quantile(at_surface, 0.95) < 0.45
    # free space in front of the cameras, far from every surface, is exactly -1
    dist = _mesh_distance(scene_dir)
    checked = 0
    for i in scene.frame_ids[::4]:
        T = scene.read_pose(i)
        for t in (0.5, 0.8):
            p = T[:3, 3] + t * T[:3, 2]
            if dist(p[None])[0] < 0.4:
                continue
            q = np.round(grid.world_to_voxel(p)).astype(int)
            assert tsdf[tuple(q)] == -1.0
            checked += 1
    assert checked >= 3


def test_labels_use_true_distance_on_scene(scene_dir: Path) -> None:
    grid, tsdf, labels = load_scene_gt(scene_dir, 0.08)
    near = np.argwhere(np.abs(tsdf) < 1)
    d = _mesh_distance(scene_dir)(grid.voxel_to_world(near))
    lab = labels[near[:, 0], near[:, 1], near[:, 2]]
    assert (lab[d < 0.048] > 0).all()
    assert (lab[d > 0.052] == 0).all()
    assert (d > 0.052).any() and (d < 0.048).any()
    assert (labels[np.abs(tsdf) >= 1] == 0).all()
    assert {1, 2} <= set(np.unique(lab).tolist())  # wall and floor


def test_label_radius_is_a_true_distance() -> None:
    verts = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    faces = np.array([[0, 1, 2]])
    labels = np.array([7, 7, 7])
    q = np.array([[0.2, 0.2, 0.04], [0.2, 0.2, 0.10], [0.2, 0.2, -0.2]])
    np.testing.assert_array_equal(label_points(q, verts, faces, labels, 0.05), [7, 0, 0])
    # point mode: 10 cm from the only labelled point -> 0 (a squared distance 0.01 < 0.05 would label it)
    pts = np.array([[0.0, 0.0, 0.0], [5.0, 0.0, 0.0]])
    np.testing.assert_array_equal(
        label_points(np.array([[0.1, 0.0, 0.0], [0.0, 0.03, 0.0], [5.0, 0.0, 0.049]]), pts, None, np.array([4, 9]), 0.05), [0, 4, 9]
    )
    # nearest *labelled*: an unlabelled vertex closer than a labelled one is ignored
    pts = np.array([[0.0, 0.0, 0.0], [0.04, 0.0, 0.0]])
    np.testing.assert_array_equal(label_points(np.array([[0.01, 0.0, 0.0]]), pts, None, np.array([0, 5]), 0.05), [5])
    # mixed triangle: the label of its nearest labelled corner
    np.testing.assert_array_equal(label_points(np.array([[0.06, 0.04, 0.01]]), verts, faces, np.array([0, 3, 8]), 0.05), [3])


def test_idempotent_and_parameter_change(scene_dir: Path, tmp_path: Path) -> None:
    r = prepare_scene_gt(scene_dir, SIZES)
    assert r["computed"] == []
    f = scene_dir / "gt" / "tsdf_16.npz"
    before = f.stat().st_mtime_ns
    r = prepare_scene_gt(scene_dir, [0.16])
    assert r["computed"] == [] and f.stat().st_mtime_ns == before
    # another parameter: recomputed, still on the same origin
    r = prepare_scene_gt(scene_dir, [0.16], trunc_vox=2.0)
    assert r["computed"] == [0.16]
    g16, t16, _ = load_scene_gt(scene_dir, 0.16)
    g08, _, _ = load_scene_gt(scene_dir, 0.08)
    assert g16.origin_m == g08.origin_m
    assert float(np.load(f)["trunc_vox"]) == 2.0
    prepare_scene_gt(scene_dir, [0.16])  # back to the default parameters
    assert float(np.load(f)["trunc_vox"]) == 3.0


def test_chunked_fusion_equals_one_pass(scene_dir: Path, tmp_path: Path) -> None:
    import shutil

    copy = tmp_path / scene_dir.name
    shutil.copytree(scene_dir, copy)
    prepare_scene_gt(copy, [0.16], chunk_frames=7, overwrite=True)
    _, a, la = load_scene_gt(copy, 0.16)
    _, b, lb = load_scene_gt(scene_dir, 0.16)
    np.testing.assert_allclose(a, b, atol=2e-3)
    assert (la != lb).mean() < 1e-3


def test_missing_gt_raises(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="not prepared"):
        load_scene_gt(tmp_path, 0.08)
    (tmp_path / "gt").mkdir()
    (tmp_path / "gt" / "tsdf_08.npz").write_bytes(b"junk")
    with pytest.raises(DataError, match="tsdf_08.npz"):
        load_scene_gt(tmp_path, 0.08)
