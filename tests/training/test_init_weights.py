"""Fine-tuning (``train.py init_weights=PATH``): a run starts from another checkpoint's weights at step 0, with a
fresh optimiser; weights that do not fit the config's network are refused with the file named."""

from __future__ import annotations

import pytest
import torch

from atlas.model.checkpoint import CheckpointError, load_initial_weights, read_checkpoint
from atlas.model.module import AtlasModel
from atlas.training.run import model_config, run_training

from conftest import compose_train, tiny_overrides


def _params(state):
    return {k: v for k, v in state.items() if "running_" not in k and "num_batches" not in k}


def test_a_run_starts_from_the_weights_at_step_zero(tiny_scenes, tmp_path):
    first = run_training(compose_train(tiny_overrides(tiny_scenes, tmp_path / "a")))
    start = read_checkpoint(first)
    assert start["global_step"] == 2
    # lr 0: Adam moves nothing, so the second run's weights are the first run's exactly (its batch norms' running
    # statistics do move: they are not parameters); a second run from its own initialisation would differ
    # one step: a run resumed from the first one's step 2 instead would end at step 2 (and its optimiser at 2)
    second = run_training(compose_train([o for o in tiny_overrides(tiny_scenes, tmp_path / "b", f"init_weights={first}",
                                                                   "optim.lr=0.0") if o != "trainer.max_steps=2"]
                                        + ["trainer.max_steps=1"]))
    end = read_checkpoint(second)
    assert end["global_step"] == 1  # a fresh schedule: it starts at step 0
    assert end["optimizer_states"][0]["state"][0]["step"].item() == 1  # a fresh optimiser: one step of its own
    a, b = _params(start["state_dict"]), _params(end["state_dict"])
    assert a.keys() == b.keys() and len(a) > 10
    for k in a:
        assert torch.equal(a[k], b[k]), k
    fresh = read_checkpoint(run_training(compose_train(tiny_overrides(tiny_scenes, tmp_path / "c", "optim.lr=0.0",
                                                                      "seed=1"))))
    assert any(not torch.equal(a[k], fresh["state_dict"][k]) for k in a)


def test_weights_of_another_network_are_refused_naming_the_file(tiny_scenes, tmp_path):
    ckpt = run_training(compose_train(tiny_overrides(tiny_scenes, tmp_path / "a")))
    other = AtlasModel(model_config(compose_train(tiny_overrides(tiny_scenes, tmp_path / "b",
                                                                 "decoder.channels=[8,16,32,32]"))))
    with pytest.raises(CheckpointError, match=r"init_weights: checkpoint .*last\.ckpt does not fit.*other shapes"):
        load_initial_weights(other, ckpt)
    no_weights = tmp_path / "empty.ckpt"
    torch.save({"global_step": 3}, no_weights)
    with pytest.raises(CheckpointError, match=r"empty\.ckpt has no state_dict"):
        load_initial_weights(other, no_weights)
    with pytest.raises(FileNotFoundError, match="nothere.ckpt"):
        load_initial_weights(other, tmp_path / "nothere.ckpt")


def test_the_readme_fine_tuning_command_fits_the_shipped_real_model():
    """README: ``python train.py init_weights=weights/real.ckpt heads=[tsdf,semseg] data=scenes ...``."""
    from pathlib import Path

    shipped = Path(__file__).resolve().parents[2] / "weights" / "real.ckpt"
    cfg = compose_train(["init_weights=weights/real.ckpt", "heads=[tsdf,semseg]", "data=scenes",
                         "data.dataset.root=PREPARED_ROOT", "optim.lr=2e-4"])
    model = load_initial_weights(AtlasModel(model_config(cfg)), shipped)
    want = read_checkpoint(shipped)["state_dict"]
    assert all(torch.equal(v, want[k]) for k, v in model.state_dict().items())
    with pytest.raises(CheckpointError, match="not in the model: heads.semseg"):  # without the semantic head
        load_initial_weights(AtlasModel(model_config(compose_train(["data=scenes"]))), shipped)
