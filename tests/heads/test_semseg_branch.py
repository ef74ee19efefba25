"""SemSegHead with a 3D CNN of its own (branch): shapes, the prior it needs, and no gradient into the shared decoder."""

import pytest
import torch

from atlas.geometry.grid import VoxelGrid, scale_context
from atlas.heads.semseg import SemSegHead

BRANCH = {"channels": [4, 8, 16, 32], "encoder_blocks": [1, 1, 1, 1], "decoder_blocks": [1, 1, 1]}


def _inputs(grad=True):
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.08, (16, 16, 8))
    ctx = scale_context([grid], [4, 2, 1], 0.08)
    decoded = [torch.randn(1, c, *[-(-d // s) for d in grid.dims], requires_grad=grad)
               for c, s in zip((12, 10, 6), (4, 2, 1))]
    ctx["prior"] = torch.randn(1, 2, *grid.dims)
    return decoded, ctx


def test_branch_outputs_every_scale_and_leaves_the_decoder_untrained():
    torch.manual_seed(0)
    head = SemSegHead([12, 10, 6], [4, 2, 1], num_classes=5, branch=BRANCH)
    assert head.uses_prior and not head.pointwise
    decoded, ctx = _inputs()
    out = head(decoded, ctx)
    shapes = sorted(tuple(v.shape) for v in out.values())
    assert shapes == sorted([(1, 5, 4, 4, 2), (1, 5, 8, 8, 4), (1, 5, 16, 16, 8)])
    sum(v.sum() for v in out.values()).backward()
    assert all(d.grad is None for d in decoded)  # the finest volume is read detached, the coarser not at all
    assert all(p.grad is not None for p in head.branch.parameters() if p.requires_grad)


def test_branch_needs_the_prior_and_matching_scales():
    head = SemSegHead([12, 10, 6], [4, 2, 1], num_classes=5, branch=BRANCH)
    decoded, ctx = _inputs(grad=False)
    ctx["prior"] = None
    with pytest.raises(ValueError, match="prior"):
        head(decoded, ctx)
    with pytest.raises(ValueError, match="scales"):
        SemSegHead([12, 10, 6], [4, 2, 1], num_classes=5, branch={"channels": [4, 8, 16], "encoder_blocks": [1, 1, 1], "decoder_blocks": [1, 1]})


def test_without_a_branch_the_head_is_pointwise_and_reads_no_prior():
    head = SemSegHead([12, 10, 6], [4, 2, 1], num_classes=5)
    assert head.pointwise and not head.uses_prior and head.branch is None
