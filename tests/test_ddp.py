"""Two-process DDP on CPU (gloo, ddp_spawn) runs a few training steps of the composed model."""

import pytest

from atlas.training import run_training

from conftest import compose_train, tiny_overrides

pytestmark = pytest.mark.slow


def test_two_process_ddp_on_cpu(tiny_scenes, tmp_path):
    cfg = compose_train(tiny_overrides(tiny_scenes, tmp_path / "train", "trainer=ddp_cpu", "trainer.max_steps=2",
                                       "++trainer.enable_model_summary=false", "trainer.enable_progress_bar=false"))
    assert cfg.trainer.devices == 2 and cfg.trainer.strategy == "ddp_spawn" and not cfg.trainer.sync_batchnorm
    ckpt = run_training(cfg)
    import torch

    state = torch.load(ckpt, map_location="cpu", weights_only=True)
    assert state["global_step"] == 2
