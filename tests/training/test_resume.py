"""Resumption: a run killed with SIGKILL mid-step and resumed from its last checkpoint ends with the same weights
as an uninterrupted run; a failure inside a checkpoint save leaves the previous checkpoint usable."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from atlas.model.checkpoint import AtomicCheckpointIO, read_checkpoint
from atlas.training.run import StreamSampler, resolve_resume

from conftest import tiny_overrides

TESTS_DIR = Path(__file__).resolve().parents[1]  # tests/ (conftest.py)

# A training process: composes the tiny config and, if asked, SIGKILLs itself in the middle of one step
# (after its backward pass, before the optimizer update), so the kill is a real signal, not an exception.
TRAIN_SCRIPT = """
import json, os, signal, sys
sys.path.insert(0, {tests!r})
import pytorch_lightning as pl
from conftest import compose_train
from atlas.training.run import run_training

overrides, kill_at = json.loads(sys.argv[1]), int(sys.argv[2])

class KillMidStep(pl.Callback):
    def on_before_optimizer_step(self, trainer, pl_module, optimizer):
        if trainer.global_step == kill_at:
            os.kill(os.getpid(), signal.SIGKILL)

run_training(compose_train(overrides), callbacks=[KillMidStep()] if kill_at >= 0 else [])
"""


def _train(script: Path, overrides, kill_at: int = -1) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(script), json.dumps(overrides), str(kill_at)], capture_output=True,
                          text=True, timeout=300)


def _start(script: Path, overrides, log: Path, kill_at: int = -1) -> subprocess.Popen:
    """Start a training process whose output goes to ``log`` (a file, so no pipe can fill up and block it)."""
    with open(log, "w") as f:
        return subprocess.Popen([sys.executable, str(script), json.dumps(overrides), str(kill_at)], stdout=f,
                                stderr=subprocess.STDOUT, text=True)


def _state(path: Path):
    ckpt = read_checkpoint(path)
    return ckpt["global_step"], ckpt["state_dict"], ckpt["optimizer_states"][0]["state"]


@pytest.mark.slow
def test_sigkill_mid_step_then_resume_matches_uninterrupted_run(tiny_scenes, tmp_path):
    script = tmp_path / "train_job.py"
    script.write_text(TRAIN_SCRIPT.format(tests=str(TESTS_DIR)))
    # 3 samples per epoch, a checkpoint every 2 steps, killed during step 6 (5 done): the resume point (step 4)
    # is in the middle of an epoch; a loader worker draws the samples
    common = ["trainer.max_steps=8", "data.samples_per_epoch=3", "checkpoint_every_n_steps=2", "data.num_workers=1",
              "++trainer.deterministic=true", "torch_threads=1", "seed=3"]
    full = tiny_overrides(tiny_scenes, tmp_path / "full", *common)
    killed = tiny_overrides(tiny_scenes, tmp_path / "killed", *common, "resume=auto")
    # the uninterrupted run and the run that gets killed are independent: run them side by side
    logs = [tmp_path / "full.log", tmp_path / "killed.log"]
    runs = [_start(script, full, logs[0]), _start(script, killed, logs[1], kill_at=5)]
    for p in runs:
        p.wait(timeout=300)
    assert runs[0].returncode == 0, logs[0].read_text()[-3000:]
    assert runs[1].returncode == -signal.SIGKILL, (runs[1].returncode, logs[1].read_text()[-3000:])
    last = tmp_path / "killed" / "checkpoints" / "last.ckpt"
    assert read_checkpoint(last)["global_step"] == 4
    assert not list(last.parent.glob(".*.tmp*")), "a temporary checkpoint was left behind"

    r = _train(script, killed)  # the same command line again: resume=auto picks up last.ckpt
    assert r.returncode == 0, r.stderr[-3000:]
    assert "resuming from" in r.stdout

    step_a, weights_a, optim_a = _state(tmp_path / "full" / "checkpoints" / "last.ckpt")
    step_b, weights_b, optim_b = _state(last)
    assert step_a == step_b == 8
    assert weights_a.keys() == weights_b.keys()
    for k in weights_a:
        assert torch.equal(weights_a[k], weights_b[k]), f"weight {k} differs after resuming"
    for i in optim_a:
        for k in optim_a[i]:
            assert torch.equal(torch.as_tensor(optim_a[i][k]), torch.as_tensor(optim_b[i][k])), f"optimizer {i}.{k}"


def test_failure_inside_a_checkpoint_save_keeps_the_previous_checkpoint(tmp_path, monkeypatch):
    io = AtomicCheckpointIO()
    path = tmp_path / "checkpoints" / "last.ckpt"
    io.save_checkpoint({"global_step": 1, "state_dict": {"w": torch.ones(1000)}}, str(path))

    real_save = torch.save

    def dies_halfway(obj, f, *args, **kwargs):  # writes part of the file, then the process "dies"
        real_save({"junk": torch.zeros(100_000)}, f)
        raise KeyboardInterrupt("killed during the save")

    monkeypatch.setattr(torch, "save", dies_halfway)
    with pytest.raises(KeyboardInterrupt):
        io.save_checkpoint({"global_step": 2, "state_dict": {"w": torch.zeros(1000)}}, str(path))
    monkeypatch.setattr(torch, "save", real_save)
    ckpt = io.load_checkpoint(str(path))
    assert ckpt["global_step"] == 1 and torch.equal(ckpt["state_dict"]["w"], torch.ones(1000))
    assert [p.name for p in path.parent.iterdir()] == ["last.ckpt"]


def test_resume_auto_and_explicit_paths(tmp_path):
    ckpt_dir = tmp_path / "checkpoints"
    assert resolve_resume(None, ckpt_dir) is None
    assert resolve_resume("auto", ckpt_dir) is None  # nothing yet: a fresh start
    ckpt_dir.mkdir()
    (ckpt_dir / "last.ckpt").write_bytes(b"x")
    assert resolve_resume("auto", ckpt_dir) == str(ckpt_dir / "last.ckpt")
    with pytest.raises(FileNotFoundError, match="nope.ckpt"):
        resolve_resume(str(tmp_path / "nope.ckpt"), ckpt_dir)


class _Progress:
    def __init__(self, global_step: int) -> None:
        self.global_step = global_step


def test_stream_sampler_epochs_are_seeded_permutations():
    s = StreamSampler(5, seed=1)
    first = [i for _, i in s]
    assert sorted(first) == list(range(5)) and [p for p, _ in s] == list(range(5))
    s.progress = _Progress(5)  # the second epoch
    second = [i for _, i in s]
    assert sorted(second) == list(range(5)) and second != first
    assert [i for _, i in StreamSampler(5, seed=1)] == first  # a fixed function of the seed
    assert [i for _, i in StreamSampler(5, seed=2)] != first


def test_stream_sampler_resumes_at_the_global_step():
    s = StreamSampler(7, seed=0)
    whole = [s.index_at(p) for p in range(21)]
    s.progress = _Progress(10)  # resumed at step 10: mid-way through the second epoch
    resumed = list(s)
    assert [p for p, _ in resumed] == list(range(10, 17))
    assert [i for _, i in resumed] == whole[10:17]


def test_stream_sampler_splits_the_global_batch_between_processes():
    n, seed = 12, 4
    single = StreamSampler(n, seed, batch_size=4)
    ref = [p for p, _ in single]
    ranks = [[p for p, _ in StreamSampler(n, seed, batch_size=2, rank=r, world_size=2)] for r in range(2)]
    assert len(ranks[0]) == len(ranks[1]) == 6
    for step in range(3):  # global batch of each step: the same positions, whichever way it is split
        assert sorted(ranks[0][2 * step:2 * step + 2] + ranks[1][2 * step:2 * step + 2]) == ref[4 * step:4 * step + 4]
    # one process accumulating 2 micro-batches of 1 sees, per step, what 2 processes of 1 see
    acc = StreamSampler(n, seed, batch_size=1, accumulate=2, progress=_Progress(3))
    two = [StreamSampler(n, seed, batch_size=1, rank=r, world_size=2, progress=_Progress(3)) for r in range(2)]
    acc_pos = [p for p, _ in acc][:4]
    two_pos = [[p for p, _ in t][:2] for t in two]
    assert acc_pos == [6, 7, 8, 9] and two_pos == [[6, 8], [7, 9]]
    with pytest.raises(ValueError, match="fewer than one global batch"):
        StreamSampler(3, seed, batch_size=2, world_size=2)


def test_hydra_multirun_with_ddp_does_not_rerun_the_sweep_in_every_rank():
    from atlas.training.run import multirun_safe_strategy

    assert multirun_safe_strategy("ddp", multirun=True, env={})[0] == "ddp_spawn"
    assert multirun_safe_strategy("ddp", multirun=True, env={})[1].startswith("atlas: Hydra multirun")
    assert multirun_safe_strategy("ddp", multirun=False, env={}) == ("ddp", None)
    for var in ("LOCAL_RANK", "SLURM_NTASKS"):  # an external launcher started the ranks: nothing is re-run
        assert multirun_safe_strategy("ddp", multirun=True, env={var: "1"}) == ("ddp", None)
    assert multirun_safe_strategy("ddp_spawn", multirun=True, env={}) == ("ddp_spawn", None)
