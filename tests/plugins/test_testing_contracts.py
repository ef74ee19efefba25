"""atlas.plugins.testing: good parts pass the contract checks, broken ones fail with a message naming the problem."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from atlas.accumulators.mean import MeanAccumulator
from atlas.accumulators.ray_cue import RayCueAccumulator
from atlas.accumulators.ray_placement import RayPlacementAccumulator
from atlas.backbones import BACKBONES
from atlas.geometry.grid import scale_key
from atlas.heads import HEADS, Head
from atlas.plugins.testing import (
    ContractError,
    build_model,
    check_accumulator,
    check_backbone,
    check_checkpoint_roundtrip,
    check_head_builds_from_yaml,
    check_head_loss,
    check_outputs_saved,
    tiny_batch,
)


@pytest.fixture(scope="module")
def scene(tiny_scenes):
    return tiny_scenes / "synth_0000"


class ProbeHead(Head):
    """A small well-behaved head (occupancy logits, BCE against |tsdf*| < 1); subclasses break one thing."""

    order = 50

    def __init__(self, in_channels, scales):
        super().__init__(in_channels, scales)
        self.convs = nn.ModuleList(nn.Conv3d(c, 1, 1) for c in in_channels)

    def forward(self, decoded, context):
        vs = context["voxel_size_m"]
        return {scale_key("probe", vs * s): conv(x).float() for conv, x, s in zip(self.convs, decoded, self.scales)}

    def loss(self, outputs, targets, context):
        vs = context["voxel_size_m"]
        s = self.scales[-1]
        target = (targets[scale_key("tsdf", vs * s)].abs() < 1).float()
        return {"probe/occ": nn.functional.binary_cross_entropy_with_logits(outputs[scale_key("probe", vs * s)], target)}

    def volumes_to_save(self, outputs):
        key = max((k for k in outputs if k.startswith("probe_")), key=lambda k: outputs[k][0, 0].numel())
        return {"probe": outputs[key][:, 0]}


class NanLossHead(ProbeHead):
    def loss(self, outputs, targets, context):
        return {"nan/occ": super().loss(outputs, targets, context)["probe/occ"] * float("nan")}


class DetachedLossHead(ProbeHead):
    def loss(self, outputs, targets, context):
        return {"detached/occ": super().loss(outputs, targets, context)["probe/occ"].detach()}


class UnsavedStateHead(ProbeHead):
    """Keeps a random scale as a plain attribute: not in the state_dict, so a reloaded model differs."""

    def __init__(self, in_channels, scales):
        super().__init__(in_channels, scales)
        self.scale = float(torch.rand(()) + 1.0)

    def forward(self, decoded, context):
        return {k: v * self.scale for k, v in super().forward(decoded, context).items()}


class SavesNothingHead(ProbeHead):
    def volumes_to_save(self, outputs):
        return {}


def _model_with(monkeypatch, name, cls):
    monkeypatch.setitem(HEADS._objects, name, cls)
    return build_model(["heads=[tsdf]", f"+heads.{name}={{}}"])


@pytest.mark.slow
def test_good_head_passes_every_check(monkeypatch, scene, tmp_path):
    model = _model_with(monkeypatch, "probe", ProbeHead)
    batch = tiny_batch(model, scene)
    losses = check_head_loss(model, "probe", batch)
    assert set(losses) == {"probe/occ"}
    loaded = check_checkpoint_roundtrip(model, "probe", batch, tmp_path)
    saved = check_outputs_saved(loaded, "probe", scene, tmp_path)
    assert saved == {"npz": ["probe"], "mesh": []}


def test_builtin_heads_build_from_their_yaml_and_backpropagate(scene):
    model = check_head_builds_from_yaml("semseg")
    check_head_loss(model, "semseg", tiny_batch(model, scene))


@pytest.mark.parametrize("cls, match", [(NanLossHead, "is not finite"), (DetachedLossHead, "do not depend on any parameter")])
def test_bad_losses_are_reported(monkeypatch, scene, cls, match):
    model = _model_with(monkeypatch, "bad", cls)
    with pytest.raises(ContractError, match=f"head 'bad': .*{match}"):
        check_head_loss(model, "bad", tiny_batch(model, scene))


def test_state_outside_the_state_dict_fails_the_round_trip(monkeypatch, scene, tmp_path):
    model = _model_with(monkeypatch, "bad", UnsavedStateHead)
    with pytest.raises(ContractError, match="differs after the checkpoint round trip"):
        check_checkpoint_roundtrip(model, "bad", tiny_batch(model, scene), tmp_path)


@pytest.mark.slow
def test_head_that_saves_nothing_is_reported(monkeypatch, scene, tmp_path):
    model = _model_with(monkeypatch, "bad", SavesNothingHead)
    with pytest.raises(ContractError, match="returned nothing"):
        check_outputs_saved(model, "bad", scene, tmp_path)


def test_head_without_yaml_is_reported():
    with pytest.raises(ContractError, match="(?s)does not compose.*atlas.configs"):
        check_head_builds_from_yaml("no_such_head")


def test_accumulators_pass_and_a_detaching_one_fails():
    check_accumulator(MeanAccumulator())
    check_accumulator(RayCueAccumulator(mean=True, variance=True, ray=False))
    check_accumulator(RayCueAccumulator(mean=True, variance=True, ray_width=8))
    check_accumulator(RayPlacementAccumulator(num_bins=8, hidden_channels=4))

    class Detaching(MeanAccumulator):
        def add(self, features, intrinsics, cam_to_world):
            super().add(features.detach(), intrinsics, cam_to_world)

    with pytest.raises(ContractError, match="not differentiable"):
        check_accumulator(Detaching())

    class WrongChannels(MeanAccumulator):
        def out_channels(self, in_channels):
            return in_channels + 1

    with pytest.raises(ContractError, match="result volume is"):
        check_accumulator(WrongChannels())


def test_backbones_pass_and_a_wrong_stride_fails():
    bb = BACKBONES.build({"name": "light_fpn", "out_channels": 8})
    check_backbone(bb)
    bb.stride = 8
    with pytest.raises(ContractError, match="output is"):
        check_backbone(bb)


def test_a_part_that_declares_fixed_is_checked_for_weights_randomness_and_state():
    check_backbone(BACKBONES.build({"name": "colour"}))  # fixed, and it is
    learned = BACKBONES.build({"name": "light_fpn", "out_channels": 8})
    learned.fixed = True
    with pytest.raises(ContractError, match="has parameters"):
        check_backbone(learned)

    class Noisy(torch.nn.Module):
        stride, out_channels, fixed = 1, 3, True

        def forward(self, images):
            return torch.nn.functional.dropout(images, 0.5, training=self.training)

    with pytest.raises(ContractError, match="differ"):
        check_backbone(Noisy())

    class Remembering(MeanAccumulator):  # keeps a running offset across volumes: not fixed
        def __init__(self):
            super().__init__()
            self.calls = 0

        def result(self):
            self.calls += 1
            volume, weight = super().result()
            return volume + self.calls, weight

    with pytest.raises(ContractError, match="differ"):
        check_accumulator(Remembering())
