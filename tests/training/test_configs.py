"""Every registered part builds from its YAML; the named recipes compose."""

from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from atlas.accumulators import ACCUMULATORS
from atlas.backbones import BACKBONES
from atlas.decoders import DECODERS
from atlas.heads import HEADS

from conftest import CONF_DIR, compose_train

CONF = Path(CONF_DIR)


@pytest.mark.parametrize("path", sorted((CONF / "backbone").glob("*.yaml")), ids=lambda p: p.stem)
def test_backbone_yaml_builds_and_runs(path):
    cfg = OmegaConf.to_container(OmegaConf.load(path))
    assert cfg["name"] == path.stem and path.stem in BACKBONES.names()
    net = BACKBONES.build(cfg).eval()
    with torch.no_grad():
        out = net(torch.rand(1, 3, 64, 96))
    assert out.shape == (1, net.out_channels, 64 // net.stride, 96 // net.stride)


@pytest.mark.parametrize("path", sorted((CONF / "accumulator").glob("*.yaml")), ids=lambda p: p.stem)
def test_accumulator_yaml_builds(path):
    cfg = OmegaConf.to_container(OmegaConf.load(path))
    acc = ACCUMULATORS.build(cfg)
    acc.bind_backbone(True)  # as the model does, for a backbone with weights: its features reach the volume
    assert acc.out_channels(32) >= 32


@pytest.mark.parametrize("path", sorted((CONF / "decoder").glob("*.yaml")), ids=lambda p: p.stem)
def test_decoder_yaml_builds(path):
    cfg = OmegaConf.to_container(OmegaConf.load(path))
    dec = DECODERS.build(cfg, in_channels=32)
    assert len(dec.out_channels) == len(dec.scales)


@pytest.mark.parametrize("path", sorted((CONF / "heads").glob("*.yaml")), ids=lambda p: p.stem)
def test_head_yaml_builds_under_its_own_key(path):
    cfg = compose_train([f"heads=[{path.stem}]"])
    head_cfg = OmegaConf.to_container(cfg.heads)[path.stem]
    head = HEADS.build(dict(head_cfg, name=path.stem), in_channels=[64, 32, 16], scales=[4, 2, 1])
    assert isinstance(head, torch.nn.Module)


def test_recipes_compose():
    cpu = compose_train([])
    assert cpu.trainer.precision == "auto" and cpu.voxel_size_m == 0.08 and cpu.backbone.name == "ncc"
    assert cpu.accumulator.name == "ray_cue" and cpu.accumulator.ray and cpu.data.dataset.frame_selection == "random"
    assert cpu.accumulator.mean == cpu.accumulator.variance == "auto"  # ncc has no weights: the ray cue only
    long = compose_train(["experiment=synthetic_long"])
    assert long.backbone.name == "ncc" and set(long.heads) == {"tsdf", "semseg"}
    assert long.data.dataset.frame_selection == "random"
    assert long.optim.scheduler._target_ == "atlas.model.optim.cosine_decay"
    assert long.optim.scheduler.total_steps == long.trainer.max_steps
    paper = compose_train(["experiment=paper"])
    assert paper.backbone.name == "resnet50_fpn" and paper.voxel_size_m == 0.04
    assert paper.accumulator.name == "mean" and paper.data.dataset.frame_selection == "random"  # the paper's
    assert list(paper.grid_dims) == [160, 160, 64] and paper.num_frames == 50 and paper.optim.lr == 5e-4
    assert paper.trainer.precision == "16-mixed" and paper.trainer.sync_batchnorm and paper.trainer.strategy == "ddp"
    user = compose_train(["backbone=resnet50_fpn", "heads=[tsdf,semseg]"])
    assert user.backbone.name == "resnet50_fpn" and set(user.heads) == {"tsdf", "semseg"}
    for name in ("cpu", "gpu", "ddp", "ddp_cpu"):
        t = compose_train([f"trainer={name}"]).trainer
        # synced batchnorm only where it can run (SyncBatchNorm refuses CPU modules)
        assert not (t.accelerator == "cpu" and t.get("sync_batchnorm", False))


def test_loggers_build_offline(tmp_path, monkeypatch):
    from atlas.training.run import build_loggers

    monkeypatch.delenv("WANDB_API_KEY", raising=False)
    cfg = compose_train(["logger=[csv,wandb]", f"out_dir={tmp_path}"])
    loggers = build_loggers(cfg)
    kinds = sorted(type(lg).__name__ for lg in loggers)
    assert kinds == ["CSVLogger", "WandbLogger"]
    wandb_logger = next(lg for lg in loggers if type(lg).__name__ == "WandbLogger")
    assert wandb_logger._offline is True


@pytest.mark.parametrize("group", ["logger", "callbacks", "optim"])
def test_every_logger_callback_and_optimiser_names_its_target(group):
    """Hydra instantiates them (no string switches in the code); each YAML of the group names a ``_target_``."""
    from hydra.utils import get_object

    paths = sorted((CONF / group).glob("*.yaml"))
    assert paths
    for path in paths:
        entry = OmegaConf.to_container(OmegaConf.load(path))
        assert get_object(entry["_target_"]), path  # importable
        if group == "optim":
            assert entry["_partial_"] is True and "scheduler" in entry and "lr" in entry, path


def test_the_keys_the_training_reads_are_declared():
    cfg = compose_train([])
    for key in ("threads_interval_s", "torch_threads", "malloc_keep", "resume", "init_weights", "checkpoint_every_n_steps",
                "keep_checkpoints", "max_nonfinite_steps", "seed", "omp_wait_policy"):
        assert key in cfg, key
    assert cfg.threads_interval_s == 10.0 and set(cfg.callbacks) == {"checkpoint", "nonfinite"}
    assert set(cfg.logger) == {"csv"} and set(compose_train(["logger=wandb"]).logger) == {"wandb"}
    assert not compose_train(["logger=[]"]).get("logger")  # no logger: run_training then adds no LR monitor
