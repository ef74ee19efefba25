"""The accumulator's typed result (:class:`atlas.accumulators.base.VolumeResult`): its shapes, the prior that
travels beside the features, and the plain ``(volume, weight)`` tuple of earlier accumulators (wrapped)."""

from __future__ import annotations

import pytest
import torch

from atlas.accumulators import ACCUMULATORS
from atlas.accumulators.base import Accumulator, VolumeResult, volume_result
from atlas.accumulators.mean import MeanAccumulator
from atlas.plugins.testing import ContractError, build_model, check_accumulator, tiny_batch, tiny_scene

DIMS = (4, 3, 2)


def test_a_result_checks_its_shapes_and_unpacks_as_the_former_pair():
    f, w, p = torch.rand(5, *DIMS), torch.rand(1, *DIMS), torch.rand(2, *DIMS)
    r = VolumeResult(f, w, p)
    volume, weight = r
    assert volume is f and weight is w and r.prior is p
    assert VolumeResult(f, w).prior is None
    with pytest.raises(ValueError, match="weight must be"):
        VolumeResult(f, torch.rand(1, 4, 3, 3))
    with pytest.raises(ValueError, match="prior must be"):
        VolumeResult(f, w, torch.rand(1, *DIMS))
    with pytest.raises(ValueError, match="features must be"):
        VolumeResult(torch.rand(*DIMS), w)
    with pytest.raises(AttributeError):
        r.prior = None  # frozen


def test_a_plain_pair_is_wrapped_and_anything_else_is_a_clear_error():
    f, w = torch.rand(5, *DIMS), torch.rand(1, *DIMS)
    r = volume_result((f, w), MeanAccumulator())
    assert isinstance(r, VolumeResult) and r.features is f and r.weight is w and r.prior is None
    same = VolumeResult(f, w)
    assert volume_result(same) is same

    class Three(Accumulator):
        pass

    with pytest.raises(TypeError, match=r"accumulator Three: result\(\) returned a tuple of 3"):
        volume_result((f, w, w), Three())
    with pytest.raises(TypeError, match="returned Tensor"):
        volume_result(f, Three())

    class Declares(Accumulator):
        provides_prior = True

    with pytest.raises(TypeError, match="declares provides_prior|gives a TSDF prior"):
        volume_result((f, w), Declares())

    class FormerSlice(Accumulator):  # a plugin written for the former contract: its prior was a channel slice
        def prior_channels(self, in_channels):
            return slice(in_channels - 2, in_channels)

    with pytest.raises(TypeError, match="former prior_channels"):
        volume_result((f, w), FormerSlice())


def test_the_builtin_accumulators_return_results_and_declare_their_prior():
    assert not MeanAccumulator.provides_prior and not Accumulator.provides_prior
    cue = ACCUMULATORS.build({"name": "ray_cue", "mean": True, "variance": True, "ray_width": 8})
    assert cue.provides_prior
    assert not ACCUMULATORS.build({"name": "ray_cue", "mean": True, "variance": True, "ray": False}).provides_prior
    assert not ACCUMULATORS.build({"name": "ray_placement", "num_bins": 8}).provides_prior
    check_accumulator(cue)  # its result carries the prior it declares


def test_check_accumulator_holds_an_accumulator_to_its_declared_prior():
    class Claims(MeanAccumulator):
        provides_prior = True

    with pytest.raises(ContractError, match="declares provides_prior = True but its result has no prior"):
        check_accumulator(Claims())

    class Hides(MeanAccumulator):  # a prior that it does not declare
        def result(self):
            r = super().result()
            return VolumeResult(r.features, r.weight, torch.zeros(2, *r.features.shape[1:]))

    with pytest.raises(ContractError, match="provides_prior = False but its result has a prior"):
        check_accumulator(Hides())


def test_the_model_hands_the_prior_to_the_heads_and_the_3d_cnn_keeps_the_former_channels(tmp_path):
    """The ray cue's prior reaches ``context["prior"]`` from its result; the decoder still reads the ray channels,
    so the decoder's input is the same volume as before (and a checkpoint's weights fit); the prior equals the
    channels the model used to slice off that volume."""
    model = build_model(["backbone=census", "accumulator=ray_cue"], seed=0).eval()
    assert model.heads["tsdf"].uses_prior  # use_prior: auto, resolved from the accumulator's provides_prior
    batch = tiny_batch(model, tiny_scene(tmp_path))
    seen = {}
    hook = model.decoder.register_forward_pre_hook(lambda m, args: seen.setdefault("volume", args[0]))
    with torch.no_grad():
        _, context = model(batch)
    hook.remove()
    volume = seen["volume"]
    assert volume.shape[1] == model.decoder.in_channels == model.accumulator.out_channels(model.backbone.out_channels)
    assert torch.equal(context["prior"], volume[:, -2:])  # the former prior_channels slice, bit for bit


def test_an_accumulator_returning_a_plain_pair_trains_in_a_model(monkeypatch, tmp_path):
    class PairMean(torch.nn.Module):  # a third-party accumulator of the former contract: no base class, a tuple
        def __init__(self):
            super().__init__()
            self.inner = MeanAccumulator()

        def out_channels(self, in_channels):
            return in_channels

        def reset(self, grid, device=None):
            self.inner.reset(grid, device)

        def add(self, features, intrinsics, cam_to_world):
            self.inner.add(features, intrinsics, cam_to_world)

        def result(self):
            r = self.inner.result()
            return r.features, r.weight

    monkeypatch.setitem(ACCUMULATORS._objects, "pair_mean", PairMean)
    model = build_model(["accumulator=mean", "accumulator.name=pair_mean", "~accumulator.sampling"], seed=0)
    assert not model.accumulator.provides_prior  # the default, set on a class that does not inherit
    batch = tiny_batch(model, tiny_scene(tmp_path))
    result = model.accumulate(batch["images"][0], batch["intrinsics"][0], batch["cam_to_world"][0], batch["grids"][0])
    assert isinstance(result, VolumeResult) and result.prior is None
    outputs, context = model(batch)
    assert context["prior"] is None
    loss = torch.stack([v.float() for v in model.losses(outputs, batch, context).values()]).sum()
    loss.backward()
    assert any(p.grad is not None for p in model.decoder.parameters())
