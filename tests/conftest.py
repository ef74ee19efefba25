"""Shared fixtures: a few tiny synthetic scenes, made once per test session."""

from pathlib import Path

import pytest
import torch

torch.set_num_threads(min(2, torch.get_num_threads()))

CONF_DIR = str(Path(__file__).resolve().parent.parent / "conf")

#: tiny rooms: 96x72 images, 24 frames, ground truth at 16 / 32 / 64 cm
TINY_GENERATOR = {"width": 96, "height": 72, "num_frames": 24}
TINY_VOXEL = 0.16
TINY_GT_SIZES = [0.16, 0.32, 0.64]


@pytest.fixture(scope="session")
def tiny_scenes(tmp_path_factory) -> Path:
    """Folder with ``synth_0000 .. synth_0002`` (the last one is held out by num_scenes=3, val_scenes=1)."""
    from atlas.data.synthetic import generate_scenes

    root = tmp_path_factory.mktemp("data") / "synthetic"
    generate_scenes(root, 3, seed=7, gt_voxel_sizes_m=TINY_GT_SIZES, **TINY_GENERATOR)
    return root


def tiny_overrides(root: Path, out_dir: Path, *extra: str):
    """Hydra overrides for a seconds-long training run on the tiny scenes."""
    return [
        f"paths.data_dir={root.parent}",
        f"out_dir={out_dir}",
        "data.dataset.num_scenes=3",
        "data.dataset.val_scenes=1",
        "data.dataset.seed=7",
        f"++data.dataset.generator={{width: {TINY_GENERATOR['width']}, height: {TINY_GENERATOR['height']}, num_frames: {TINY_GENERATOR['num_frames']}}}",
        "data.num_workers=0",
        "data.samples_per_epoch=2",
        f"voxel_size_m={TINY_VOXEL}",
        "grid_dims=[16,16,8]",
        "num_frames=6",
        "image_size=[64,48]",
        "decoder.channels=[8,16,32,64]",
        "trainer.max_steps=2",
        "trainer.log_every_n_steps=1",
        "trainer.enable_progress_bar=false",
        "++trainer.enable_model_summary=false",
        "logger=[csv]",
        *extra,
    ]


def compose_train(overrides):
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        return compose("train", overrides=list(overrides))


OLDER_CONFIG = Path(__file__).resolve().parent / "model" / "data" / "older_whole_config.json"


@pytest.fixture(scope="session")
def older_checkpoint(tmp_path_factory) -> Path:
    """A checkpoint as an older atlas wrote it: the whole training config that the shipped model of commit
    ``2d3caee`` stored (``model/data/older_whole_config.json``, the accumulator as options of ``mean``), with the
    weights of a model built from it."""
    import json

    from atlas.model.module import AtlasModel

    cfg = json.loads(OLDER_CONFIG.read_text())
    torch.manual_seed(0)
    model = AtlasModel(cfg)
    path = tmp_path_factory.mktemp("older") / "older.ckpt"
    torch.save({"state_dict": model.state_dict(), "hyper_parameters": {"cfg": cfg}, "global_step": 2400}, str(path))
    return path
