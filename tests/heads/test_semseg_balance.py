"""The semantic head's class balance: the weighted cross-entropy against its definition."""

import pytest
import torch
import torch.nn.functional as F

from atlas.geometry.grid import VoxelGrid, scale_key
from atlas.heads.semseg import SemSegHead


def _case(seed=0):
    g = torch.Generator().manual_seed(seed)
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.08, (4, 4, 2))
    logits = torch.randn(1, 5, 4, 4, 2, generator=g)
    labels = torch.ones(1, 4, 4, 2, dtype=torch.long)  # class 1 dominates
    labels[0, 0, 0, :] = 3
    labels[0, 1, 0, 0] = 4
    labels[0, 3, 3, 1] = 0  # unlabelled: ignored
    tsdf = torch.zeros(1, 1, 4, 4, 2)
    key = scale_key("semseg", grid)
    targets = {scale_key("tsdf", grid): tsdf, scale_key("labels", grid): labels}
    ctx = {"voxel_size_m": 0.08}
    return logits, labels, key, targets, ctx


def _head(p):
    return SemSegHead([8], [1], num_classes=5, loss_weight=1.0, class_balance=p)


def _loss(head, logits, key, targets, ctx):
    from atlas.geometry.grid import context_keys

    keys = context_keys(ctx, "semseg", head.scales)
    out = head.loss({keys[0]: logits}, targets, ctx)
    return next(iter(out.values()))


def test_no_balance_is_the_plain_mean_cross_entropy():
    logits, labels, key, targets, ctx = _case()
    got = _loss(_head(0.0), logits, key, targets, ctx)
    keep = labels[0] != 0
    want = F.cross_entropy(logits[0].permute(1, 2, 3, 0)[keep], labels[0][keep])
    assert float(got) == pytest.approx(float(want), rel=1e-6)


def test_full_balance_is_the_mean_over_classes_of_each_class_mean():
    logits, labels, key, targets, ctx = _case()
    got = _loss(_head(1.0), logits, key, targets, ctx)
    flat = logits[0].permute(1, 2, 3, 0).reshape(-1, 5)
    lab = labels[0].reshape(-1)
    per_voxel = F.cross_entropy(flat, lab.clamp(min=0), reduction="none")
    means = [per_voxel[lab == c].mean() for c in (1, 3, 4)]
    assert float(got) == pytest.approx(float(torch.stack(means).mean()), rel=1e-5)


def test_half_balance_weighs_each_voxel_by_its_class_count_to_the_minus_half():
    logits, labels, key, targets, ctx = _case()
    got = _loss(_head(0.5), logits, key, targets, ctx)
    flat = logits[0].permute(1, 2, 3, 0).reshape(-1, 5)
    lab = labels[0].reshape(-1)
    keep = lab != 0
    per_voxel = F.cross_entropy(flat[keep], lab[keep], reduction="none")
    counts = {c: int((lab == c).sum()) for c in (1, 3, 4)}
    w = torch.tensor([counts[int(c)] ** -0.5 for c in lab[keep]])
    assert float(got) == pytest.approx(float((w * per_voxel).sum() / w.sum()), rel=1e-5)


def test_class_balance_outside_zero_to_one_is_refused():
    with pytest.raises(ValueError, match="class_balance"):
        _head(1.5)
