"""The worked plugin package under examples/ (installed by `make setup`): discovery, contract, CLI end to end."""

from __future__ import annotations

import subprocess
import sys
import warnings
from importlib import metadata
from pathlib import Path

import numpy as np
import pytest
from conftest import TINY_VOXEL, compose_train, tiny_overrides

from atlas.heads import HEADS
from atlas.runtime.registry import RegistryError, plugin_config_search_paths

ROOT = Path(__file__).resolve().parents[2]

try:
    metadata.distribution("atlas-normals")
except metadata.PackageNotFoundError:  # pragma: no cover - `make setup` installs it
    pytest.skip("the example plugin is not installed: pip install -e examples/atlas_normals", allow_module_level=True)


class FakeEntryPoint:
    def __init__(self, name, value, dist, loader):
        self.name, self.value, self._loader = name, value, loader
        self.dist = type("D", (), {"name": dist})()

    def load(self):
        return self._loader()


def test_installed_plugin_registers_its_head_and_ships_its_yaml():
    assert "normals" in HEADS.names()
    from atlas_normals.head import NormalsHead

    assert HEADS.get("normals") is NormalsHead
    assert "pkg://atlas_normals.conf" in plugin_config_search_paths()
    cfg = compose_train(["heads=[tsdf,normals]"])
    assert cfg.heads.normals.loss_weight == 0.1


def test_broken_plugin_warns_with_its_distribution_and_builtins_keep_working():
    def broken():
        raise ImportError("No module named 'torch_scatter'")

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        HEADS.load_plugins([FakeEntryPoint("fancy", "fancy_head.heads", "fancy-head-plugin", broken)])
    assert any("fancy-head-plugin" in str(w.message) and "torch_scatter" in str(w.message) for w in caught)
    assert {"tsdf", "semseg", "normals"} <= set(HEADS.names())


def test_two_plugins_claiming_one_name_is_a_clear_error():
    from atlas.heads import Head

    class OtherNormals(Head):
        pass

    def claim():
        HEADS.add("normals", OtherNormals)

    with pytest.raises(RegistryError, match=r"'normals' is already registered to atlas_normals\.head\.NormalsHead"):
        HEADS.load_plugins([FakeEntryPoint("normals", "other.heads", "other-normals-plugin", claim)])
    from atlas_normals.head import NormalsHead

    assert HEADS.get("normals") is NormalsHead  # the first claim stands


@pytest.mark.slow
def test_example_meets_the_head_contract(tiny_scenes, tmp_path):
    from atlas.plugins.testing import check_head

    check_head("normals", tmp_path, scene_dir=tiny_scenes / "synth_0000")


@pytest.mark.slow
def test_train_then_reconstruct_with_the_plugin_head_on_the_command_line(tiny_scenes, tmp_path):
    out = tmp_path / "train"
    cmd = [sys.executable, str(ROOT / "train.py"), *tiny_overrides(tiny_scenes, out, "heads=[tsdf,normals]")]
    run = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300, check=False)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-4000:]
    metrics = next((out / "csv").rglob("metrics.csv")).read_text()
    assert f"train/normals/{round(TINY_VOXEL * 100):02d}" in metrics
    ckpt = out / "checkpoints" / "last.ckpt"
    rec = tmp_path / "rec"
    run = subprocess.run([sys.executable, str(ROOT / "reconstruct.py"), f"ckpt={ckpt}",
                          f"scene={tiny_scenes / 'synth_0002'}", f"out={rec}", "num_frames=8"],
                         cwd=ROOT, capture_output=True, text=True, timeout=300, check=False)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-4000:]
    from atlas.runtime.io import load_npz, read_ply

    arrays = load_npz(rec / "synth_0002.npz")
    normals = arrays["normals"]
    assert normals.shape == (3, *arrays["tsdf"].shape)
    assert np.allclose(np.linalg.norm(normals.reshape(3, -1), axis=0), 1.0, atol=1e-3)
    mesh = read_ply(rec / "synth_0002.ply")
    if len(mesh["vertices"]):
        assert {"normal_x", "normal_y", "normal_z"} <= set(mesh)
