"""The non-finite step policy of the training run (:class:`atlas.training.nonfinite.NonFiniteSteps`), on its own;
end to end through ``run_training`` in ``tests/geometry/test_numerics.py`` and (DDP) ``tests/training/test_ddp.py``."""

from __future__ import annotations

import pytest
import pytorch_lightning as pl
import torch

from atlas.training.nonfinite import NonFiniteSteps
from atlas.training.run import build_callbacks

from conftest import compose_train


class Tiny(pl.LightningModule):
    def __init__(self) -> None:
        super().__init__()
        self.bn = torch.nn.BatchNorm1d(3)

    def training_step(self, batch, batch_idx):  # as AtlasModel's: the filter decides what is returned
        loss = self.bn(batch["x"]).square().mean() * batch["scale"]
        return loss if self.training_step_filter is None else self.training_step_filter(self, loss, batch)

    training_step_filter = None


def _step(policy: NonFiniteSteps, model: Tiny, scale: float):
    policy.on_train_batch_start(None, model, None, 0)
    return model.training_step({"x": torch.randn(4, 3), "scale": torch.tensor(scale), "scene": ["s1"]}, 0)


def test_a_non_finite_loss_is_skipped_with_the_batchnorm_statistics_put_back():
    model, policy = Tiny().train(), NonFiniteSteps(max_in_a_row=3)
    policy.setup(None, model, "fit")
    assert model.training_step_filter == policy.filter
    assert torch.isfinite(_step(policy, model, 1.0))
    before = {k: v.clone() for k, v in model.state_dict().items()}
    with pytest.warns(RuntimeWarning, match=r"non-finite training loss \(nan\) .* \(scenes: s1\); the step is skipped "
                                            r"\(1 in a row, the run stops at 3\)"):
        assert _step(policy, model, float("nan")) is None  # one process: Lightning skips backward and the update
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())
    assert torch.isfinite(_step(policy, model, 1.0)) and policy.in_a_row == 0  # a finite step resets the count
    policy.teardown(None, model, "fit")
    assert model.training_step_filter is None


def test_max_in_a_row_non_finite_losses_stop_the_run():
    model, policy = Tiny().train(), NonFiniteSteps(max_in_a_row=2)
    policy.setup(None, model, "fit")
    with pytest.warns(RuntimeWarning, match="non-finite"):
        assert _step(policy, model, float("inf")) is None
    with pytest.raises(FloatingPointError, match=r"NaN or inf for 2 steps in a row \(max_nonfinite_steps=2"):
        _step(policy, model, float("nan"))
    with pytest.raises(ValueError, match=">= 1"):
        NonFiniteSteps(max_in_a_row=0)


def test_dropped_gradients_leave_the_parameters_without_one():
    model, policy = Tiny(), NonFiniteSteps()
    for p in model.parameters():
        p.grad = torch.ones_like(p)
    policy.on_before_optimizer_step(None, model, None)  # nothing to drop
    assert all(p.grad is not None for p in model.parameters())
    policy._drop_gradients = True  # set by a skipped DDP step (the zero loss reached every parameter)
    policy.on_before_optimizer_step(None, model, None)
    assert all(p.grad is None for p in model.parameters()) and not policy._drop_gradients


def test_the_training_installs_it_from_the_callbacks_group(tmp_path):
    cfg = compose_train(["max_nonfinite_steps=4", "checkpoint_every_n_steps=7", f"out_dir={tmp_path}"])
    made = {type(c).__name__: c for c in build_callbacks(cfg)}
    assert set(made) == {"ModelCheckpoint", "NonFiniteSteps"}
    assert made["NonFiniteSteps"].max_in_a_row == 4
    ckpt = made["ModelCheckpoint"]
    assert ckpt._every_n_train_steps == 7 and ckpt.save_last and ckpt.save_top_k == 0
    assert ckpt.dirpath == str(tmp_path / "checkpoints")
