"""Many raw ScanNet scenes -> prepared scenes, resumable and in a process pool (:func:`prepare_scannet`).

Each scene is one job (:func:`atlas.data.scannet.prepare_scene.prepare_scannet_scene`,
which builds it in ``OUT/.partial/<pid>-<scene>/`` and renames it into place
when complete); a job that fails with a :class:`DataError` is reported and the
others go on. Staging folders of killed runs are removed at the next start.
Afterwards ``OUT/splits/{train,val,test}.txt`` list the prepared scenes of each
official split (``scannetv2_{train,val,test}.txt`` found next to the raw data,
or ``scans_test/`` for test), and ``OUT/prepare_summary.json`` records the run.
"""

from __future__ import annotations

import os
import shutil
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

from atlas.runtime.io import DataError, PathLike, write_json_atomic
from atlas.data.scannet.labels import find_label_tsv
from atlas.data.scannet.prepare_scene import DEFAULT_VOXEL_SIZES_M, preparation_record, prepare_scannet_scene
from atlas.data.scannet.splits import SPLITS, find_raw_scenes, write_splits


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
               "params": preparation_record(frame_stride, image_size, voxel_sizes_m, jpeg_quality)}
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
