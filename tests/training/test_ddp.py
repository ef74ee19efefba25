"""Two-process DDP on CPU (gloo, ddp_spawn): a few training steps of the composed model, in which a NaN loss on
one process skips the step on both (no process is left waiting for the other's gradients)."""

import json
from pathlib import Path

import pytest
import pytorch_lightning as pl
import torch

from atlas.model.module import VOLUME_KEY
from atlas.training.run import run_training

from conftest import compose_train, tiny_overrides

pytestmark = pytest.mark.slow


class PoisonOneRank(pl.Callback):
    """NaN input on rank 1 at step 1 (the images, and the feature volume where the loader computed it); every
    rank writes whether its weights changed during each step."""

    def __init__(self, folder: str) -> None:
        self.folder = folder
        self.before = None

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        if trainer.global_step == 1 and trainer.global_rank == 1:
            # the images, or the volume the loader made of them (it then drops the spent images)
            batch[VOLUME_KEY if VOLUME_KEY in batch else "images"].fill_(float("nan"))
        self.before = {k: v.detach().clone() for k, v in pl_module.named_parameters()}

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        changed = any(not torch.equal(self.before[k], v) for k, v in pl_module.named_parameters())
        with open(Path(self.folder) / f"rank{trainer.global_rank}.jsonl", "a") as f:
            f.write(json.dumps({"step": trainer.global_step, "changed": changed}) + "\n")


def test_two_process_ddp_on_cpu_and_a_nan_on_one_process_skips_the_step_on_all(tiny_scenes, tmp_path):
    cfg = compose_train(tiny_overrides(tiny_scenes, tmp_path / "train", "trainer=ddp_cpu", "trainer.max_steps=3",
                                       "data.samples_per_epoch=6", "trainer.enable_progress_bar=false"))
    assert cfg.trainer.devices == 2 and cfg.trainer.strategy == "ddp_spawn" and not cfg.trainer.sync_batchnorm
    ckpt = run_training(cfg, callbacks=[PoisonOneRank(str(tmp_path))])
    assert torch.load(ckpt, map_location="cpu", weights_only=True)["global_step"] == 3
    for rank in (0, 1):
        rows = [json.loads(line) for line in (tmp_path / f"rank{rank}.jsonl").read_text().splitlines()]
        assert [r["changed"] for r in rows] == [True, False, True], (rank, rows)
