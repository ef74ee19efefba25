"""Grids are the only carrier of scale (issue 13): one scale-key formatter and parser, a pyramid of grids per
scene that the heads read from their context, a float voxel size that must agree with the grids, and one
``.npz`` grid schema for predictions and ground truth whose readers still take files written before."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from atlas.data.prepare import load_scene_gt
from atlas.data.scenes import SceneDataset
from atlas.evaluation.scene_eval import load_prediction
from atlas.geometry.grid import (GridPyramid, GridSchemaError, ScaleMismatch, VoxelGrid, context_keys,
                                 context_pyramid, grid_from_arrays, grid_to_arrays, parse_scale_key, scale_context,
                                 scale_key)
from atlas.heads import SemSegHead, TSDFHead
from atlas.runtime.io import DataError, load_npz, save_npz_atomic, write_ply
from atlas.model.module import AtlasModel
from atlas.inference.reconstruction import Reconstruction, save_reconstruction

from conftest import TINY_GT_SIZES, TINY_VOXEL

GRID = VoxelGrid((0.5, -1.0, 0.25), 0.04, (16, 16, 8))


def _tiny_model(voxel_size_m: float = 0.04, heads=("tsdf", "semseg")) -> AtlasModel:
    return AtlasModel({
        "backbone": {"name": "light_fpn"},
        "accumulator": {"name": "mean"},
        "decoder": {"name": "encoder_decoder", "channels": [4, 8, 8, 8], "encoder_blocks": [1, 1, 1, 1],
                    "decoder_blocks": [1, 1, 1]},
        "heads": {h: {} for h in heads},
        "voxel_size_m": voxel_size_m,
    }).eval()


# -- one formatter, one parser -------------------------------------------------------
@pytest.mark.parametrize("name", ["tsdf", "labels", "semseg", "normals", "normals_raw", "probe"])
@pytest.mark.parametrize("voxel_size_m", [0.04, 0.08, 0.16, 0.32, 0.64, 1.28, 0.12])
@pytest.mark.parametrize("sep", ["_", "/"])
def test_the_parser_round_trips_every_key_format(name, voxel_size_m, sep):
    """Volumes and GT files (``tsdf_04``), loss terms (``tsdf/04``), a GT file name (``tsdf_04.npz``)."""
    key = scale_key(name, voxel_size_m, sep)
    parsed = parse_scale_key(key)
    assert (parsed.name, parsed.cm, parsed.sep) == (name, int(round(voxel_size_m * 100)), sep)
    assert str(parsed) == key and scale_key(name, VoxelGrid((0, 0, 0), voxel_size_m, (1, 1, 1)), sep) == key
    assert parsed.with_name("labels", "_") == scale_key("labels", voxel_size_m)
    if sep == "_":
        assert parse_scale_key(f"{key}.npz") == parsed
        assert parse_scale_key(Path("gt", f"{key}.npz").name) == parsed


def test_the_key_formats_the_code_writes_parse():
    assert scale_key("tsdf", 0.04) == "tsdf_04" and scale_key("tsdf", 0.16) == "tsdf_16"
    assert scale_key("tsdf", 0.04, sep="/") == "tsdf/04"
    losses = TSDFHead([4, 4], [2, 1]).loss(
        {"tsdf_08": torch.zeros(1, 1, 2, 2, 2), "tsdf_04": torch.zeros(1, 1, 4, 4, 4)},
        {"tsdf_08": torch.zeros(1, 1, 2, 2, 2), "tsdf_04": torch.zeros(1, 1, 4, 4, 4)}, {"voxel_size_m": 0.04})
    assert sorted(losses) == ["tsdf/04", "tsdf/08"] and all(parse_scale_key(k).sep == "/" for k in losses)


@pytest.mark.parametrize("bad", ["tsdf", "tsdf_", "_04", "tsdf_4a", "tsdf-04", "", "tsdf_04x.npz"])
def test_the_parser_refuses_what_names_no_scale(bad):
    with pytest.raises(ValueError, match="not a scale key"):
        parse_scale_key(bad)


# -- the pyramid ------------------------------------------------------------------------
def test_the_pyramid_holds_integer_factors_and_the_grids_of_each_scale():
    pyr = GridPyramid(GRID, (4, 2, 1))
    assert pyr.scales == (4, 2, 1) and pyr.voxel_size_m == 0.04
    assert [g for g in pyr.grids] == [GRID.downsample(s) for s in (4, 2, 1)]
    assert pyr.keys("tsdf") == ["tsdf_16", "tsdf_08", "tsdf_04"]
    assert [pyr.scale_of(k) for k in ("semseg_16", "tsdf_08", "labels_04")] == [4, 2, 1]
    with pytest.raises(KeyError, match="tsdf_32"):
        pyr.scale_of("tsdf_32")
    assert GridPyramid.from_voxel_sizes(GRID, [0.16, 0.08, 0.04]) == pyr
    with pytest.raises(ScaleMismatch, match="whole multiple"):
        GridPyramid.from_voxel_sizes(GRID, [0.05])
    with pytest.raises(ValueError, match="integers"):
        GridPyramid(GRID, (2.5, 1))
    moved = pyr.with_origin((1.0, 2.0, 3.0))
    assert moved.scales == pyr.scales and all(g.origin_m == (1.0, 2.0, 3.0) for g in moved.grids)


def test_the_dataset_takes_integer_factors_from_the_pyramid(tiny_scenes):
    common = dict(root=str(tiny_scenes), scenes=["synth_0000"], split="val", num_frames=2, image_size=(32, 24),
                  voxel_size_m=TINY_VOXEL, grid_dims=(8, 8, 4))
    by_sizes = SceneDataset(gt_voxel_sizes_m=TINY_GT_SIZES, **common)
    by_scales = SceneDataset(gt_scales=[1, 2, 4], **common)
    assert by_sizes.pyramid.scales == by_scales.pyramid.scales == (1, 2, 4)
    a, b = by_sizes[0], by_scales[0]
    for s, key in zip((1, 2, 4), ("tsdf_16", "tsdf_32", "tsdf_64")):
        assert torch.equal(a[key], b[key])
        assert tuple(a[key].shape[-3:]) == a["grid"].downsample(s).dims
    with pytest.raises(ScaleMismatch, match="whole multiple"):
        SceneDataset(gt_voxel_sizes_m=[0.2], **common)


# -- the heads get grids ----------------------------------------------------------------
def test_heads_get_the_grid_of_each_scale_from_the_context():
    model = _tiny_model()
    volume = torch.randn(1, model.decoder.in_channels, *GRID.dims)
    with torch.no_grad():
        outputs, context = model.decode(volume, [GRID])
    (pyr,) = context["pyramids"]
    assert context["grids"] == [GRID] and pyr.finest == GRID and pyr.scales == tuple(model.decoder.scales)
    assert context["voxel_size_m"] == GRID.voxel_size_m  # derived from the grids, for plugins that read it
    for name in ("tsdf", "semseg"):
        for s, key in zip(pyr.scales, pyr.keys(name)):
            assert tuple(outputs[key].shape[-3:]) == pyr.grid(s).dims, key
    assert model.pyramid(GRID) == pyr and model.gt_scales == list(pyr.scales)
    with torch.no_grad():
        tiled, _ = model.decode_tiled(volume, [GRID], tile_size=(8, 8, 8))
    assert sorted(tiled) == sorted(outputs)


def test_heads_name_their_outputs_from_the_pyramid_without_a_float():
    pyr = GridPyramid(GRID, (2, 1))
    context = {"grids": [GRID], "pyramids": [pyr]}
    decoded = [torch.zeros(1, 4, 8, 8, 4), torch.zeros(1, 4, 16, 16, 8)]
    assert sorted(TSDFHead([4, 4], [2, 1])(decoded, dict(context))) == ["tsdf_04", "tsdf_08"]
    assert sorted(SemSegHead([4, 4], [2, 1], num_classes=3)(decoded, dict(context))) == ["semseg_04", "semseg_08"]
    assert TSDFHead([4, 4], [2, 1]).keys(pyr) == TSDFHead([4, 4], [2, 1]).keys(0.04) == ["tsdf_08", "tsdf_04"]
    assert context_keys({"voxel_size_m": 0.04}, "tsdf", [2, 1]) == context_keys(context, "tsdf", [2, 1])


# -- a float that disagrees with the grids ----------------------------------------------------
def test_a_float_that_disagrees_with_the_grids_raises():
    model = _tiny_model(voxel_size_m=0.04)
    coarse = VoxelGrid(GRID.origin_m, 0.08, GRID.dims)
    volume = torch.randn(1, model.decoder.in_channels, *GRID.dims)
    with pytest.raises(ScaleMismatch, match="voxel_size_m 0.04 disagrees with the grids' voxel size 0.08"):
        model.decode(volume, [coarse])
    with pytest.raises(ScaleMismatch, match="different voxel sizes"):
        scale_context([GRID, coarse], [1])
    context = {"pyramids": [GridPyramid(GRID, (2, 1))], "voxel_size_m": 0.08}
    with pytest.raises(ScaleMismatch, match="disagrees"):
        context_pyramid(context)
    decoded = [torch.zeros(1, 4, 8, 8, 4), torch.zeros(1, 4, 16, 16, 8)]
    with pytest.raises(ScaleMismatch):
        TSDFHead([4, 4], [2, 1])(decoded, context)
    with pytest.raises(ScaleMismatch):
        SemSegHead([4, 4], [2, 1])(decoded, context)


# -- one .npz schema -------------------------------------------------------------------
def test_the_grid_schema_round_trips_and_reads_the_old_keys():
    new = grid_to_arrays(GRID)
    assert set(new) == {"origin_m", "voxel_size_m", "dims"} == set(GRID.to_dict())
    assert new["origin_m"].dtype == np.float64 and new["dims"].dtype == np.int64
    assert grid_from_arrays(new) == GRID == VoxelGrid.from_dict(GRID.to_dict())
    old = {"origin": np.asarray(GRID.origin_m), "voxel_size": np.asarray(GRID.voxel_size_m), "dims": np.asarray(GRID.dims)}
    assert grid_from_arrays(old) == GRID
    assert grid_from_arrays(grid_to_arrays(GRID, legacy=True)) == GRID
    assert grid_from_arrays({k: v for k, v in new.items() if k != "dims"}, dims=GRID.dims) == GRID
    with pytest.raises(GridSchemaError, match="disagree"):
        grid_from_arrays(dict(new, voxel_size=np.asarray(0.08)))
    with pytest.raises(GridSchemaError, match="missing array 'origin_m'"):
        grid_from_arrays({"voxel_size_m": new["voxel_size_m"], "dims": new["dims"]})


def _mesh():
    return np.array([[0.6, -0.9, 0.3], [0.7, -0.9, 0.3], [0.6, -0.8, 0.3]]), np.array([[0, 1, 2]])


def test_predictions_are_written_in_the_schema_and_read_old_and_new(tmp_path):
    tsdf = np.linspace(-1, 1, GRID.num_voxels, dtype=np.float32).reshape(GRID.dims)
    verts, faces = _mesh()
    rec = Reconstruction(scene="room", grid=GRID, volumes={"tsdf": tsdf}, vertices=verts, faces=faces)
    ply, npz = save_reconstruction(rec, str(tmp_path / "new"))
    arrays = load_npz(npz)
    assert grid_from_arrays(arrays) == GRID and set(grid_to_arrays(GRID)) <= set(arrays)
    got_tsdf, got_grid, _, _ = load_prediction(str(tmp_path / "new"), "room")
    assert got_grid == GRID and np.array_equal(got_tsdf, tsdf)

    old_dir = tmp_path / "old"  # what reconstruct.py wrote before the one schema
    save_npz_atomic(old_dir / "room.npz", {"tsdf": tsdf, "origin": np.asarray(GRID.origin_m),
                                           "voxel_size": np.asarray(GRID.voxel_size_m), "dims": np.asarray(GRID.dims)})
    write_ply(old_dir / "room.ply", verts, faces)
    got_tsdf, got_grid, _, _ = load_prediction(str(old_dir), "room")
    assert got_grid == GRID and np.array_equal(got_tsdf, tsdf)

    save_npz_atomic(old_dir / "room.npz", dict(load_npz(npz), origin_m=np.zeros(3)))
    with pytest.raises(DataError, match=r"room.npz: 'origin_m' .* and 'origin' .* disagree"):
        load_prediction(str(old_dir), "room")


@pytest.mark.parametrize("schema", ["new", "old"])
def test_ground_truth_reads_both_schemas(tmp_path, schema):
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.08, (4, 5, 6))
    tsdf = np.full(grid.dims, 1.0, np.float16)
    tsdf[1, 2, 3] = -0.5
    keys = grid_to_arrays(grid)
    if schema == "old":  # the prediction keys of files written before
        keys = {"origin": keys["origin_m"], "voxel_size": keys["voxel_size_m"], "dims": keys["dims"]}
    save_npz_atomic(tmp_path / "gt" / "tsdf_08.npz", {"tsdf": tsdf, **keys})
    got, got_tsdf, labels = load_scene_gt(tmp_path, 0.08)
    assert got == grid and got_tsdf.dtype == np.float32 and got_tsdf[1, 2, 3] == -0.5 and labels is None


def test_prepared_ground_truth_is_written_in_the_schema(tiny_scenes):
    for vs in TINY_GT_SIZES:
        path = tiny_scenes / "synth_0000" / "gt" / f"{scale_key('tsdf', vs)}.npz"
        arrays = load_npz(path)
        grid, _, _ = load_scene_gt(tiny_scenes / "synth_0000", vs)
        assert set(grid_to_arrays(grid)) <= set(arrays) and grid_from_arrays(arrays) == grid
        assert grid.voxel_size_m == vs
