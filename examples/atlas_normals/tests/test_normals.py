"""Tests of the example plugin: an analytic case for its target, then atlas's contract checks."""

import math

import pytest
import torch
from atlas_normals.head import NormalsHead, tsdf_normals

from atlas.plugins.testing import check_head


def test_target_normal_of_a_tilted_plane_points_into_free_space():
    # TSDF of the plane n . x = 4 (voxel units), negative on the camera side (n . x < 4), truncated at 3 voxels
    n = torch.tensor([0.6, 0.0, 0.8])
    ijk = torch.stack(torch.meshgrid(*(torch.arange(10.0),) * 3, indexing="ij"))  # (3, 10, 10, 10)
    tsdf = ((n[:, None, None, None] * ijk).sum(0) - 4.0).div(3.0).clamp(-1, 1)[None, None]
    normals, valid = tsdf_normals(tsdf)
    assert valid.sum() > 50
    expected = -n  # free space is where the TSDF decreases
    cos = (normals * expected[None, :, None, None, None]).sum(1, keepdim=True)[valid]
    assert torch.allclose(cos, torch.ones_like(cos), atol=1e-5)
    assert not valid[..., 0, :, :].any()  # borders are never valid


def test_loss_is_zero_for_the_true_normals_and_two_for_the_opposite():
    head = NormalsHead([4], [1], loss_weight=1.0)
    n = torch.tensor([0.0, 0.0, 1.0])
    ijk = torch.arange(8.0).view(1, 1, 1, 8).expand(1, 8, 8, 8)
    tsdf = ((ijk - 3.5) / 3).clamp(-1, 1)[None]
    target, _ = tsdf_normals(tsdf)
    ctx = {"voxel_size_m": 0.08, "c2f_mask": {}}
    right = {"normals_08": target}
    wrong = {"normals_08": -target}
    assert head.loss(right, {"tsdf_08": tsdf}, ctx)["normals/08"].item() == pytest.approx(0.0, abs=1e-6)
    assert head.loss(wrong, {"tsdf_08": tsdf}, ctx)["normals/08"].item() == pytest.approx(2.0, abs=1e-6)
    assert math.isclose(float((target[:, :, 4, 4, 4] * -n).sum()), 1.0, abs_tol=1e-6)


def test_meets_the_atlas_head_contract(tmp_path):
    check_head("normals", tmp_path)
