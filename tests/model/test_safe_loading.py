"""Safe loading: checkpoints never unpickle code, name a missing plugin clearly, and dataset paths stay in the root."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

from atlas.model.checkpoint import AtomicCheckpointIO, CheckpointError, check_model_config, load_model, read_checkpoint
from atlas.runtime.io import DataError, resolve_inside
from atlas.model.module import AtlasModel
from atlas.runtime.registry import RegistryError
from atlas.training.run import model_config

from conftest import compose_train, tiny_overrides


class _RunsCode:
    """Unpickling this calls ``os.system``-like code: it creates a marker file."""

    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (Path(self.marker),))


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    cfg = compose_train(tiny_overrides(Path("/nonexistent"), tmp_path_factory.mktemp("cfg")))
    torch.manual_seed(0)
    return AtlasModel(model_config(cfg))


def _save(model, path: Path, **extra) -> Path:
    torch.save({"state_dict": model.state_dict(), "hyper_parameters": dict(model.hparams),
                "pytorch-lightning_version": "2.6.0", **extra}, path)
    return path


def test_checkpoint_with_code_is_refused_and_the_code_never_runs(tiny_model, tmp_path):
    marker = tmp_path / "pwned"
    path = _save(tiny_model, tmp_path / "evil.ckpt", payload=_RunsCode(str(marker)))
    for load in (read_checkpoint, lambda p: load_model(p), lambda p: AtomicCheckpointIO().load_checkpoint(p)):
        with pytest.raises(CheckpointError, match=r"evil\.ckpt.*(weights_only|Python objects)"):
            load(path)
    assert not marker.exists(), "loading a checkpoint ran code"


def test_truncated_and_missing_checkpoints_are_clear_errors(tiny_model, tmp_path):
    path = _save(tiny_model, tmp_path / "good.ckpt")
    data = path.read_bytes()
    (tmp_path / "cut.ckpt").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match=r"cut\.ckpt"):
        read_checkpoint(tmp_path / "cut.ckpt")
    (tmp_path / "text.ckpt").write_text("not a checkpoint\n")
    with pytest.raises(CheckpointError, match=r"text\.ckpt"):
        read_checkpoint(tmp_path / "text.ckpt")
    with pytest.raises(FileNotFoundError, match=r"nope\.ckpt"):
        load_model(tmp_path / "nope.ckpt")
    torch.save({"state_dict": {}}, tmp_path / "nocfg.ckpt")
    with pytest.raises(CheckpointError, match=r"nocfg\.ckpt.*no model config"):
        load_model(tmp_path / "nocfg.ckpt")


def test_load_model_round_trip_is_exact(tiny_model, tmp_path):
    again = load_model(_save(tiny_model, tmp_path / "m.ckpt"))
    assert not again.training
    ref = tiny_model.state_dict()
    for k, v in again.state_dict().items():
        assert torch.equal(v, ref[k]), k


def test_missing_plugin_is_named_before_anything_is_built(tiny_model, tmp_path):
    hp = dict(tiny_model.hparams)
    hp["cfg"] = dict(hp["cfg"], heads={"tsdf": {}, "not_installed_head": {"name": "not_installed_head"}},
                     backbone=dict(hp["cfg"]["backbone"], name="vit_fpn"))
    path = tmp_path / "plugin.ckpt"
    torch.save({"state_dict": tiny_model.state_dict(), "hyper_parameters": hp}, path)
    with pytest.raises(RegistryError) as err:
        load_model(path)
    msg = str(err.value)
    assert "plugin.ckpt" in msg and "Install the plugin" in msg
    assert "head 'not_installed_head'" in msg and "atlas.heads" in msg and "tsdf" in msg  # the known heads are listed
    assert "backbone 'vit_fpn'" in msg and "atlas.backbones" in msg and "light_fpn" in msg
    with pytest.raises(CheckpointError, match="no 'decoder' entry"):
        check_model_config({k: v for k, v in hp["cfg"].items() if k != "decoder"}, "cfg.yaml")


def test_dataset_paths_cannot_escape_the_root(tmp_path):
    root = tmp_path / "data"
    (root / "scene_a").mkdir(parents=True)
    assert resolve_inside(root, "scene_a", "split.txt") == (root / "scene_a").resolve()
    assert resolve_inside(root, "scene_a/../scene_a/color", "split.txt") == (root / "scene_a" / "color").resolve()
    for bad in ("../outside", "scene_a/../../outside", "/etc/passwd", "", "a\x00b"):
        with pytest.raises(DataError, match="split.txt"):
            resolve_inside(root, bad, "split.txt")
    (tmp_path / "outside").mkdir()
    os.symlink(tmp_path / "outside", root / "link")
    with pytest.raises(DataError, match=r"split.txt: path 'link' leaves the dataset root"):
        resolve_inside(root, "link", "split.txt")


def test_scene_list_entries_cannot_escape_the_dataset_root(tmp_path):
    from atlas.data.scenes import SceneDataset

    (tmp_path / "data").mkdir()
    with pytest.raises(DataError, match=r"scene list of .*data: path '\.\./secrets' leaves the dataset root"):
        SceneDataset(str(tmp_path / "data"), scenes=["../secrets"])
