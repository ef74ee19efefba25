"""3D metrics against analytic cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from atlas.evaluation.metrics import downsample_points, mesh_metrics, tsdf_l1


def _lattice(spacing=0.1, n=6):
    g = np.stack(np.meshgrid(*[np.arange(n) * spacing] * 3, indexing="ij"), -1).reshape(-1, 3)
    return g + 0.0123


@pytest.mark.parametrize("d", [0.01, 0.03, 0.07])
def test_shifted_point_set(d):
    gt = _lattice()  # spacing 10 cm: the nearest neighbour of a point shifted by < 5 cm is its original
    pred = gt + np.array([0.0, d, 0.0])
    m = mesh_metrics(pred, gt, threshold_m=0.05)
    assert set(m) == {"acc", "comp", "prec", "recall", "fscore"}
    if d < 0.05:
        assert math.isclose(m["acc"], d, rel_tol=1e-9) and math.isclose(m["comp"], d, rel_tol=1e-9)
        assert m["prec"] == 1 and m["recall"] == 1 and m["fscore"] == 1
    else:  # 7 cm shift: the nearest neighbour is the next lattice row, 3 cm away, except for one border row
        assert math.isclose(m["prec"], 5 / 6) and math.isclose(m["recall"], 5 / 6)
        assert math.isclose(m["acc"], (5 * 0.03 + 0.07) / 6) and math.isclose(m["comp"], (5 * 0.03 + 0.07) / 6)
    m2 = mesh_metrics(pred, gt, threshold_m=0.005)
    assert m2["prec"] == 0 and m2["recall"] == 0 and m2["fscore"] == 0


def test_shift_above_threshold_isolated_points():
    gt = _lattice(spacing=1.0, n=3)
    for d, expect in [(0.04, 1.0), (0.06, 0.0)]:
        m = mesh_metrics(gt + np.array([d, 0, 0]), gt, threshold_m=0.05)
        assert math.isclose(m["acc"], d, rel_tol=1e-9) and math.isclose(m["comp"], d, rel_tol=1e-9)
        assert m["prec"] == expect and m["recall"] == expect and m["fscore"] == expect


def test_identical_sets_and_direction_of_precision_recall():
    gt = _lattice()
    m = mesh_metrics(gt, torch.tensor(gt), threshold_m=0.05)
    assert m["acc"] == 0 and m["comp"] == 0 and m["fscore"] == 1
    # prediction = the lower half of the GT: every predicted point is right (precision 1),
    # but only half of the GT is recovered (recall 0.5) -- the release had these swapped
    pred = gt[gt[:, 2] < 0.3]
    m = mesh_metrics(pred, gt, threshold_m=0.05)
    assert m["prec"] == 1.0 and m["recall"] == 0.5
    assert math.isclose(m["fscore"], 2 * 0.5 / 1.5)
    assert m["acc"] == 0 and m["comp"] > 0
    # comp analytic: GT rows at z = 0.3, 0.4, 0.5 are 0.1, 0.2, 0.3 m from the nearest kept row (z = 0.2)
    assert math.isclose(m["comp"], (0 + 0 + 0 + 0.1 + 0.2 + 0.3) / 6, rel_tol=1e-9)


def test_empty_prediction():
    m = mesh_metrics(np.zeros((0, 3)), _lattice())
    assert m == {"acc": float("inf"), "comp": float("inf"), "prec": 0.0, "recall": 0.0, "fscore": 0.0}
    m = mesh_metrics(_lattice(), np.zeros((0, 3)))
    assert m["fscore"] == 0 and math.isinf(m["acc"])


def test_tsdf_l1():
    gt = np.ones((4, 4, 4))
    gt[0] = -0.5
    gt[1] = 0.25
    pred = np.zeros((4, 4, 4))
    pred[1] = 1.0
    # observed voxels: slabs 0 and 1 (|0 - (-0.5)| = 0.5 and |1 - 0.25| = 0.75)
    assert math.isclose(tsdf_l1(pred, gt), (0.5 + 0.75) / 2)
    assert math.isclose(tsdf_l1(torch.tensor(pred), torch.tensor(gt)), 0.625)
    assert math.isnan(tsdf_l1(pred, np.ones((4, 4, 4))))
    with pytest.raises(ValueError):
        tsdf_l1(pred, gt[:2])


def test_downsample_points_against_naive():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.1, 0.1, size=(2000, 3))
    out = downsample_points(pts, 0.02)
    cells = {}
    for p in pts:
        cells.setdefault(tuple(np.floor(p / 0.02).astype(int)), []).append(p)
    ref = np.array([np.mean(cells[k], axis=0) for k in sorted(cells)])
    assert out.shape == ref.shape
    assert np.allclose(np.sort(out, axis=0), np.sort(ref, axis=0))
    assert np.allclose(out[np.lexsort(out.T[::-1])], ref[np.lexsort(ref.T[::-1])])
    # three points in one cube become their mean; a point in another cube stays
    p = np.array([[0.001, 0.001, 0.001], [0.019, 0.001, 0.001], [0.01, 0.01, 0.01], [0.05, 0.0, 0.0]])
    out = downsample_points(p, 0.02)
    assert np.allclose(out, [[0.01, 0.004, 0.004], [0.05, 0.0, 0.0]])
    assert downsample_points(np.zeros((0, 3))).shape == (0, 3)


# -- meshes moved along their normals ------------------------------------------------------------
def _plane_mesh(size=1.0, n=11, z=0.0123):
    xs = np.linspace(0.0, size, n)
    gx, gy = np.meshgrid(xs, xs, indexing="ij")
    v = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, z)], 1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    f = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return v, f


@pytest.mark.parametrize("mode", ["dense", "samples"])
@pytest.mark.parametrize("d", [0.03, 0.07])
def test_plane_moved_along_its_normal(mode, d):
    from atlas.evaluation.scene_eval import mesh_points

    v, f = _plane_mesh()
    gt = mesh_points(v, f, mode, point_voxel_m=0.02, num_samples=5000, seed=3)
    pred = mesh_points(v + [0, 0, d], f, mode, point_voxel_m=0.02, num_samples=5000, seed=3)
    # every moved point has its original exactly d away, every other GT point farther: Acc = Comp = d
    m = mesh_metrics(pred, gt, threshold_m=0.05)
    assert math.isclose(m["acc"], d, rel_tol=1e-9) and math.isclose(m["comp"], d, rel_tol=1e-9)
    expect = 1.0 if d < 0.05 else 0.0
    assert m["prec"] == expect and m["recall"] == expect and m["fscore"] == expect


@pytest.mark.parametrize("d", [0.02, 0.08])
def test_sphere_moved_along_its_normals(d):
    import trimesh

    from atlas.evaluation.scene_eval import mesh_points

    s = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    v = np.asarray(s.vertices)
    normals = v / np.linalg.norm(v, axis=1, keepdims=True)
    # vertices moved radially: the nearest GT vertex of each is its own original (distance d)
    gt = mesh_points(v, s.faces, "vertices", point_voxel_m=1e-5)
    pred = mesh_points(v + d * normals, s.faces, "vertices", point_voxel_m=1e-5)
    m = mesh_metrics(pred, gt, threshold_m=0.05)
    assert math.isclose(m["acc"], d, rel_tol=1e-6) and math.isclose(m["comp"], d, rel_tol=1e-6)
    expect = 1.0 if d < 0.05 else 0.0
    assert m["prec"] == expect and m["recall"] == expect


def test_identical_meshes_score_perfectly():
    from atlas.evaluation.scene_eval import mesh_points

    v, f = _plane_mesh()
    p = mesh_points(v, f, "dense")
    m = mesh_metrics(p, p.copy(), threshold_m=0.05)
    assert m == {"acc": 0.0, "comp": 0.0, "prec": 1.0, "recall": 1.0, "fscore": 1.0}
    tsdf = np.linspace(-1, 1, 64).reshape(4, 4, 4)
    assert tsdf_l1(tsdf, tsdf) == 0.0


def test_distances_are_clamped_only_in_the_means():
    gt = _lattice(spacing=1.0, n=2)
    pred = np.concatenate([gt + [0.01, 0, 0], [[50.0, 0, 0]]])  # one far outlier, 49 m from the GT
    free = mesh_metrics(pred, gt, threshold_m=0.05)
    clamped = mesh_metrics(pred, gt, threshold_m=0.05, clamp_m=1.0)
    n = len(pred)
    assert math.isclose(clamped["acc"], (8 * 0.01 + 1.0) / n) and free["acc"] > 5
    assert clamped["prec"] == free["prec"] == 8 / 9 and clamped["recall"] == 1.0
    assert mesh_metrics(np.zeros((0, 3)), gt, clamp_m=1.0)["acc"] == 1.0


def test_nearest_distances_against_brute_force():
    from atlas.evaluation.metrics import nearest_distances

    rng = np.random.default_rng(5)
    ref = np.concatenate([rng.uniform(0, 1, (300, 3)) * [1, 1, 0], rng.uniform(0, 1, (100, 3))])  # a plane + a cloud
    query = np.concatenate([rng.uniform(-3, 4, (200, 3)), ref[:20] + 1e-3])  # far and near points
    brute = np.sqrt(((query[:, None, :] - ref[None]) ** 2).sum(-1)).min(1)
    assert np.allclose(nearest_distances(query, ref), brute, rtol=0, atol=1e-12)
    assert np.isinf(nearest_distances(query, np.zeros((0, 3)))).all()
    assert nearest_distances(np.zeros((0, 3)), ref).shape == (0,)
