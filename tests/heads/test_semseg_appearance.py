"""The appearance volume: a 2D backbone of the semantic head's own, whose mean only that head reads."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from omegaconf import OmegaConf

from atlas.data.datamodule import Collate
from atlas.data.scenes import SceneDataset, collate_samples
from atlas.geometry.grid import VoxelGrid, context_keys, scale_context
from atlas.heads.semseg import SemSegHead, pool_to_scale
from atlas.inference.reconstruction import reconstruct_scene
from atlas.model.config import ModelConfig
from atlas.model.module import VOLUME_KEY, AtlasModel
from atlas.training.loader_volume import loader_volume

from conftest import TINY_VOXEL, compose_train, tiny_overrides

APPEARANCE = ("heads=[tsdf,semseg]", "appearance=light_fpn", "appearance.out_channels=4", "++appearance.width=4")


def _cfg(tiny_scenes, tmp_path, *extra):
    cfg = compose_train(tiny_overrides(tiny_scenes, tmp_path, "experiment=synthetic_cpu", *extra))
    return OmegaConf.to_container(cfg, resolve=True)


def _samples(tiny_scenes, n=1):
    ds = SceneDataset(str(tiny_scenes), scenes=["synth_0000", "synth_0001"], split="train", num_frames=6,
                      image_size=(64, 48), voxel_size_m=TINY_VOXEL, grid_dims=(16, 16, 8),
                      gt_voxel_sizes_m=[TINY_VOXEL, 2 * TINY_VOXEL, 4 * TINY_VOXEL])
    torch.manual_seed(0)
    return [ds[i] for i in range(n)]


def _batch(tiny_scenes, n=1):
    return collate_samples(_samples(tiny_scenes, n))


def test_pool_to_scale_is_the_mean_of_the_covered_voxels():
    torch.manual_seed(0)
    vol = torch.randn(2, 3, 5, 4, 7, dtype=torch.float64)
    for s in (1, 2, 4):
        dims = tuple(-(-d // s) for d in vol.shape[-3:])
        out = pool_to_scale(vol, s, dims)
        ref = torch.zeros(2, 3, *dims, dtype=torch.float64)
        for i, j, k in itertools.product(*(range(d) for d in dims)):  # every covered voxel that exists, by hand
            ref[..., i, j, k] = vol[..., s * i:s * i + s, s * j:s * j + s, s * k:s * k + s].mean(dim=(-3, -2, -1))
        assert torch.allclose(out, ref)
    with pytest.raises(ValueError, match="decoded volume"):
        pool_to_scale(vol, 2, (2, 2, 4))


def test_head_reads_the_pooled_appearance_beside_the_decoded_volume():
    torch.manual_seed(0)
    head = SemSegHead([8, 6], [2, 1], num_classes=5, appearance=True)
    head.bind_appearance(3)
    assert head.pointwise
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.1, (6, 4, 4))
    context = scale_context([grid], [2, 1], 0.1)
    decoded = [torch.randn(1, 8, 3, 2, 2), torch.randn(1, 6, 6, 4, 4)]
    appearance = torch.randn(1, 3, 6, 4, 4)
    out = head(decoded, {**context, "appearance": appearance})
    for conv, x, s, key in zip(head.convs, decoded, [2, 1], context_keys(context, "semseg", [2, 1])):
        pooled = F.avg_pool3d(appearance, s, s) if s > 1 else appearance
        ref = F.conv3d(torch.cat([x, pooled], dim=1), conv.weight, conv.bias)
        assert torch.allclose(out[key], ref, atol=1e-5), key
    with pytest.raises(ValueError, match="appearance"):
        head(decoded, {**context, "appearance": None})
    with pytest.raises(ValueError, match="true or false"):
        SemSegHead([8], [1], appearance="yes")


def test_the_tsdf_never_sees_the_appearance_and_the_semantic_logits_train_it(tiny_scenes, tmp_path):
    torch.manual_seed(0)
    model = AtlasModel(_cfg(tiny_scenes, tmp_path, *APPEARANCE)).train()
    assert model.heads["semseg"].uses_appearance  # auto: the model has an appearance backbone
    assert model.decoder.in_channels == 2  # the 3D CNN reads the ray cue alone, as without it
    batch = _batch(tiny_scenes)
    outputs, context = model(batch)
    assert context["appearance"].shape == (1, 4, 16, 16, 8)
    tsdf = sum(v.float().sum() for k, v in outputs.items() if k.startswith("tsdf"))
    tsdf.backward(retain_graph=True)
    assert all(p.grad is None or not p.grad.any() for p in model.appearance.parameters())
    sum(v.float().square().sum() for k, v in outputs.items() if k.startswith("semseg")).backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.appearance.parameters())


def test_tiled_decoding_crops_the_appearance_with_the_tile(tiny_scenes, tmp_path):
    torch.manual_seed(0)
    model = AtlasModel(_cfg(tiny_scenes, tmp_path, *APPEARANCE)).eval()
    batch = _batch(tiny_scenes)
    b = batch["images"][0], batch["intrinsics"][0], batch["cam_to_world"][0], batch["grids"][0]
    with torch.no_grad():
        vol = model.accumulate(*b)
        appearance = model.accumulate_appearance(*b)[None]
        whole, _ = model.decode(vol.features[None], [b[3]], vol.weight[None], vol.prior[None], appearance)
        tiled, _ = model.decode_tiled(vol.features[None], [b[3]], vol.weight[None], tile_size=(8, 8, 8), fuse=False,
                                      prior=vol.prior[None], appearance=appearance)
    assert whole.keys() == tiled.keys()
    for key in whole:
        assert torch.allclose(whole[key], tiled[key], atol=1e-4), key


def test_appearance_changes_the_labels_not_the_tsdf(tiny_scenes, tmp_path):
    torch.manual_seed(0)
    model = AtlasModel(_cfg(tiny_scenes, tmp_path, *APPEARANCE)).eval()
    batch = _batch(tiny_scenes)
    with torch.no_grad():
        first, _ = model(batch)
        for p in model.appearance.parameters():
            p.add_(torch.randn_like(p))
        second, _ = model(batch)
    for key in first:
        if key.startswith("tsdf"):
            assert torch.equal(first[key], second[key]), key
        else:
            assert not torch.equal(first[key], second[key]), key


def test_appearance_needs_a_reader_and_a_reader_needs_it(tiny_scenes, tmp_path):
    with pytest.raises(ValueError, match="no head reads it"):
        AtlasModel(_cfg(tiny_scenes, tmp_path, "appearance=light_fpn"))
    with pytest.raises(ValueError, match="no head reads it"):
        AtlasModel(_cfg(tiny_scenes, tmp_path, *APPEARANCE, "heads.semseg.appearance=false"))
    with pytest.raises(ValueError, match="appearance volume but the model has none"):
        AtlasModel(_cfg(tiny_scenes, tmp_path, "heads=[tsdf,semseg]", "heads.semseg.appearance=true"))
    plain = AtlasModel(_cfg(tiny_scenes, tmp_path, "heads=[tsdf,semseg]"))  # auto without one: the paper's head
    assert plain.appearance is None and not plain.heads["semseg"].uses_appearance


def test_config_round_trip_and_the_loader_keeps_the_images(tiny_scenes, tmp_path):
    cfg = _cfg(tiny_scenes, tmp_path, *APPEARANCE)
    config = ModelConfig.from_mapping(cfg)
    assert config.appearance["name"] == "light_fpn"
    assert ModelConfig.from_mapping(config.to_dict()) == config
    assert ModelConfig.from_mapping(_cfg(tiny_scenes, tmp_path)).appearance is None

    torch.manual_seed(0)
    model = AtlasModel(cfg).eval()
    assert model.volume_is_fixed  # the geometry volume still comes from the loader
    batch = _batch(tiny_scenes)
    loaded = Collate(loader_volume(model))(_samples(tiny_scenes))
    assert VOLUME_KEY in loaded and "images" in loaded  # the appearance backbone reads the images again
    with torch.no_grad():
        direct, _ = model(batch)
        via_loader, _ = model(loaded)
    for key in direct:
        assert torch.allclose(direct[key], via_loader[key], atol=1e-6), key


def test_reconstruction_labels_with_the_appearance_volume(tiny_scenes, tmp_path):
    torch.manual_seed(0)
    model = AtlasModel(_cfg(tiny_scenes, tmp_path, *APPEARANCE, "accumulator.ray_width=16",
                            "accumulator.ray_min_views=1")).eval()
    scene = str(tiny_scenes / "synth_0002")
    streamed = reconstruct_scene(model, scene, num_frames=12, chunk_frames=5, log=lambda *_: None)
    whole = reconstruct_scene(model, scene, num_frames=12, chunk_frames=12, log=lambda *_: None)
    labels = streamed.volumes["labels"]
    assert labels.shape == streamed.volumes["tsdf"].shape
    # the appearance mean streamed over chunks of frames is the mean over all of them
    assert np.array_equal(labels, whole.volumes["labels"])
    with torch.no_grad():
        for p in model.appearance.parameters():
            p.add_(torch.randn_like(p))
    other = reconstruct_scene(model, scene, num_frames=12, chunk_frames=5, log=lambda *_: None)
    assert np.array_equal(other.volumes["tsdf"], streamed.volumes["tsdf"])
    assert not np.array_equal(other.volumes["labels"], labels)  # reconstruction reads the appearance too
