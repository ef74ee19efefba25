"""Reconstruction leaves out the pixels that are dark in every frame (an undistortion border), and only those."""

from __future__ import annotations

import shutil

import numpy as np
from PIL import Image

from atlas.inference.reconstruction import reconstruct_scene
from atlas.model.module import AtlasModel
from atlas.training.run import model_config

from conftest import compose_train, tiny_overrides


def _model(tiny_scenes, tmp_path):
    cfg = compose_train(tiny_overrides(tiny_scenes, tmp_path, "backbone=census", "accumulator=ray_cue",
                                       "accumulator.ray_width=16", "accumulator.ray_min_views=1"))
    return AtlasModel(model_config(cfg)).eval()


def test_black_corners_are_left_out_and_other_scenes_are_unchanged(tiny_scenes, tmp_path):
    model = _model(tiny_scenes, tmp_path / "cfg")
    scene = tmp_path / "cornered" / "synth_0002"
    shutil.copytree(tiny_scenes / "synth_0002", scene)
    for jpg in sorted((scene / "color").glob("*.jpg")):  # a black border in every frame, a quarter of the width
        im = np.array(Image.open(jpg))
        h, w = im.shape[:2]
        im[:, : w // 4] = 0
        Image.fromarray(im).save(jpg, quality=95)

    logs: list = []
    masked = reconstruct_scene(model, str(scene), num_frames=12, chunk_frames=5, log=logs.append)
    kept = reconstruct_scene(model, str(scene), num_frames=12, chunk_frames=5, log=lambda *_: None,
                             mask_colourless=False)
    assert any("dark in every frame" in str(m) for m in logs)
    assert any("dark in every frame" in n for n in masked.notes)
    # the border's pixels no longer count as views: fewer views, never more
    assert (masked.volumes["views"] <= kept.volumes["views"]).all()
    assert (masked.volumes["views"] < kept.volumes["views"]).any()

    logs = []
    plain = reconstruct_scene(model, str(tiny_scenes / "synth_0002"), num_frames=12, chunk_frames=5, log=logs.append)
    off = reconstruct_scene(model, str(tiny_scenes / "synth_0002"), num_frames=12, chunk_frames=5,
                            log=lambda *_: None, mask_colourless=False)
    assert not any("dark in every frame" in str(m) for m in logs)
    assert np.array_equal(plain.volumes["tsdf"], off.volumes["tsdf"])
    assert np.array_equal(plain.volumes["views"], off.volumes["views"])
