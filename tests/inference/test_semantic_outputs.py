"""With a semantic head, reconstruction writes a class-coloured mesh and its legend beside the geometry mesh."""

import numpy as np

from atlas.geometry.grid import VoxelGrid
from atlas.inference.reconstruction import Reconstruction, save_reconstruction
from atlas.runtime.io import read_ply
from atlas.semantics.labels import NYU40_ID, SEMANTIC_SUFFIX, label_colors


def _rec(with_labels: bool) -> Reconstruction:
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float32)
    f = np.array([[0, 1, 2], [0, 1, 3]], np.int64)
    attrs = {}
    if with_labels:
        label = np.array([NYU40_ID["wall"], NYU40_ID["floor"], NYU40_ID["floor"], NYU40_ID["chair"]], np.uint16)
        attrs = {"label": label, "colors": label_colors()[label]}
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.5, (2, 2, 2))
    return Reconstruction("room", grid, {"tsdf": np.zeros((2, 2, 2), np.float32)}, v, f, attrs)


def test_labelled_reconstruction_writes_geometry_semantic_mesh_and_legend(tmp_path):
    rec = _rec(True)
    ply, npz = save_reconstruction(rec, str(tmp_path))
    semantic = tmp_path / f"room{SEMANTIC_SUFFIX}.ply"
    legend = tmp_path / f"room{SEMANTIC_SUFFIX}_legend.png"
    assert ply.is_file() and npz.is_file() and semantic.is_file() and legend.stat().st_size > 1000
    geo, sem = read_ply(ply), read_ply(semantic)
    assert np.array_equal(geo["label"], rec.vertex_attributes["label"])  # evaluate.py reads the labels here
    assert np.array_equal(sem["label"], rec.vertex_attributes["label"])
    assert np.array_equal(np.asarray(sem["colors"])[:, :3], rec.vertex_attributes["colors"])
    assert "colors" not in geo or geo["colors"] is None
    assert not list(tmp_path.glob(".*tmp*"))  # written atomically: no temporary file left


def test_unlabelled_reconstruction_writes_only_the_geometry(tmp_path):
    save_reconstruction(_rec(False), str(tmp_path))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["room.npz", "room.ply"]
