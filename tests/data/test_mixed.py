"""``data.dataset.name=mixed``: samples from several datasets by weight, seeded; validation per part."""

import pytest
import torch

from atlas.data.base import DATASETS
from atlas.runtime.io import DataError


@pytest.fixture(scope="module")
def two_roots(tmp_path_factory):
    from atlas.data.synthetic import generate_scenes

    a, b = tmp_path_factory.mktemp("a"), tmp_path_factory.mktemp("b")
    generate_scenes(a, 2, seed=3, gt_voxel_sizes_m=[0.16], num_frames=4, width=32, height=24)
    generate_scenes(b, 2, seed=4, gt_voxel_sizes_m=[0.16], num_frames=4, width=32, height=24)
    return a, b


SAMPLE = dict(num_frames=2, image_size=(32, 24), voxel_size_m=0.16, grid_dims=(16, 16, 8), gt_voxel_sizes_m=[0.16])


def _mixed(a, b, split="train", wa=1.0, wb=3.0, **kw):
    parts = {"a": {"name": "scenes", "root": str(a), "weight": wa},
             "b": {"name": "scenes", "root": str(b), "weight": wb, "scenes": ["synth_0000"],
                   "val": {"scenes": ["synth_0001"]}}}
    return DATASETS.build({"name": "mixed", "parts": parts, **SAMPLE, **kw}, split=split)


def test_training_draws_parts_by_weight_and_is_seeded(two_roots):
    ds = _mixed(*two_roots, samples_per_epoch=10)
    assert len(ds) == 10
    torch.manual_seed(0)
    picks = [ds.part_of(i) for i in range(4000)]
    share_b = sum(picks) / len(picks)
    assert abs(share_b - 0.75) < 0.03  # weight 3 of 4
    torch.manual_seed(7)
    first = ds[3]
    torch.manual_seed(7)
    again = ds[3]
    assert first["scene"] == again["scene"] and torch.equal(first["images"], again["images"])


def test_validation_concatenates_each_parts_own_validation_scenes(two_roots):
    ds = _mixed(*two_roots, split="val")
    assert len(ds) == 3  # part a: both scenes; part b: its val scene only
    names = [(ds.part_of(i), ds[i]["scene"]) for i in range(3)]
    assert names == [(0, "synth_0000"), (0, "synth_0001"), (1, "synth_0001")]
    train = _mixed(*two_roots)
    assert train.parts[1].scene_names == ["synth_0000"]


def test_a_zero_weight_part_is_never_drawn(two_roots):
    ds = _mixed(*two_roots, wa=0.0, wb=1.0)
    torch.manual_seed(0)
    assert {ds.part_of(i) for i in range(200)} == {1}


def test_bad_mixtures_are_clear_errors(two_roots):
    a, b = two_roots
    with pytest.raises(DataError, match="no parts"):
        DATASETS.build({"name": "mixed", "parts": {}, **SAMPLE}, split="train")
    with pytest.raises(DataError, match="weights"):
        _mixed(a, b, wa=-1.0)
    with pytest.raises(DataError, match="no 'name'"):
        DATASETS.build({"name": "mixed", "parts": {"x": {"root": str(a)}}, **SAMPLE}, split="train")
