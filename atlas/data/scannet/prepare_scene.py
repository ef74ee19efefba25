"""One raw ScanNet scene -> one prepared scene (frames, ground truth, index).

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
parameters. Many scenes at once: :func:`atlas.data.scannet.jobs.prepare_scannet`.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from atlas.runtime.io import DataError, PathLike, write_ply, write_text_atomic
from atlas.data.scannet.labels import read_scene_meta, scene_gt_mesh
from atlas.data.scannet.sources import SensSource, open_source

PREPARE_VERSION = 1
DEFAULT_VOXEL_SIZES_M = (0.04, 0.08, 0.16)


def _fmt(M: np.ndarray) -> str:
    return "".join(" ".join(f"{float(v):.9g}" for v in row) + "\n" for row in np.asarray(M, np.float64))


def preparation_record(frame_stride: int, image_size: Sequence[int], voxel_sizes_m: Sequence[float], jpeg_quality: int) -> dict[str, Any]:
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
    record = preparation_record(frame_stride, image_size, voxel_sizes_m, jpeg_quality)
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
    numbers = np.arange(source.num_frames) if isinstance(source, SensSource) else np.asarray(source.ids)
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
