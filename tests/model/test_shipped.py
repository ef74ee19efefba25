"""The shipped model (``weights/synthetic.ckpt``): a weights-only file that loads and reconstructs a room."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from atlas.model.checkpoint import export_weights, load_model, read_checkpoint

ROOT = Path(__file__).resolve().parents[2]
SHIPPED = ROOT / "weights" / "synthetic.ckpt"


def test_shipped_checkpoint_is_weights_only_and_small():
    assert SHIPPED.is_file(), f"{SHIPPED} is missing"
    assert SHIPPED.stat().st_size <= 50 * 2**20
    ckpt = read_checkpoint(SHIPPED)  # weights_only=True
    assert "optimizer_states" not in ckpt and "state_dict" in ckpt
    record = json.loads((ROOT / "weights" / "synthetic.json").read_text())
    assert record["global_step"] == ckpt["global_step"]
    assert {"fscore", "l1"} <= set(record["held_out"]["mean"])


def test_shipped_checkpoint_reconstructs_a_tiny_scene(tmp_path):
    from atlas.runtime.precision import autocast_dtype
    from atlas.data.synthetic import generate_scene
    from atlas.inference.reconstruction import reconstruct_scene

    model = load_model(SHIPPED)
    w, h = model.cfg["image_size"]
    scene = generate_scene(tmp_path, 11, name="tiny", num_frames=12, width=int(w), height=int(h), gt_voxel_sizes_m=None)
    torch.manual_seed(0)
    rec = reconstruct_scene(model, str(scene), autocast_dtype=autocast_dtype("auto"), log=lambda *a: None)
    tsdf = rec.volumes["tsdf"]
    assert np.isfinite(np.asarray(tsdf)).all()
    assert len(rec.vertices) > 100 and len(rec.faces) > 100
    assert np.isfinite(rec.vertices).all()
    # the mesh keeps only cells whose 8 corners some frame saw (mesh_min_views=1, the default)
    views = rec.volumes["views"]
    assert views.shape == tuple(rec.grid.dims) and views.max() >= 1 and (views == 0).any()
    centroids = rec.vertices[rec.faces].mean(axis=1)  # a marching-cubes face lies inside one cell
    cell = np.floor((centroids - np.asarray(rec.grid.origin_m)) / rec.grid.voxel_size_m).astype(int)
    cell = np.clip(cell, 0, np.asarray(rec.grid.dims) - 2)
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                assert (views[cell[:, 0] + dx, cell[:, 1] + dy, cell[:, 2] + dz] >= 1).all()
    everything = reconstruct_scene(model, str(scene), autocast_dtype=autocast_dtype("auto"), log=lambda *a: None,
                                   mesh_min_views=0)
    assert np.array_equal(everything.volumes["tsdf"], tsdf) and len(everything.faces) >= len(rec.faces)
    # the shipped model reads a TSDF prior: by default (mesh_near_prior_vox=1) its mesh stays near the prior's voxels
    anywhere = reconstruct_scene(model, str(scene), autocast_dtype=autocast_dtype("auto"), log=lambda *a: None,
                                 mesh_near_prior_vox=None)
    assert np.array_equal(anywhere.volumes["tsdf"], tsdf) and len(anywhere.faces) > len(rec.faces)
    # ...that at least mesh_prior_min_frames (default 2) of the frames' ray depths reached: any one frame keeps more,
    # and more frames than the scene has leave no voxel reached, so no surface at all
    by_any = reconstruct_scene(model, str(scene), autocast_dtype=autocast_dtype("auto"), log=lambda *a: None,
                               mesh_prior_min_frames=1)
    assert np.array_equal(by_any.volumes["tsdf"], tsdf) and len(anywhere.faces) >= len(by_any.faces) > len(rec.faces)
    by_more = reconstruct_scene(model, str(scene), autocast_dtype=autocast_dtype("auto"), log=lambda *a: None,
                                mesh_prior_min_frames=13)
    assert np.array_equal(by_more.volumes["tsdf"], tsdf) and len(by_more.faces) == 0
    with pytest.raises(ValueError, match="mesh_prior_min_frames"):
        reconstruct_scene(model, str(scene), log=lambda *a: None, mesh_prior_min_frames=0)


def test_export_weights_drops_the_optimizer_and_refuses_non_atlas_files(tmp_path):
    ckpt = read_checkpoint(SHIPPED)
    src = tmp_path / "train.ckpt"
    torch.save(dict(ckpt, optimizer_states=[{"state": {}}], lr_schedulers=[]), str(src))
    dst = export_weights(src, tmp_path / "out" / "w.ckpt", extra={"note": "x"})
    back = read_checkpoint(dst)
    assert "optimizer_states" not in back and "lr_schedulers" not in back and back["atlas"] == {"note": "x"}
    a, b = load_model(SHIPPED).state_dict(), load_model(dst).state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    bad = tmp_path / "bad.ckpt"
    torch.save({"weights": torch.zeros(2)}, str(bad))
    with pytest.raises(ValueError, match="not an atlas training checkpoint"):
        export_weights(bad, tmp_path / "never.ckpt")
    assert not (tmp_path / "never.ckpt").exists() and not list(tmp_path.glob(".never*"))


def test_the_config_of_an_older_atlas_builds_the_ray_cue(older_checkpoint):
    """An older checkpoint names the cue as options of ``mean``; it loads as ``ray_cue`` with the same channels."""
    from atlas.accumulators.ray_cue import RayCueAccumulator

    ckpt = read_checkpoint(older_checkpoint)
    old = ckpt["hyper_parameters"]["cfg"]["accumulator"]
    model = load_model(older_checkpoint)
    acc = model.accumulator
    assert old["name"] == "mean" and old["with_variance"] and old["ray_tsdf"]  # the older config this test is about
    assert isinstance(acc, RayCueAccumulator) and acc.keep_mean and acc.keep_variance and acc.ray
    assert acc.ray_width == old.get("ray_width", 40)
    c = model.backbone.out_channels
    assert acc.out_channels(c) == model.decoder.in_channels == 2 * c + 2
    assert acc.provides_prior  # mean, variance, then the ray channels (the old order); they are also the prior
