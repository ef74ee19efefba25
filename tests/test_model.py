"""End-to-end: the composed model trains on tiny synthetic scenes, checkpoints, and reconstructs."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from atlas.io import read_ply, load_npz
from atlas.model import AtlasModel
from atlas.registry import RegistryError
from atlas.training import model_config, run_training

from conftest import compose_train, tiny_overrides

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("heads", ["[tsdf]", "[tsdf,semseg]"])
def test_training_smoke_then_reconstruct(tiny_scenes, tmp_path, heads):
    cfg = compose_train(tiny_overrides(tiny_scenes, tmp_path / "train", f"heads={heads}"))
    ckpt = run_training(cfg)
    assert Path(ckpt).is_file()
    metrics = (tmp_path / "train" / "csv").rglob("metrics.csv")
    assert any("train/loss" in p.read_text() for p in metrics)

    # the checkpoint rebuilds the model without Hydra, weights_only
    model = AtlasModel.load_from_checkpoint(ckpt, map_location="cpu", weights_only=True)
    assert list(model.heads) == (["tsdf", "semseg"] if "semseg" in heads else ["tsdf"])

    from atlas.reconstruction import reconstruct_scene, save_reconstruction

    rec = reconstruct_scene(model, str(tiny_scenes / "synth_0002"), num_frames=10, chunk_frames=4, log=lambda *_: None)
    ply, npz = save_reconstruction(rec, str(tmp_path / "rec"))
    arrays = load_npz(npz)
    assert arrays["tsdf"].shape == tuple(arrays["dims"])
    assert np.isclose(float(arrays["voxel_size"]), 0.16)
    assert ("labels" in arrays) == ("semseg" in heads)
    mesh = read_ply(ply)
    if "semseg" in heads and len(mesh["vertices"]):
        assert "label" in mesh and "colors" in mesh


def test_unknown_part_name_is_a_clear_error(tiny_scenes, tmp_path):
    cfg = compose_train(tiny_overrides(tiny_scenes, tmp_path))
    d = model_config(cfg)
    d["backbone"]["name"] = "resnet51_fpn"
    with pytest.raises(RegistryError, match="resnet50_fpn"):
        AtlasModel(d)


def test_model_rebuilds_from_checkpoint_hparams_and_names_missing_plugin(tiny_scenes, tmp_path):
    cfg = compose_train(tiny_overrides(tiny_scenes, tmp_path, "heads=[tsdf,semseg]"))
    model = AtlasModel(model_config(cfg))
    path = tmp_path / "m.ckpt"
    torch.save({"state_dict": model.state_dict(), "hyper_parameters": dict(model.hparams),
                "pytorch-lightning_version": "2.6.0"}, path)
    again = AtlasModel.load_from_checkpoint(str(path), weights_only=True)
    for (k, a), (_, b) in zip(model.state_dict().items(), again.state_dict().items()):
        assert torch.equal(a, b), k
    hp = dict(model.hparams)
    hp["cfg"] = dict(hp["cfg"], heads={"tsdf": {}, "colour_plugin": {}})
    torch.save({"state_dict": model.state_dict(), "hyper_parameters": hp, "pytorch-lightning_version": "2.6.0"}, path)
    with pytest.raises(RegistryError, match="colour_plugin"):
        AtlasModel.load_from_checkpoint(str(path), weights_only=True)


def test_grid_too_large_is_refused_before_allocating(tiny_scenes, tmp_path):
    from atlas.reconstruction import GridTooLargeError, reconstruct_scene

    cfg = compose_train(tiny_overrides(tiny_scenes, tmp_path))
    model = AtlasModel(model_config(cfg))
    with pytest.raises(GridTooLargeError, match="GiB"):
        reconstruct_scene(model, str(tiny_scenes / "synth_0002"), max_memory_bytes=1000, log=lambda *_: None)
