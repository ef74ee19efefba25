"""The model's own config (:class:`atlas.model.config.ModelConfig`): what it holds, how a training config and an
older checkpoint's whole training config become one, and the optimiser it instantiates."""

from __future__ import annotations

import pytest
import torch

from atlas.model.config import MODEL_KEYS, ModelConfig, upgrade_optim_config
from atlas.model.module import AtlasModel
from atlas.training.run import model_config

from conftest import compose_train

TINY = ["voxel_size_m=0.16", "grid_dims=[16,16,8]", "num_frames=6", "image_size=[64,48]",
        "decoder.channels=[8,16,32,64]", "out_dir=unused"]


def test_the_model_config_is_the_models_part_of_the_training_config():
    cfg = compose_train(TINY)
    plain = model_config(cfg)
    assert set(plain) == set(MODEL_KEYS)  # no trainer, data, logger, callbacks, max_nonfinite_steps, ...
    typed = ModelConfig.from_mapping(cfg)
    assert typed.to_dict() == plain and ModelConfig.from_mapping(plain) == typed
    assert typed.voxel_size_m == 0.16 and typed.grid_dims == (16, 16, 8) and typed.image_size == (64, 48)
    assert typed.num_frames == 6 and typed.optim["_target_"] == "torch.optim.Adam"
    model = AtlasModel(typed)
    assert model.config == typed and model.cfg == plain and dict(model.hparams)["cfg"] == plain
    with pytest.raises(KeyError, match=r"lacks \['voxel_size_m'\]"):
        ModelConfig.from_mapping({k: v for k, v in plain.items() if k != "voxel_size_m"})


def _old_style(plain: dict) -> dict:
    """A checkpoint config of an atlas before the model had its own: the whole training config, ``optim.name``."""
    return dict(plain, seed=0, max_nonfinite_steps=10, trainer={"precision": "32-true", "max_steps": 2},
                data={"batch_size": 1}, logger={"csv": {}}, torch_threads="auto",
                optim={"name": "adam", "lr": 1e-3, "weight_decay": 0.0, "scheduler": None, "fused": True})


def test_a_checkpoint_of_the_whole_training_config_loads_unchanged(tmp_path):
    plain = model_config(compose_train(TINY))
    torch.manual_seed(0)
    model = AtlasModel(plain)
    path = tmp_path / "old.ckpt"
    torch.save({"state_dict": model.state_dict(), "hyper_parameters": {"cfg": _old_style(plain)},
                "pytorch-lightning_version": "2.6.0"}, path)
    from atlas.model.checkpoint import load_model

    for again in (AtlasModel.load_from_checkpoint(str(path), weights_only=True), load_model(path)):
        assert set(again.cfg) == set(MODEL_KEYS)
        assert again.config.optim == dict(plain["optim"], fused=True)  # the same Adam, as a Hydra target
        for (k, a), (_, b) in zip(model.state_dict().items(), again.state_dict().items()):
            assert torch.equal(a, b), k


def test_an_older_whole_config_builds_the_models_part(older_checkpoint):
    from atlas.model.checkpoint import load_model, read_checkpoint

    stored = read_checkpoint(older_checkpoint)["hyper_parameters"]["cfg"]
    assert "trainer" in stored and "max_nonfinite_steps" in stored  # the whole training config of its time
    model = load_model(older_checkpoint)
    assert set(model.cfg) == set(MODEL_KEYS) and model.config.image_size == tuple(stored["image_size"])
    assert model.config.optim["_target_"] == "torch.optim.Adam" and model.config.optim["lr"] == stored["optim"]["lr"]


def test_older_optimiser_configs_become_the_same_hydra_targets():
    assert upgrade_optim_config(None) == {"_target_": "torch.optim.Adam", "_partial_": True, "lr": 5e-4,
                                          "weight_decay": 0.0, "fused": False, "scheduler": None}
    new = upgrade_optim_config({"name": "adamw", "lr": 1e-3, "weight_decay": 0.1,
                                "scheduler": {"name": "cosine", "total_steps": 30}})
    assert new["_target_"] == "torch.optim.AdamW" and new["weight_decay"] == 0.1
    assert new["scheduler"] == {"_target_": "atlas.model.optim.cosine_decay", "_partial_": True, "total_steps": 30,
                                "min_ratio": 0.05}
    step = upgrade_optim_config({"scheduler": {"name": "step", "step_size": 7}})["scheduler"]
    assert step == {"_target_": "torch.optim.lr_scheduler.StepLR", "_partial_": True, "step_size": 7, "gamma": 0.1}
    with pytest.raises(ValueError, match="unknown optimizer 'sgd'"):
        upgrade_optim_config({"name": "sgd"})
    with pytest.raises(ValueError, match="unknown scheduler 'warm'"):
        upgrade_optim_config({"scheduler": {"name": "warm"}})
    current = upgrade_optim_config({"_target_": "torch.optim.Adam", "lr": 1e-3, "scheduler": None})
    assert current == {"_target_": "torch.optim.Adam", "lr": 1e-3, "scheduler": None}


def test_the_optimiser_is_instantiated_from_the_config_groups():
    cfg = compose_train(TINY + ["optim.lr=3e-4"])
    opt = AtlasModel(model_config(cfg)).configure_optimizers()
    assert type(opt) is torch.optim.Adam and opt.defaults["lr"] == 3e-4 and opt.defaults["fused"] is True
    opt = AtlasModel(model_config(compose_train(TINY + ["optim=adamw"]))).configure_optimizers()
    assert type(opt) is torch.optim.AdamW and opt.defaults["weight_decay"] == 0.0
    long = compose_train(TINY + ["experiment=synthetic_long", "trainer.max_steps=40"])
    out = AtlasModel(model_config(long)).configure_optimizers()
    sched = out["lr_scheduler"]["scheduler"]
    assert out["lr_scheduler"]["interval"] == "step" and isinstance(sched, torch.optim.lr_scheduler.CosineAnnealingLR)
    assert sched.T_max == 40 and sched.eta_min == long.optim.lr * 0.05  # the former cosine schedule, to the bit


def test_the_optimiser_of_an_older_config_equals_the_former_one():
    """An old ``{name: adam, ...}`` config builds what the former ``configure_optimizers`` built by hand."""
    plain = model_config(compose_train(TINY))
    torch.manual_seed(0)
    model = AtlasModel(_old_style(plain))
    opt = model.configure_optimizers()
    ref = torch.optim.Adam(model.parameters(), lr=1e-3, weight_decay=0.0, fused=True)
    assert type(opt) is type(ref) and opt.defaults == ref.defaults
    assert [p for g in opt.param_groups for p in g["params"]] == [p for g in ref.param_groups for p in g["params"]]


def test_an_optimiser_config_without_a_target_is_a_clear_error():
    from atlas.model.optim import build_optimizers

    with pytest.raises(TypeError, match="no _target_"):
        build_optimizers({"lr": 1e-3}, [torch.nn.Parameter(torch.zeros(1))])
    with pytest.raises(TypeError, match="not a torch optimizer"):
        build_optimizers({"_target_": "builtins.list"}, [torch.nn.Parameter(torch.zeros(1))])
