"""Numerics: a NaN / inf loss skips the step (weights and batchnorm statistics untouched) with a warning, N in a
row stop the run with a clear message; bf16-mixed training on the CPU stays within tolerance of fp32."""

from __future__ import annotations

import pytest
import pytorch_lightning as pl
import torch

from atlas.model.module import VOLUME_KEY
from atlas.training.run import run_training

from conftest import compose_train, tiny_overrides

pytestmark = pytest.mark.slow


class PoisonImages(pl.Callback):
    """Fills the model's input in the training batches at ``steps`` with ``value`` (the images, and the feature
    volume where the loader computed it); records what those steps changed."""

    def __init__(self, steps, value: float = float("nan")) -> None:
        self.steps = set(steps)
        self.value = value
        self.before = None
        self.unchanged = []

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        if trainer.global_step in self.steps or -1 in self.steps:
            # the images, or the volume the loader made of them (it then drops the spent images)
            batch[VOLUME_KEY if VOLUME_KEY in batch else "images"].fill_(self.value)
            self.before = {k: v.detach().clone() for k, v in pl_module.state_dict().items()}

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        if self.before is not None:
            after = pl_module.state_dict()
            self.unchanged.append([k for k in self.before if not torch.equal(self.before[k], after[k])])
            self.before = None


class RecordLosses(pl.Callback):
    def __init__(self) -> None:
        self.losses = []

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        loss = (outputs or {}).get("loss")  # nothing when the step was skipped
        self.losses.append(None if loss is None else float(loss))


def _restore_threads(fn):
    threads = torch.get_num_threads()
    try:
        return fn()
    finally:
        torch.set_num_threads(threads)


@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_non_finite_loss_skips_the_step_and_training_goes_on(tiny_scenes, tmp_path, value):
    cfg = compose_train(tiny_overrides(tiny_scenes, tmp_path / "train", "trainer.max_steps=4",
                                       "trainer.precision=32-true", "max_nonfinite_steps=3"))
    poison, record = PoisonImages([1, 2], value), RecordLosses()
    with pytest.warns(RuntimeWarning, match=r"non-finite training loss .* step is skipped \(1 in a row"):
        ckpt = _restore_threads(lambda: run_training(cfg, callbacks=[poison, record]))
    assert poison.unchanged == [[], []], "a skipped step changed weights or batchnorm statistics"
    assert record.losses[1] is None and record.losses[2] is None
    finite = [x for x in record.losses if x is not None]
    assert len(finite) >= 2 and all(torch.isfinite(torch.tensor(finite)))
    state = torch.load(ckpt, map_location="cpu", weights_only=True)["state_dict"]
    assert all(torch.isfinite(v).all() for v in state.values() if v.is_floating_point())


def test_non_finite_loss_n_times_in_a_row_stops_the_run(tiny_scenes, tmp_path):
    cfg = compose_train(tiny_overrides(tiny_scenes, tmp_path / "train", "trainer.max_steps=10",
                                       "trainer.precision=32-true", "max_nonfinite_steps=3"))
    with pytest.warns(RuntimeWarning, match="non-finite"), \
            pytest.raises(FloatingPointError, match=r"NaN or inf for 3 steps in a row \(max_nonfinite_steps=3"):
        _restore_threads(lambda: run_training(cfg, callbacks=[PoisonImages([-1])]))


def test_bf16_mixed_training_stays_close_to_fp32(tiny_scenes, tmp_path):
    runs = {}
    for precision in ("32-true", "bf16-mixed"):
        cfg = compose_train(tiny_overrides(tiny_scenes, tmp_path / precision, "trainer.max_steps=3",
                                           f"trainer.precision={precision}", "seed=11"))
        record = RecordLosses()
        ckpt = _restore_threads(lambda cfg=cfg, record=record: run_training(cfg, callbacks=[record]))
        runs[precision] = record.losses
        assert torch.load(ckpt, map_location="cpu", weights_only=True)["global_step"] == 3
    l32, l16 = runs["32-true"], runs["bf16-mixed"]
    assert len(l32) == len(l16) == 3
    # the same samples and the same initial weights: the first loss differs only by bf16 rounding
    assert l16[0] == pytest.approx(l32[0], rel=1e-2)
    for a, b in zip(l32, l16, strict=True):
        assert b == pytest.approx(a, rel=5e-2)  # measured: 0.4 %, 1.1 %, 2.0 % (steps 1-3)
