"""Raw ScanNet scenes -> prepared scenes (frames, ground truth, index), resumable and in parallel.

Input, per scene (``RAW/scans/sceneXXXX_YY/`` or ``RAW/sceneXXXX_YY/``): either the
``sceneXXXX_YY.sens`` stream (:mod:`atlas.data.sens`) or the exported frame layout
(``color/ depth/ pose/ intrinsic/``), plus optionally ``sceneXXXX_YY.txt``
(metadata), ``*_vh_clean_2.labels.ply`` (GT mesh with NYU40 vertex labels), or
``*_vh_clean_2.ply`` + ``*_vh_clean_2.0.010000.segs.json`` +
``*.aggregation.json`` labelled through ``scannetv2-labels.combined.tsv``.

Output, per scene (``OUT/sceneXXXX_YY/``, ScanNet's export layout read by
:class:`atlas.data.scene.SceneFolder`)::

    color/<i>.jpg           colour resized to ``image_size`` (640x480), i = ScanNet frame index
    depth/<i>.png           uint16 millimetres (as recorded, 640x480), 0 = invalid
    pose/<i>.txt            camera-to-world 4x4 (OpenCV camera, metres, ScanNet's world frame)
    intrinsic/intrinsic_color.txt   K of the resized colour (fx, cx scaled by W'/W; fy, cy by H'/H)
    intrinsic/intrinsic_depth.txt, extrinsic_color.txt, extrinsic_depth.txt
    <scene>_vh_clean_2.labels.ply   GT mesh with NYU40 ``label`` (when labels exist)
    gt/tsdf_XX.npz          fused TSDF + labels per voxel size (atlas.data.prepare, SPEC §4)
    scene.json              the index: frames, frames skipped for a non-finite pose, sizes,
                            intrinsics, GT grid, and the ``scannet_prepare`` record; written last

A scene is built in ``OUT/.partial/<pid>-<scene>/<scene>`` and renamed into
place only when complete, so a killed run never leaves a scene folder that
looks done; re-running skips scenes whose ``scene.json`` records the same
parameters. ``OUT/splits/{train,val,test}.txt`` list the prepared scenes of
each official split (``scannetv2_{train,val,test}.txt`` found next to the raw
data, or ``scans_test/`` for test).
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import sys
import time
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from atlas.runtime.io import (
    DataError,
    PathLike,
    read_ply,
    write_json_atomic,
    write_ply,
    write_text_atomic,
)
from atlas.data.base import DATASETS
from atlas.data.scene import check_principal_point, read_image, read_matrix_file
from atlas.data.scenes import SceneDataset

PREPARE_VERSION = 1
DEFAULT_VOXEL_SIZES_M = (0.04, 0.08, 0.16)
SPLITS = ("train", "val", "test")


# ---------------------------------------------------------------------------
# metadata and labels
# ---------------------------------------------------------------------------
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


# ---------------------------------------------------------------------------
# frame sources
# ---------------------------------------------------------------------------
@dataclass
class RawFrame:
    index: int
    cam_to_world: np.ndarray        # (4, 4) float64
    color: np.ndarray               # (h, w, 3) uint8, already resized to the requested size
    original_size: tuple[int, int]  # (W, H) of the recorded colour image
    depth_raw: np.ndarray           # (H', W') uint16, depth_shift units per metre


def decode_resized(source: bytes | Path, size_wh: Sequence[int], where: str,
                   expect_wh: tuple[int, int] | None = None) -> tuple[np.ndarray, tuple[int, int]]:
    """Decode a colour image resized to ``size_wh``: ``((h, w, 3) uint8 RGB, original (W, H))``.

    JPEG is decoded directly at the smallest DCT scale (1/2, 1/4, 1/8) that is
    still at least ``size_wh`` (PIL's draft mode), then resized bilinearly:
    about four times faster than decoding 1296x968 and resizing, with the
    same intrinsics rule (K scaled by ``size / original size``).
    """
    import io

    from PIL import Image

    w, h = int(size_wh[0]), int(size_wh[1])
    try:
        with Image.open(io.BytesIO(source) if isinstance(source, bytes) else source) as im:
            orig = (int(im.size[0]), int(im.size[1]))
            if expect_wh is not None and orig != tuple(expect_wh):
                raise DataError(f"{where}: colour image is {orig[0]}x{orig[1]}, the header says {expect_wh[0]}x{expect_wh[1]}")
            if im.format == "JPEG":
                im.draft("RGB", (w, h))
            im = im.convert("RGB")
            if im.size != (w, h):
                im = im.resize((w, h), Image.BILINEAR)
            return np.asarray(im), orig
    except DataError:
        raise
    except FileNotFoundError:
        raise DataError(f"{where}: image not found") from None
    except Exception as err:
        raise DataError(f"{where}: unreadable or corrupt colour image ({type(err).__name__}: {err})") from err


class _SensSource:
    """Frames of a ``.sens`` file."""

    def __init__(self, path: Path) -> None:
        from atlas.data.sens import SensFile

        self.file = SensFile(path)
        h = self.file.header
        self.describe = path.name
        self.K_color = h.intrinsic_color[:3, :3]
        self.K_depth = h.intrinsic_depth[:3, :3]
        self.extrinsic_color = h.extrinsic_color
        self.extrinsic_depth = h.extrinsic_depth
        self.depth_shift = h.depth_shift
        self.num_frames = len(self.file)

    def poses(self) -> np.ndarray:
        return self.file.poses()

    def frames(self, ids: Sequence[int], size_wh: Sequence[int]) -> Iterator[RawFrame]:
        h = self.file.header
        for fr in self.file.frames(ids):
            where = f"{self.file.path}: frame {fr.index}"
            if h.color_compression == 0:  # raw RGB
                from atlas.data.scenes import resize_image

                color, orig = resize_image(fr.decode_color(), np.eye(3), size_wh)[0], (h.color_width, h.color_height)
            else:
                color, orig = decode_resized(fr.color_bytes, size_wh, where, (h.color_width, h.color_height))
            yield RawFrame(fr.index, fr.cam_to_world, color, orig, fr.decode_depth_raw())


class _ExportSource:
    """Frames of the exported layout (``color/ depth/ pose/ intrinsic/``)."""

    def __init__(self, raw_dir: Path) -> None:
        self.dir = raw_dir
        self.describe = "exported frames"
        ids = sorted(int(p.stem) for p in (raw_dir / "pose").iterdir() if p.suffix == ".txt" and p.stem.isdigit())
        self.ids = ids
        self.num_frames = len(ids)
        intr = raw_dir / "intrinsic"
        self.K_color = read_matrix_file(intr / "intrinsic_color.txt", ((4, 4), (3, 3)))[:3, :3]
        self.K_depth = read_matrix_file(intr / "intrinsic_depth.txt", ((4, 4), (3, 3)))[:3, :3]
        ext = {w: intr / f"extrinsic_{w}.txt" for w in ("color", "depth")}
        self.extrinsic_color = read_matrix_file(ext["color"]) if ext["color"].is_file() else np.eye(4)
        self.extrinsic_depth = read_matrix_file(ext["depth"]) if ext["depth"].is_file() else np.eye(4)
        self.depth_shift = 1000.0

    def poses(self) -> np.ndarray:
        return np.stack([read_matrix_file(self.dir / "pose" / f"{i}.txt") for i in self.ids]) if self.ids else np.zeros((0, 4, 4))

    def _color_path(self, i: int) -> Path:
        for ext in (".jpg", ".jpeg", ".png"):
            p = self.dir / "color" / f"{i}{ext}"
            if p.is_file():
                return p
        raise DataError(f"{self.dir / 'color' / f'{i}.jpg'}: colour image missing for frame {i} (its pose exists)")

    def frames(self, ids: Sequence[int], size_wh: Sequence[int]) -> Iterator[RawFrame]:
        first: tuple[Path, tuple[int, int]] | None = None  # (file, (W, H)) of the first depth frame
        for n in ids:
            i = self.ids[n]
            depth_path = self.dir / "depth" / f"{i}.png"
            if not depth_path.is_file():
                raise DataError(f"{depth_path}: depth image missing for frame {i} (its pose exists)")
            depth = read_image(depth_path)
            if depth.ndim != 2 or depth.dtype != np.uint16:
                raise DataError(f"{depth_path}: expected a 16-bit single-channel depth PNG, got {depth.dtype} {depth.shape}")
            wh = (int(depth.shape[1]), int(depth.shape[0]))
            if first is None:
                first = (depth_path, wh)
                if not check_principal_point(self.K_depth, *wh):
                    raise DataError(f"{depth_path}: depth image is {wh[0]}x{wh[1]} but the principal point "
                                    f"({self.K_depth[0, 2]:.1f}, {self.K_depth[1, 2]:.1f}) of "
                                    f"{self.dir / 'intrinsic' / 'intrinsic_depth.txt'} belongs to an image of another size")
            elif wh != first[1]:
                raise DataError(f"{depth_path}: depth image is {wh[0]}x{wh[1]} but the scene's other depth frames are "
                                f"{first[1][0]}x{first[1][1]} (e.g. {first[0]}); all depth frames must have one size")
            cpath = self._color_path(i)
            color, orig = decode_resized(cpath, size_wh, str(cpath))
            yield RawFrame(i, read_matrix_file(self.dir / "pose" / f"{i}.txt"), color, orig, depth)


def open_source(raw_dir: Path, name: str):
    """The frame source of a raw scene: ``<name>.sens`` if present, else the exported layout."""
    sens = raw_dir / f"{name}.sens"
    if sens.is_file():
        return _SensSource(sens)
    if (raw_dir / "pose").is_dir():
        return _ExportSource(raw_dir)
    raise DataError(f"{raw_dir}: neither {name}.sens nor an exported pose/ folder")


# ---------------------------------------------------------------------------
# one scene
# ---------------------------------------------------------------------------
def _fmt(M: np.ndarray) -> str:
    return "".join(" ".join(f"{float(v):.9g}" for v in row) + "\n" for row in np.asarray(M, np.float64))


def _record(frame_stride: int, image_size: Sequence[int], voxel_sizes_m: Sequence[float], jpeg_quality: int) -> dict[str, Any]:
    return {"version": PREPARE_VERSION, "frame_stride": int(frame_stride), "image_size": [int(v) for v in image_size],
            "voxel_sizes_m": [round(float(v), 9) for v in sorted(voxel_sizes_m)], "jpeg_quality": int(jpeg_quality)}


def is_prepared(scene_dir: PathLike, record: dict[str, Any]) -> bool:
    """True when ``scene_dir/scene.json`` exists and records the same preparation parameters."""
    try:
        index = json.loads((Path(scene_dir) / "scene.json").read_text())
    except (OSError, ValueError):
        return False
    return index.get("scannet_prepare", {}).get("params") == record


def prepare_scannet_scene(raw_dir: PathLike, out_root: PathLike, label_tsv: PathLike | None = None, frame_stride: int = 1,
                          image_size: Sequence[int] = (640, 480), voxel_sizes_m: Sequence[float] = DEFAULT_VOXEL_SIZES_M,
                          jpeg_quality: int = 90, overwrite: bool = False, max_depth_m: float = 3.0) -> dict[str, Any]:
    """Prepare one raw ScanNet scene into ``out_root/<name>`` (see the module docstring).

    Args:
        raw_dir: the raw scene folder (its name is the scene id).
        out_root: the prepared dataset folder.
        label_tsv: ``scannetv2-labels.combined.tsv`` (for segs + aggregation labels).
        frame_stride: keep ScanNet frames whose index is a multiple of this.
        image_size: (width, height) of the written colour frames.
        voxel_sizes_m: GT voxel sizes (metres).
        jpeg_quality: of the written colour frames.
        overwrite: redo a scene even when it is already prepared with the same parameters.
        max_depth_m: depth beyond this is ignored by the GT fusion (SPEC §4: 3 m).

    Returns:
        ``{"scene", "status" ("done" | "skipped"), "frames", "skipped_invalid_pose", "seconds"}``, and for a
        prepared scene ``"labels"`` (where its GT labels came from, as in ``scene.json``).
    """
    from PIL import Image

    from atlas.data.prepare import prepare_scene_gt

    t0 = time.perf_counter()
    raw_dir, out_root = Path(raw_dir), Path(out_root)
    name = raw_dir.name
    record = _record(frame_stride, image_size, voxel_sizes_m, jpeg_quality)
    final = out_root / name
    if not overwrite and is_prepared(final, record):
        return {"scene": name, "status": "skipped", "frames": 0, "skipped_invalid_pose": 0, "seconds": 0.0}
    if not raw_dir.is_dir():
        raise DataError(f"{raw_dir}: raw scene folder does not exist")
    source = open_source(raw_dir, name)
    if source.num_frames == 0:
        raise DataError(f"{raw_dir}: empty scene ({source.describe} holds no frames)")
    poses = source.poses()
    stride = max(1, int(frame_stride))
    # frame numbering: ScanNet's own index (position in the .sens / the exported file name)
    numbers = np.arange(source.num_frames) if isinstance(source, _SensSource) else np.asarray(source.ids)
    keep = [n for n in range(source.num_frames) if numbers[n] % stride == 0]
    finite = [n for n in keep if np.isfinite(poses[n]).all()]
    invalid = len(keep) - len(finite)
    if not finite:
        raise DataError(f"{raw_dir}: no frame with a finite pose among {len(keep)} ({source.describe})")
    mesh, mesh_source = scene_gt_mesh(raw_dir, name, Path(label_tsv) if label_tsv else None)
    meta_path = raw_dir / f"{name}.txt"
    meta = read_scene_meta(meta_path) if meta_path.is_file() else {}

    staging_root = out_root / ".partial" / f"{os.getpid()}-{name}"
    if staging_root.exists():
        shutil.rmtree(staging_root)
    stage = staging_root / name
    try:
        for sub in ("color", "depth", "pose", "intrinsic"):
            (stage / sub).mkdir(parents=True, exist_ok=True)
        K_color = None
        color_size = None
        # files inside the staging folder are written plainly: the folder is invisible until renamed
        for fr in source.frames(finite, image_size):
            if K_color is None:
                color_size = fr.original_size
                from atlas.geometry.projection import resize_intrinsics

                K_color = resize_intrinsics(source.K_color, color_size, image_size)
            elif fr.original_size != color_size:
                raise DataError(f"{raw_dir}: frame {fr.index} colour is {fr.original_size[0]}x{fr.original_size[1]}, "
                                f"earlier frames {color_size[0]}x{color_size[1]}")
            Image.fromarray(fr.color).save(stage / "color" / f"{fr.index}.jpg", format="JPEG", quality=int(jpeg_quality))
            depth = fr.depth_raw
            if source.depth_shift != 1000.0:  # store millimetres
                depth = np.clip(np.round(depth.astype(np.float64) * (1000.0 / source.depth_shift)), 0, 65535).astype(np.uint16)
            Image.fromarray(depth).save(stage / "depth" / f"{fr.index}.png", format="PNG", compress_level=1)
            (stage / "pose" / f"{fr.index}.txt").write_text(_fmt(fr.cam_to_world))
        from atlas.data.sens import intrinsic_4x4

        write_text_atomic(stage / "intrinsic" / "intrinsic_color.txt", _fmt(intrinsic_4x4(K_color)))
        write_text_atomic(stage / "intrinsic" / "intrinsic_depth.txt", _fmt(intrinsic_4x4(source.K_depth)))
        write_text_atomic(stage / "intrinsic" / "extrinsic_color.txt", _fmt(source.extrinsic_color))
        write_text_atomic(stage / "intrinsic" / "extrinsic_depth.txt", _fmt(source.extrinsic_depth))
        if mesh is not None:
            props = {"label": mesh["label"].astype(np.uint16)} if "label" in mesh else None
            suffix = "_vh_clean_2.labels.ply" if props else "_vh_clean_2.ply"
            write_ply(stage / f"{name}{suffix}", mesh["vertices"], mesh["faces"], colors=mesh.get("colors"), vertex_properties=props)
        extra = {
            "num_invalid_poses": int(invalid),
            "scannet_prepare": {
                "params": record, "source": source.describe, "labels": mesh_source,
                "raw_frames": int(source.num_frames), "frames_after_stride": len(keep),
                "skipped_invalid_pose": int(invalid), "original_color_size": [int(v) for v in color_size],
                "axis_alignment": [float(v) for v in meta["axisAlignment"].split()] if "axisAlignment" in meta else None,
            },
        }
        gt_mesh = mesh if mesh is not None and "label" in mesh else None
        prepare_scene_gt(stage, voxel_sizes_m, max_depth_m=max_depth_m, extra_index=extra, gt_mesh=gt_mesh)
        # swap into place: the old version (if any) is moved aside first, so `final` is never half-built
        trash = staging_root / (name + ".old")
        if final.exists():
            os.replace(final, trash)
        os.replace(stage, final)
    finally:
        shutil.rmtree(staging_root, ignore_errors=True)
        try:
            (out_root / ".partial").rmdir()
        except OSError:
            pass
    return {"scene": name, "status": "done", "frames": len(finite), "skipped_invalid_pose": int(invalid),
            "labels": mesh_source, "seconds": time.perf_counter() - t0}


# ---------------------------------------------------------------------------
# a dataset of scenes
# ---------------------------------------------------------------------------
def find_raw_scenes(raw_root: PathLike) -> dict[str, Path]:
    """Scene id -> raw folder, under ``raw_root/scans``, ``raw_root/scans_test`` and ``raw_root`` itself."""
    raw_root = Path(raw_root)
    if not raw_root.is_dir():
        raise DataError(f"{raw_root}: raw ScanNet folder does not exist")
    out: dict[str, Path] = {}
    for d in (raw_root, raw_root / "scans", raw_root / "scans_test"):
        if d.is_dir():
            for p in sorted(d.iterdir()):
                if p.is_dir() and p.name.startswith("scene") and ((p / f"{p.name}.sens").is_file() or (p / "pose").is_dir()):
                    out.setdefault(p.name, p)
    return out


def official_splits(raw_root: PathLike, scenes: dict[str, Path]) -> dict[str, list[str]]:
    """Scene ids per official split from ``scannetv2_<split>.txt`` (in ``raw_root``, its parent or ``splits/``).

    Test scenes found under ``scans_test/`` are in ``test`` even without a split file.
    """
    raw_root = Path(raw_root)
    out: dict[str, list[str]] = {}
    for split in SPLITS:
        for d in (raw_root, raw_root / "splits", raw_root.parent):
            p = d / f"scannetv2_{split}.txt"
            if p.is_file():
                out[split] = [ln.strip() for ln in p.read_text().splitlines() if ln.strip()]
                break
    if "test" not in out:
        tests = [n for n, p in scenes.items() if p.parent.name == "scans_test"]
        if tests:
            out["test"] = tests
    return out


def _worker(args: tuple[Any, ...]) -> dict[str, Any]:
    import torch

    torch.set_num_threads(1)
    raw_dir, out_root, kwargs = args
    try:
        return prepare_scannet_scene(raw_dir, out_root, **kwargs)
    except DataError as err:
        return {"scene": Path(raw_dir).name, "status": "error", "error": str(err), "frames": 0, "seconds": 0.0}


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def clean_partial(out_root: PathLike) -> list[Path]:
    """Remove staging folders left by killed runs (their process no longer exists); returns them."""
    removed = []
    partial = Path(out_root) / ".partial"
    if partial.is_dir():
        for p in partial.iterdir():
            pid = p.name.split("-", 1)[0]
            if not pid.isdigit() or not _pid_alive(int(pid)):
                shutil.rmtree(p, ignore_errors=True)
                removed.append(p)
    return removed


def prepare_scannet(raw_root: PathLike, out_root: PathLike, scenes: Sequence[str] | None = None, frame_stride: int = 1,
                    image_size: Sequence[int] = (640, 480), voxel_sizes_m: Sequence[float] = DEFAULT_VOXEL_SIZES_M,
                    num_workers: int = 2, label_tsv: PathLike | None = None, overwrite: bool = False,
                    jpeg_quality: int = 90, progress: bool = True, log=None) -> dict[str, Any]:
    """Prepare many raw ScanNet scenes in a process pool; returns a summary (also ``OUT/prepare_summary.json``).

    Scenes that fail with a :class:`DataError` are reported (file and problem)
    and leave nothing behind; the others continue. Throughput is the number of
    frames written per wall-clock second over the scenes actually prepared.
    """
    log = log or (lambda msg: print(msg, file=sys.stderr))
    raw_root, out_root = Path(raw_root), Path(out_root)
    found = find_raw_scenes(raw_root)
    if scenes:
        missing = [s for s in scenes if s not in found]
        if missing:
            raise DataError(f"{raw_root}: scenes not found: {', '.join(missing)} (known: {len(found)} scenes)")
        names = list(scenes)
    else:
        names = sorted(found)
    if not names:
        raise DataError(f"{raw_root}: no ScanNet scene folders (sceneXXXX_YY with a .sens or pose/)")
    out_root.mkdir(parents=True, exist_ok=True)
    for p in clean_partial(out_root):
        log(f"removed the unfinished scene {p.name} of an interrupted run")
    tsv = Path(label_tsv) if label_tsv else find_label_tsv(raw_root)
    kwargs = {"label_tsv": tsv, "frame_stride": frame_stride, "image_size": list(image_size),
              "voxel_sizes_m": list(voxel_sizes_m), "jpeg_quality": jpeg_quality, "overwrite": overwrite}
    jobs = [(found[n], out_root, kwargs) for n in names]
    results: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(jobs), unit="scene", desc="prepare", file=sys.stderr)
    try:
        if int(num_workers) <= 1:
            for job in jobs:
                results.append(_worker(job))
                _tick(bar, results)
        else:
            import multiprocessing as mp

            with ProcessPoolExecutor(max_workers=int(num_workers), mp_context=mp.get_context("spawn")) as pool:
                futures = [pool.submit(_worker, job) for job in jobs]
                for fut in as_completed(futures):
                    results.append(fut.result())
                    _tick(bar, results)
    finally:
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - t0
    done = [r for r in results if r["status"] == "done"]
    errors = [r for r in results if r["status"] == "error"]
    for r in errors:
        log(f"error: {r['error']}")
    frames = sum(r["frames"] for r in done)
    splits = write_splits(raw_root, out_root, found)
    warnings = _summary_warnings(raw_root, out_root, done, splits, tsv)
    for w in warnings:
        log(f"warning: {w}")
    summary = {"scenes": len(names), "prepared": len(done), "skipped": sum(r["status"] == "skipped" for r in results),
               "errors": [r["error"] for r in errors], "frames": frames, "seconds": wall,
               "frames_per_s": frames / wall if done and wall > 0 else None, "num_workers": int(num_workers),
               "splits": {k: len(v) for k, v in splits.items()}, "warnings": warnings,
               "params": _record(frame_stride, image_size, voxel_sizes_m, jpeg_quality)}
    write_json_atomic(out_root / "prepare_summary.json", summary)
    return summary


def _summary_warnings(raw_root: Path, out_root: Path, done: list[dict[str, Any]], splits: dict[str, list[str]],
                      label_tsv: Path | None) -> list[str]:
    """The problems of a preparation that do not stop it: frames skipped for a non-finite pose,
    missing official split files, scenes left without labels for want of the label table."""
    out = []
    for r in sorted(done, key=lambda r: r["scene"]):
        if r.get("skipped_invalid_pose"):
            out.append(f"{r['scene']}: {r['skipped_invalid_pose']} frame(s) skipped because their pose holds inf/NaN "
                       "(lost tracking); recorded as num_invalid_poses in scene.json")
    missing = [s for s in SPLITS if s not in splits]
    if missing:
        where = ", ".join(str(d) for d in (raw_root, raw_root / "splits", raw_root.parent))
        files = ", ".join(f"scannetv2_{s}.txt" for s in missing)
        out.append(f"no official split file {files} in {where}: {out_root / 'splits'} has no "
                   f"{'/'.join(missing)} list (training by split needs them; or pass scenes=[...])")
    unlabelled = sorted(r["scene"] for r in done if r.get("labels") == "none" or "(no labels)" in str(r.get("labels", "")))
    if unlabelled and label_tsv is None:
        out.append(f"no label table scannetv2-labels.combined.tsv in {raw_root} or {raw_root.parent} (or label_tsv=): "
                   f"{len(unlabelled)} scene(s) got no semantic labels ({', '.join(unlabelled[:5])}"
                   f"{', ...' if len(unlabelled) > 5 else ''})")
    elif unlabelled:
        out.append(f"{len(unlabelled)} scene(s) have no labelled GT mesh and no segs/aggregation files, so no semantic "
                   f"labels: {', '.join(unlabelled[:5])}{', ...' if len(unlabelled) > 5 else ''}")
    return out


def _tick(bar, results: list[dict[str, Any]]) -> None:
    if bar is not None:
        bar.update(1)
        bar.set_postfix(frames=sum(r["frames"] for r in results), errors=sum(r["status"] == "error" for r in results))


def write_splits(raw_root: PathLike, out_root: PathLike, found: dict[str, Path] | None = None) -> dict[str, list[str]]:
    """Write ``OUT/splits/<split>.txt`` with the prepared scenes of each official split."""
    out_root = Path(out_root)
    found = found if found is not None else find_raw_scenes(raw_root)
    prepared = {p.name for p in out_root.iterdir() if (p / "scene.json").is_file()}
    splits = {}
    for split, names in official_splits(raw_root, found).items():
        have = [n for n in names if n in prepared]
        write_text_atomic(out_root / "splits" / f"{split}.txt", "".join(n + "\n" for n in have))
        splits[split] = have
    return splits


def split_scenes(root: PathLike, split: str) -> list[str] | None:
    """Scene names of ``root/splits/<split>.txt`` (``validation`` reads ``val``), or None without the file."""
    name = {"validation": "val", "valid": "val"}.get(split, split)
    p = Path(root) / "splits" / f"{name}.txt"
    if not p.is_file():
        return None
    return [ln.strip() for ln in p.read_text().splitlines() if ln.strip()]


# ---------------------------------------------------------------------------
# the registered dataset
# ---------------------------------------------------------------------------
@DATASETS.register("scannet")
class ScanNetDataset(SceneDataset):
    """Prepared ScanNet scenes; without ``scenes``, those of ``root/splits/<split>.txt``
    (``train`` for training, ``val`` otherwise).

    Prepare them with ``python prepare_data.py dataset=scannet path=RAW out=ROOT``
    (:func:`prepare_scannet`, also ``ScanNetDataset.from_raw``).
    """

    from_raw = staticmethod(prepare_scannet)

    def __init__(self, root: str, scenes: Sequence[str] | None = None, split: str = "train", **kwargs: Any) -> None:
        if scenes is None:
            scenes = split_scenes(root, "train" if split == "train" else "val")
            if scenes is None:
                raise DataError(f"{Path(root) / 'splits'}: no split file for {split!r}; prepare the data with "
                                "prepare_data.py dataset=scannet, or pass scenes=[...]")
        super().__init__(root, scenes=scenes, split=split, **kwargs)
