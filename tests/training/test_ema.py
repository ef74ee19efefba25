"""The weight average (atlas/training/ema.py): its update against the formula, what a checkpoint holds, resume."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from atlas.model.checkpoint import read_checkpoint
from atlas.training.ema import WeightAverage

from conftest import compose_train, tiny_overrides


def _net() -> nn.Module:
    torch.manual_seed(0)
    return nn.Sequential(nn.Conv3d(2, 3, 1), nn.BatchNorm3d(3))


def test_the_average_follows_the_warmed_up_formula_step_by_step():
    net = _net()
    ema = WeightAverage(decay=0.9)
    ref = {k: v.detach().clone().double() for k, v in net.state_dict().items()}
    ema.update(net)  # n = 0: d = min(0.9, 1/10) = 0.1
    for n in range(1, 40):
        with torch.no_grad():
            for p in net.parameters():
                p.add_(torch.randn_like(p))
            net[1].running_mean.add_(1.0)
            net[1].num_batches_tracked.add_(1)
        ema.update(net)
        d = min(0.9, (1.0 + n) / (10.0 + n))
        for k, v in net.state_dict().items():
            if v.is_floating_point():
                ref[k] = d * ref[k] + (1 - d) * v.double()
    # the first update (d = 0.1 toward the start itself) leaves the start: ref began there too
    for k, v in ema.average.items():
        if v.is_floating_point():
            torch.testing.assert_close(v.double(), ref[k], rtol=1e-5, atol=1e-5)
        else:
            assert torch.equal(v, net.state_dict()[k])  # counters follow the live model
    assert ema.updates == 40


def test_a_decay_outside_the_open_unit_interval_is_refused():
    for bad in (0.0, 1.0, 1.5, -0.1):
        with pytest.raises(ValueError, match="decay"):
            WeightAverage(decay=bad)


def test_swapping_the_average_in_and_back_restores_the_live_weights_exactly():
    net = _net()
    ema = WeightAverage(decay=0.5)
    ema.update(net)
    with torch.no_grad():
        for p in net.parameters():
            p.mul_(3.0)
    ema.update(net)
    live = {k: v.clone() for k, v in net.state_dict().items()}
    ema._swap_in_average(net)
    assert all(torch.equal(net.state_dict()[k], ema.average[k]) for k in live)
    assert not torch.equal(net.state_dict()["0.weight"], live["0.weight"])
    ema._put_back_live(net)
    assert all(torch.equal(net.state_dict()[k], live[k]) for k in live)


def test_a_training_checkpoint_holds_the_average_and_resume_trains_on_from_the_live_weights(tiny_scenes, tmp_path):
    from atlas.training.run import run_training

    out = tmp_path / "run"
    extra = ("torch_threads=1", "callbacks=[checkpoint,nonfinite,ema]", "callbacks.ema.decay=0.5",
             "trainer.max_steps=3")
    last = run_training(compose_train(tiny_overrides(tiny_scenes, out, *extra)))
    ckpt = read_checkpoint(last)
    (state,) = [v for k, v in ckpt["callbacks"].items() if "WeightAverage" in k]
    live, avg = state["live"], ckpt["state_dict"]
    assert state["updates"] == 3 and set(live) == set(avg)
    moved = [k for k in avg if avg[k].is_floating_point() and not torch.equal(avg[k], live[k])]
    assert any(k.endswith("weight") for k in moved)  # the average is not the live model

    # resume for one more step: the live weights continue (not the average), the average goes on updating
    out2 = tmp_path / "run2"
    extra2 = ("torch_threads=1", "callbacks=[checkpoint,nonfinite,ema]", "callbacks.ema.decay=0.5",
              "trainer.max_steps=4", f"resume={last}")
    last2 = run_training(compose_train(tiny_overrides(tiny_scenes, out2, *extra2)))
    ckpt2 = read_checkpoint(last2)
    (state2,) = [v for k, v in ckpt2["callbacks"].items() if "WeightAverage" in k]
    assert ckpt2["global_step"] == 4 and state2["updates"] == 4
    # one average step with d = min(0.5, 4/13) from the old average toward the new live weights
    d = min(0.5, 4.0 / 13.0)
    k = next(k for k in moved if k.endswith("weight"))
    torch.testing.assert_close(ckpt2["state_dict"][k], d * avg[k] + (1 - d) * state2["live"][k], rtol=1e-5, atol=1e-6)
