"""Two DDP processes on CPU (gloo) and one process see the same global batches and give the same losses.

The global batch is 2 samples per optimizer step in both runs: 2 processes x batch 1 under DDP, and one process
accumulating 2 micro-batches of 1 (so batchnorm sees one sample per forward in both, as without synced
batchnorm). With one thread per process the float sums run in the same order, and halving is exact, so the
losses of every step and the first step's averaged gradient agree to float precision (they were bit-identical
when measured); with 2 threads against 1 they differed by rounding, which Adam's sign-like first updates
amplified to 0.03 % and 0.5 % in the losses of steps 2 and 3.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import pytorch_lightning as pl
import torch

from atlas.model.checkpoint import read_checkpoint
from atlas.training.run import run_training

from conftest import compose_train, tiny_overrides

pytestmark = pytest.mark.slow


class RecordSampleLosses(pl.Callback):
    """Appends ``{step, rank, sample_id, loss}`` per training batch to ``<folder>/losses_rank<r>.jsonl``."""

    def __init__(self, folder: str) -> None:
        self.folder = folder

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        loss = float(outputs["loss"]) * trainer.accumulate_grad_batches  # Lightning divides by the accumulation
        row = {"step": trainer.global_step, "rank": trainer.global_rank, "sample_id": list(batch["sample_id"]),
               "loss": loss}
        with open(Path(self.folder) / f"losses_rank{trainer.global_rank}.jsonl", "a") as f:
            f.write(json.dumps(row) + "\n")


class RecordFirstGradient(pl.Callback):
    """Saves the (all-reduced) gradient of the first optimizer step, flattened, to ``<folder>/grad0.pt`` (rank 0)."""

    def __init__(self, folder: str) -> None:
        self.folder = folder

    def on_before_optimizer_step(self, trainer, pl_module, optimizer) -> None:
        if trainer.global_step == 0 and trainer.global_rank == 0:
            grads = [p.grad.detach().flatten() for p in pl_module.parameters() if p.grad is not None]
            torch.save(torch.cat(grads), Path(self.folder) / "grad0.pt")


def _losses(folder: Path) -> dict:
    out = {}
    for p in sorted(folder.glob("losses_rank*.jsonl")):
        for line in p.read_text().splitlines():
            row = json.loads(line)
            (sid,) = row["sample_id"]
            out[sid] = row["loss"]
    return out


def test_two_process_ddp_matches_one_process_with_the_same_global_batch(tiny_scenes, tmp_path, monkeypatch):
    # one thread everywhere: the order of float sums (and so the rounding) then matches between the runs
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    common = ["torch_threads=1", "trainer.max_steps=4", "data.samples_per_epoch=4", "data.batch_size=1", "trainer.precision=32-true",
              "checkpoint_every_n_steps=1000", "++trainer.check_val_every_n_epoch=1000", "seed=5"]
    single_dir, ddp_dir = tmp_path / "single", tmp_path / "ddp"
    single_dir.mkdir()
    ddp_dir.mkdir()
    single = compose_train(tiny_overrides(tiny_scenes, single_dir / "train", *common,
                                          "++trainer.accumulate_grad_batches=2"))
    threads = torch.get_num_threads()
    try:
        ckpt_single = run_training(single, callbacks=[RecordSampleLosses(str(single_dir)),
                                                      RecordFirstGradient(str(single_dir))])
    finally:
        torch.set_num_threads(threads)
    ddp = compose_train(tiny_overrides(tiny_scenes, ddp_dir / "train", *common, "trainer=ddp_cpu",
                                       "trainer.max_steps=4", "trainer.precision=32-true"))
    assert ddp.trainer.devices == 2 and ddp.trainer.strategy == "ddp_spawn"
    ckpt_ddp = run_training(ddp, callbacks=[RecordSampleLosses(str(ddp_dir)), RecordFirstGradient(str(ddp_dir))])

    a, b = _losses(single_dir), _losses(ddp_dir)
    assert sorted(a) == sorted(b) == list(range(8)), (sorted(a), sorted(b))  # 4 steps x 2 samples, same samples
    assert len(list(ddp_dir.glob("losses_rank*.jsonl"))) == 2
    g_single, g_ddp = torch.load(single_dir / "grad0.pt"), torch.load(ddp_dir / "grad0.pt")
    assert g_single.shape == g_ddp.shape and g_single.abs().max() > 0
    torch.testing.assert_close(g_ddp, g_single, rtol=1e-5, atol=1e-7 * float(g_single.abs().max()))
    for sid in a:
        assert b[sid] == pytest.approx(a[sid], rel=1e-5), f"sample {sid}: {a[sid]} vs {b[sid]}"

    sa, sb = read_checkpoint(ckpt_single), read_checkpoint(ckpt_ddp)
    assert sa["global_step"] == sb["global_step"] == 4
