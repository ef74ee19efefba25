"""End-to-end: the composed model trains on tiny synthetic scenes, checkpoints, and reconstructs."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from atlas.runtime.io import read_ply, load_npz
from atlas.model.module import AtlasModel
from atlas.runtime.registry import RegistryError
from atlas.training.run import model_config, run_training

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

    from atlas.inference.reconstruction import reconstruct_scene, save_reconstruction

    rec = reconstruct_scene(model, str(tiny_scenes / "synth_0002"), num_frames=10, chunk_frames=4, log=lambda *_: None)
    ply, npz = save_reconstruction(rec, str(tmp_path / "rec"))
    arrays = load_npz(npz)
    assert arrays["tsdf"].shape == tuple(arrays["dims"])
    assert np.isclose(float(arrays["voxel_size"]), 0.16)
    assert ("labels" in arrays) == ("semseg" in heads)
    mesh = read_ply(ply)
    if "semseg" in heads and len(mesh["vertices"]):
        assert "label" in mesh  # the geometry mesh carries the labels; the semantic mesh beside it the colours
        semantic = read_ply(tmp_path / "rec" / "synth_0002_semantic.ply")
        assert "colors" in semantic and np.array_equal(semantic["label"], mesh["label"])
        assert (tmp_path / "rec" / "synth_0002_semantic_legend.png").is_file()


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
    from atlas.inference.reconstruction import GridTooLargeError, reconstruct_scene

    cfg = compose_train(tiny_overrides(tiny_scenes, tmp_path))
    model = AtlasModel(model_config(cfg))
    with pytest.raises(GridTooLargeError, match="GiB"):
        reconstruct_scene(model, str(tiny_scenes / "synth_0002"), max_memory_bytes=1000, log=lambda *_: None)


def test_command_line_reconstruct_and_evaluate(tiny_scenes, tmp_path):
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[2]
    cfg = compose_train(tiny_overrides(tiny_scenes, tmp_path / "train", "heads=[tsdf,semseg]"))
    ckpt = run_training(cfg)
    out = tmp_path / "rec"
    subprocess.run([sys.executable, str(root / "reconstruct.py"), f"ckpt={ckpt}", f"scene={tiny_scenes / 'synth_0002'}",
                    f"out={out}", "num_frames=8"], check=True, cwd=tmp_path)
    assert (out / "synth_0002.ply").is_file() and (out / "synth_0002.npz").is_file()
    info = json.loads((out / "synth_0002.json").read_text())
    assert info["num_frames"] == 8
    subprocess.run([sys.executable, str(root / "evaluate.py"), f"pred={out}", f"data={tiny_scenes}", "upper_bound=true"],
                   check=True, cwd=tmp_path)
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["params"]["protocol"] == "atlas"
    assert set(metrics["mean"]) == {"atlas", "tsdf fusion of true depth"}
    assert not any(p.suffix == ".tmp" for p in out.iterdir())


def test_fusion_upper_bound_scores_high_on_the_scene_evaluator(tiny_scenes):
    from atlas.evaluation.scene_eval import SceneEvaluator
    from atlas.data.prepare import load_scene_gt

    ev = SceneEvaluator(str(tiny_scenes / "synth_0001"), 0.16)
    grid, _, _ = load_scene_gt(tiny_scenes / "synth_0001", 0.16)
    shifted = grid.with_origin(tuple(o + 0.05 for o in grid.origin_m))  # a grid that is not the GT grid
    scores = ev.fusion_upper_bound(shifted)
    assert scores["fscore"] > 0.8 and scores["l1"] < 0.2
    assert scores["acc"] < 0.1 and scores["comp"] < 0.1


def test_training_samples_follow_the_torch_seed(tiny_scenes):
    from atlas.data.scenes import SceneDataset

    ds = SceneDataset(str(tiny_scenes), scenes=["synth_0000"], split="train", num_frames=4, image_size=(64, 48),
                      voxel_size_m=0.16, grid_dims=(16, 16, 8), gt_voxel_sizes_m=[0.16])
    torch.manual_seed(3)
    a = ds[0]
    torch.manual_seed(3)
    b = ds[0]
    torch.manual_seed(4)
    c = ds[0]
    assert torch.equal(a["cam_to_world"], b["cam_to_world"]) and torch.equal(a["tsdf_16"], b["tsdf_16"])
    assert not torch.equal(a["cam_to_world"], c["cam_to_world"])
