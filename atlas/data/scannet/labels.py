"""ScanNet's scene metadata and semantic labels: ``sceneXXXX_YY.txt``, the NYU40 label table, and the GT mesh.

The GT mesh of a raw scene carries a per-vertex NYU40 ``label`` taken from
``*_vh_clean_2.labels.ply``, or from ``*_vh_clean_2.ply`` with its
over-segmentation (``*_vh_clean_2.0.010000.segs.json``) and object aggregation
(``*.aggregation.json``) mapped through ``scannetv2-labels.combined.tsv``.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import numpy as np

from atlas.runtime.io import DataError, PathLike, read_ply


def read_scene_meta(path: PathLike) -> dict[str, str]:
    """``key = value`` lines of a ScanNet ``sceneXXXX_YY.txt`` (values as strings)."""
    path = Path(path)
    out: dict[str, str] = {}
    try:
        for line in path.read_text().splitlines():
            if "=" in line:
                k, v = line.split("=", 1)
                out[k.strip()] = v.strip()
    except OSError as err:
        raise DataError(f"{path}: cannot read ({err})") from err
    return out


def read_label_tsv(path: PathLike) -> dict[str, int]:
    """``raw_category -> nyu40id`` from ``scannetv2-labels.combined.tsv`` (column 1 and column 4, 0-based)."""
    path = Path(path)
    out: dict[str, int] = {}
    try:
        with open(path, newline="") as f:
            rows = list(csv.reader(f, delimiter="\t"))
    except OSError as err:
        raise DataError(f"{path}: cannot read the label map ({err})") from err
    if not rows or len(rows[0]) < 5:
        raise DataError(f"{path}: expected a tab-separated table with at least 5 columns (raw_category in 1, nyu40id in 4)")
    for n, row in enumerate(rows[1:], start=2):
        if len(row) < 5 or not row[1]:
            continue
        try:
            out[row[1]] = int(row[4]) if row[4].strip() else 0
        except ValueError:
            raise DataError(f"{path}: line {n}: nyu40id {row[4]!r} is not an integer") from None
    return out


def aggregation_vertex_labels(segs_path: PathLike, aggregation_path: PathLike, raw_to_nyu40: dict[str, int]) -> np.ndarray:
    """Per-vertex NYU40 ids (V,) int64 from ScanNet's over-segmentation and object aggregation.

    Vertex v gets the NYU40 id of the object whose ``segments`` contain
    ``segIndices[v]``; 0 when no object or an unknown raw category.
    """
    def load(p: PathLike, key: str) -> Any:
        try:
            return json.loads(Path(p).read_text())[key]
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise DataError(f"{p}: cannot read {key!r} ({type(err).__name__}: {err})") from err

    seg = np.asarray(load(segs_path, "segIndices"), np.int64)
    labels = np.zeros(len(seg), np.int64)
    seg_to_label: dict[int, int] = {}
    for group in load(aggregation_path, "segGroups"):
        nyu = int(raw_to_nyu40.get(str(group.get("label", "")), 0))
        for s in group.get("segments", []):
            seg_to_label[int(s)] = nyu
    if seg_to_label:
        keys = np.fromiter(seg_to_label.keys(), np.int64)
        vals = np.fromiter(seg_to_label.values(), np.int64)
        order = np.argsort(keys)
        keys, vals = keys[order], vals[order]
        pos = np.clip(np.searchsorted(keys, seg), 0, len(keys) - 1)
        hit = keys[pos] == seg
        labels[hit] = vals[pos[hit]]
    return labels


def find_label_tsv(raw_root: PathLike) -> Path | None:
    """``scannetv2-labels.combined.tsv`` in ``raw_root`` or its parent, if present."""
    for d in (Path(raw_root), Path(raw_root).parent):
        p = d / "scannetv2-labels.combined.tsv"
        if p.is_file():
            return p
    return None


def scene_gt_mesh(raw_dir: Path, name: str, label_tsv: Path | None) -> tuple[dict[str, np.ndarray] | None, str]:
    """The GT mesh of a raw scene with per-vertex NYU40 ``label`` if any source gives labels.

    Preference: ``<name>_vh_clean_2.labels.ply``; then ``<name>_vh_clean_2.ply`` with
    segs + aggregation + the label map; then the unlabelled mesh. Returns
    ``(mesh dict or None, description of the source)``.
    """
    labelled = raw_dir / f"{name}_vh_clean_2.labels.ply"
    plain = raw_dir / f"{name}_vh_clean_2.ply"
    segs = raw_dir / f"{name}_vh_clean_2.0.010000.segs.json"
    agg = raw_dir / f"{name}.aggregation.json"
    if not agg.is_file():
        agg = raw_dir / f"{name}_vh_clean.aggregation.json"
    if labelled.is_file():
        mesh = read_ply(labelled)
        if "label" not in mesh:
            raise DataError(f"{labelled}: has no 'label' vertex property")
        mesh["label"] = mesh["label"].astype(np.int64)
        return mesh, labelled.name
    if plain.is_file():
        mesh = read_ply(plain)
        if segs.is_file() and agg.is_file() and label_tsv is not None:
            lab = aggregation_vertex_labels(segs, agg, read_label_tsv(label_tsv))
            if len(lab) != len(mesh["vertices"]):
                raise DataError(f"{segs}: {len(lab)} segment indices for {len(mesh['vertices'])} vertices of {plain}")
            mesh["label"] = lab
            return mesh, f"{segs.name} + {agg.name} via {label_tsv.name}"
        return mesh, plain.name + " (no labels)"
    return None, "none"
