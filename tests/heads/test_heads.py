"""TSDF and semantic heads: losses against hand-computed values, masks, coarse-to-fine clamping."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from atlas.semantics.labels import label_colors
from atlas.geometry.grid import VoxelGrid
from atlas.heads import HEADS, SemSegHead, TSDFHead
from atlas.heads.tsdf import tsdf_valid_mask

VS = 0.04


def _identity_convs(head: torch.nn.Module) -> None:
    """Make every 1x1x1 conv of a 1-channel-in head pass its input through."""
    with torch.no_grad():
        for conv in head.convs:
            conv.weight.fill_(1.0)
            conv.bias.zero_()


def test_registry_builds_heads_in_order() -> None:
    tsdf = HEADS.build({"name": "tsdf"}, in_channels=[8, 4], scales=[2, 1])
    sem = HEADS.build({"name": "semseg"}, in_channels=[8, 4], scales=[2, 1])
    assert isinstance(tsdf, TSDFHead) and isinstance(sem, SemSegHead)
    assert tsdf.order < sem.order
    assert sem.num_classes == 41 and sem.loss_weight == pytest.approx(0.05)


def test_valid_mask_observed_or_all_one_column() -> None:
    target = torch.ones(1, 1, 2, 2, 3)
    target[0, 0, 0, 0, 1] = 0.3  # column (0,0): only this voxel is observed
    target[0, 0, 1, 1, :] = torch.tensor([-1.0, -0.5, 0.9])  # column (1,1): all observed
    valid = tsdf_valid_mask(target)[0, 0]
    assert valid[0, 0].tolist() == [False, True, False]
    assert valid[1, 1].tolist() == [True, True, True]
    assert valid[0, 1].all() and valid[1, 0].all()  # all-one columns: outside the room


def test_tsdf_log_l1_loss_hand_computed() -> None:
    head = TSDFHead(in_channels=[1], scales=[1], loss_weight=2.0)
    target = torch.tensor([[0.5, 1.0], [1.0, 1.0]]).view(1, 1, 2, 1, 2)
    pred = torch.tensor([[-0.5, 0.3], [0.8, 1.0]]).view(1, 1, 2, 1, 2)
    losses = head.loss({"tsdf_04": pred}, {"tsdf_04": target}, {"voxel_size_m": VS})
    # valid: (0,0,0) observed; (0,0,1) not (its column holds an observed voxel); column (1,0) all ones
    expected = (2 * math.log(1.5) + (math.log(2.0) - math.log(1.8)) + 0.0) / 3
    assert set(losses) == {"tsdf/04"}
    assert losses["tsdf/04"].item() == pytest.approx(2.0 * expected, rel=1e-6)

    plain = TSDFHead(in_channels=[1], scales=[1], log_transform=False)
    value = plain.loss({"tsdf_04": pred}, {"tsdf_04": target}, {"voxel_size_m": VS})["tsdf/04"]
    assert value.item() == pytest.approx((1.0 + 0.2 + 0.0) / 3, rel=1e-6)


def test_tsdf_l2_and_band_weight_hand_computed() -> None:
    target = torch.tensor([[0.5, 1.0], [1.0, 1.0]]).view(1, 1, 2, 1, 2)
    pred = torch.tensor([[-0.5, 0.3], [0.8, 1.0]]).view(1, 1, 2, 1, 2)
    # valid voxels as above: (0,0,0) in the band (target 0.5), and the all-ones column (1,0): targets 1, 1
    e_band = 2 * math.log(1.5)  # |f(-0.5) - f(0.5)|
    e_out = [math.log(2.0) - math.log(1.8), 0.0]
    l2 = TSDFHead(in_channels=[1], scales=[1], norm="l2")
    value = l2.loss({"tsdf_04": pred}, {"tsdf_04": target}, {"voxel_size_m": VS})["tsdf/04"]
    assert value.item() == pytest.approx((e_band**2 + sum(e * e for e in e_out)) / 3, rel=1e-6)
    weighted = TSDFHead(in_channels=[1], scales=[1], band_weight=4.0)
    value = weighted.loss({"tsdf_04": pred}, {"tsdf_04": target}, {"voxel_size_m": VS})["tsdf/04"]
    assert value.item() == pytest.approx((4 * e_band + sum(e_out)) / (4 + 2), rel=1e-6)
    with pytest.raises(ValueError, match="norm"):
        TSDFHead(in_channels=[1], scales=[1], norm="huber")
    with pytest.raises(ValueError, match="band_weight"):
        TSDFHead(in_channels=[1], scales=[1], band_weight=0)


def test_coarse_to_fine_clamping() -> None:
    head = TSDFHead(in_channels=[1, 1], scales=[2, 1])
    _identity_convs(head)
    coarse = torch.full((1, 1, 2, 2, 2), 0.1)
    coarse[0, 0, 1, 0, 1] = math.atanh(0.995)
    coarse[0, 0, 0, 1, 0] = -math.atanh(0.995)
    fine = torch.full((1, 1, 4, 4, 3), 0.2, requires_grad=True)  # odd Z: the upsampled mask is cropped
    context = {"voxel_size_m": VS}
    out = head([coarse, fine], context)
    assert set(out) == {"tsdf_08", "tsdf_04"}
    assert out["tsdf_08"].shape == (1, 1, 2, 2, 2) and out["tsdf_04"].shape == (1, 1, 4, 4, 3)

    expected = torch.full((4, 4, 3), math.tanh(0.2))
    expected[2:4, 0:2, 2:3] = 1.0
    expected[0:2, 2:4, 0:2] = -1.0
    assert torch.allclose(out["tsdf_04"][0, 0], expected)
    masks = context["c2f_mask"]
    assert masks["tsdf_08"].dtype == torch.bool and masks["tsdf_08"].all()
    assert masks["tsdf_04"].shape == (1, 1, 4, 4, 3)
    assert torch.equal(masks["tsdf_04"][0, 0], expected.abs() < 1)
    assert int((~masks["tsdf_04"]).sum()) == 2 * 2 * 1 + 2 * 2 * 2

    # clamped children get no loss: a zero target gives log(1 + tanh(0.2)) on the others only
    targets = {"tsdf_08": torch.zeros(1, 1, 2, 2, 2), "tsdf_04": torch.zeros(1, 1, 4, 4, 3)}
    losses = head.loss(out, targets, context)
    assert losses["tsdf/04"].item() == pytest.approx(math.log1p(math.tanh(0.2)), rel=1e-5)
    losses["tsdf/04"].backward()
    grad = fine.grad[0, 0]
    assert (grad[2:4, 0:2, 2:3] == 0).all() and (grad[0:2, 2:4, 0:2] == 0).all()
    assert (grad[0, 0] != 0).all()

    assert torch.equal(head.volumes_to_save(out)["tsdf"], out["tsdf_04"])
    assert head.vertex_attributes(out, np.zeros((3, 3)), None, 0) == {}


def test_clamping_is_transitive_over_three_scales() -> None:
    head = TSDFHead(in_channels=[1, 1, 1], scales=[4, 2, 1])
    _identity_convs(head)
    coarse = torch.zeros(1, 1, 1, 1, 1) - 5.0  # tanh(-5) ~ -0.9999
    out = head([coarse, torch.zeros(1, 1, 2, 2, 2), torch.zeros(1, 1, 4, 4, 4)], {"voxel_size_m": VS})
    assert (out["tsdf_08"] == -1).all() and (out["tsdf_04"] == -1).all()


def test_tsdf_loss_is_zero_not_nan_without_valid_voxels() -> None:
    head = TSDFHead(in_channels=[1, 1], scales=[2, 1])
    _identity_convs(head)
    coarse = torch.full((1, 1, 2, 2, 2), 5.0, requires_grad=True)  # everything clamped
    fine = torch.zeros(1, 1, 4, 4, 4, requires_grad=True)
    context = {"voxel_size_m": VS}
    out = head([coarse, fine], context)
    targets = {"tsdf_08": torch.zeros(1, 1, 2, 2, 2), "tsdf_04": torch.zeros(1, 1, 4, 4, 4)}
    losses = head.loss(out, targets, context)
    assert losses["tsdf/04"].item() == 0.0
    total = sum(losses.values())
    assert torch.isfinite(total)
    total.backward()
    assert torch.isfinite(coarse.grad).all()


def test_tsdf_missing_target_is_a_clear_error() -> None:
    head = TSDFHead(in_channels=[1], scales=[1])
    with pytest.raises(KeyError, match="tsdf_04"):
        head.loss({"tsdf_04": torch.zeros(1, 1, 2, 2, 2)}, {}, {"voxel_size_m": VS})


def _semseg_case(seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    logits = torch.randn(2, 5, 3, 2, 4, generator=g)
    labels = torch.randint(0, 5, (2, 3, 2, 4), generator=g)
    tsdf = torch.rand(2, 1, 3, 2, 4, generator=g) * 2 - 1
    tsdf[torch.rand(tsdf.shape, generator=g) < 0.3] = 1.0
    c2f = torch.rand(2, 1, 3, 2, 4, generator=g) > 0.2
    return logits, labels, tsdf, c2f


def test_semseg_cross_entropy_on_masked_voxels() -> None:
    head = SemSegHead(in_channels=[4], scales=[1], num_classes=5, loss_weight=0.5)
    logits, labels, tsdf, c2f = _semseg_case()
    targets = {"tsdf_04": tsdf, "labels_04": labels}
    context = {"voxel_size_m": VS, "c2f_mask": {"tsdf_04": c2f}}
    loss = head.loss({"semseg_04": logits}, targets, context)["semseg/04"]

    valid = (tsdf[:, 0].abs() < 1) & (labels != 0) & c2f[:, 0]
    assert 0 < int(valid.sum()) < valid.numel()
    masked = torch.where(valid, labels, torch.full_like(labels, -100))
    expected = F.cross_entropy(logits, masked, ignore_index=-100)
    assert loss.item() == pytest.approx(0.5 * expected.item(), rel=1e-6)

    # without a published c2f mask every surface voxel counts
    no_c2f = head.loss({"semseg_04": logits}, targets, {"voxel_size_m": VS})["semseg/04"]
    valid = (tsdf[:, 0].abs() < 1) & (labels != 0)
    masked = torch.where(valid, labels, torch.full_like(labels, -100))
    assert no_c2f.item() == pytest.approx(0.5 * F.cross_entropy(logits, masked, ignore_index=-100).item(), rel=1e-6)


def test_semseg_ignores_label_zero_and_empty_is_zero() -> None:
    head = SemSegHead(in_channels=[4], scales=[1], num_classes=5)
    logits, labels, tsdf, _ = _semseg_case(1)
    logits.requires_grad_(True)
    zero = torch.zeros_like(labels)
    loss = head.loss({"semseg_04": logits}, {"tsdf_04": tsdf, "labels_04": zero}, {"voxel_size_m": VS})["semseg/04"]
    assert loss.item() == 0.0
    loss.backward()
    assert torch.isfinite(logits.grad).all()

    # changing the logits of label-0 voxels does not change the loss
    base = head.loss({"semseg_04": logits}, {"tsdf_04": tsdf, "labels_04": labels}, {"voxel_size_m": VS})["semseg/04"]
    poked = logits.detach().clone()
    poked.permute(0, 2, 3, 4, 1)[labels == 0] += 10.0
    again = head.loss({"semseg_04": poked}, {"tsdf_04": tsdf, "labels_04": labels}, {"voxel_size_m": VS})["semseg/04"]
    assert again.item() == pytest.approx(base.item(), rel=1e-6)

    with pytest.raises(ValueError, match="classes"):
        head.loss({"semseg_04": logits}, {"tsdf_04": torch.zeros_like(tsdf), "labels_04": labels + 5}, {"voxel_size_m": VS})


def test_semseg_forward_multi_scale_and_save() -> None:
    head = SemSegHead(in_channels=[8, 4], scales=[2, 1])
    out = head([torch.randn(1, 8, 2, 2, 2), torch.randn(1, 4, 4, 4, 4)], {"voxel_size_m": VS})
    assert out["semseg_08"].shape == (1, 41, 2, 2, 2) and out["semseg_04"].shape == (1, 41, 4, 4, 4)
    saved = head.volumes_to_save(out)["labels"]
    assert saved.shape == (1, 4, 4, 4) and saved.dtype == torch.uint8
    assert torch.equal(saved.long(), out["semseg_04"].argmax(1))
    targets = {
        "tsdf_08": torch.zeros(1, 1, 2, 2, 2), "labels_08": torch.ones(1, 2, 2, 2, dtype=torch.long),
        "tsdf_04": torch.zeros(1, 1, 4, 4, 4), "labels_04": torch.ones(1, 4, 4, 4, dtype=torch.long),
    }
    losses = head.loss(out, targets, {"voxel_size_m": VS})
    assert set(losses) == {"semseg/08", "semseg/04"} and all(torch.isfinite(v) for v in losses.values())


def test_semseg_vertex_attributes_pick_the_nearest_voxel() -> None:
    head = SemSegHead(in_channels=[4], scales=[1], num_classes=41)
    grid = VoxelGrid((1.0, 2.0, -0.5), VS, (3, 4, 2))
    logits = torch.zeros(2, 41, 3, 4, 2)
    for i in range(3):
        for j in range(4):
            for k in range(2):
                logits[1, 1 + i * 8 + j * 2 + k, i, j, k] = 5.0  # scene 1: a distinct class per voxel
    vertices = np.array([
        [1.0 + 0.015, 2.0 - 0.01, -0.5 + 0.019],  # voxel (0, 0, 0)
        [1.0 + 2 * VS - 0.019, 2.0 + 3 * VS + 0.01, -0.5 + VS],  # voxel (2, 3, 1)
        [1.0 + 1 * VS + 0.021, 2.0 + 1 * VS, -0.5],  # rounds up to voxel (2, 1, 0)
        [5.0, -3.0, 9.0],  # far outside: clipped to voxel (2, 0, 1)
    ])
    attrs = head.vertex_attributes({"semseg_04": logits}, vertices, grid, 1)
    expected = np.array([1, 1 + 2 * 8 + 3 * 2 + 1, 1 + 2 * 8 + 1 * 2, 1 + 2 * 8 + 1], dtype=np.uint16)
    assert attrs["label"].dtype == np.uint16 and np.array_equal(attrs["label"], expected)
    assert attrs["colors"].dtype == np.uint8 and attrs["colors"].shape == (4, 3)
    assert np.array_equal(attrs["colors"], label_colors()[expected])

    empty = head.vertex_attributes({"semseg_04": logits}, np.zeros((0, 3)), grid, 0)
    assert empty["label"].shape == (0,) and empty["colors"].shape == (0, 3)
    with pytest.raises(ValueError, match="grid dims"):
        head.vertex_attributes({"semseg_04": logits}, vertices, VoxelGrid((0, 0, 0), VS, (3, 4, 3)), 0)


def test_tsdf_head_with_a_prior_starts_from_it_at_every_scale():
    from atlas.geometry.grid import VoxelGrid, scale_context
    from atlas.heads.tsdf import TSDFHead

    head = TSDFHead(in_channels=[4, 4, 4], scales=[4, 2, 1], use_prior=True, prior_gain=2.0)
    assert head.uses_prior and all(c.in_channels == 6 for c in head.convs)
    with torch.no_grad():  # only the prior path: features and bias off
        for conv in head.convs:
            conv.weight[:, :4] = 0
            conv.bias.zero_()
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.04, (16, 8, 8))
    prior = torch.rand(1, 2, 16, 8, 8) - 0.5  # |tsdf| < 0.5: tanh(2 x) < 0.99, no coarse-to-fine clamping
    decoded = [torch.randn(1, 4, 4, 2, 2), torch.randn(1, 4, 8, 4, 4), torch.randn(1, 4, 16, 8, 8)]
    ctx = scale_context([grid], [4, 2, 1], 0.04)
    ctx.update({"c2f_mask": {}, "prior": prior})
    out = head(decoded, ctx)
    for key, s in zip(head.keys(grid), (4, 2, 1)):
        # coarse voxel k is centred on finest voxel s * k
        assert torch.allclose(out[key], torch.tanh(2.0 * prior[:, :1, ::s, ::s, ::s]), atol=1e-6), key


def test_tsdf_head_with_a_prior_needs_one():
    from atlas.geometry.grid import VoxelGrid, scale_context
    from atlas.heads.tsdf import TSDFHead
    from atlas.model.module import AtlasModel

    head = TSDFHead(in_channels=[4], scales=[1], use_prior=True)
    ctx = scale_context([VoxelGrid((0.0, 0.0, 0.0), 0.04, (8, 8, 8))], [1], 0.04)
    ctx.update({"c2f_mask": {}, "prior": None})
    with pytest.raises(ValueError, match="use_prior"):
        head([torch.randn(1, 4, 8, 8, 8)], ctx)
    cfg = {"backbone": {"name": "colour"}, "accumulator": {"name": "ray_cue", "mean": True, "variance": True, "ray": False},
           "decoder": {"name": "encoder_decoder", "channels": [8, 16, 32, 64]},
           "heads": {"tsdf": {"use_prior": True}}, "voxel_size_m": 0.04}
    with pytest.raises(ValueError, match="provides none"):
        AtlasModel(cfg)


@pytest.mark.parametrize("accumulator,expect", [({"name": "ray_cue", "mean": True, "ray": False}, False),
                                                 ({"name": "ray_cue"}, True),
                                                 ({"name": "mean", "with_variance": True}, False),  # older configs
                                                 ({"name": "mean", "with_variance": True, "ray_tsdf": True}, True)])
def test_use_prior_auto_follows_the_accumulator(accumulator, expect):
    from atlas.model.module import AtlasModel

    cfg = {"backbone": {"name": "colour"}, "accumulator": accumulator,
           "decoder": {"name": "encoder_decoder", "channels": [8, 16, 32, 64]},
           "heads": {"tsdf": {"use_prior": "auto"}}, "voxel_size_m": 0.08}
    model = AtlasModel(cfg)
    assert model.heads["tsdf"].uses_prior is expect
    assert model.cfg["heads"]["tsdf"]["use_prior"] == "auto"  # the checkpoint keeps the choice, resolved again on load
    with pytest.raises(ValueError, match="true, false or auto"):
        TSDFHead(in_channels=[4], scales=[1], use_prior="sometimes")
