"""ARKit-style phone exports (one JSON per image) -> custom scene folder.

Expected: a folder of images ``<stem>.jpg`` (or ``.png``), each with a
``<stem>.json`` next to it (as written by 3D-scanner apps and simple ARKit
recorders) holding

* the camera pose: ``cameraPoseARFrame`` / ``cameraTransform`` / ``camera_transform`` /
  ``transform`` / ``pose``: 16 numbers (or a 4x4 list), ARKit's camera-to-world;
* the intrinsics: ``intrinsics`` / ``cameraIntrinsics`` / ``camera_intrinsics`` / ``K``:
  9 numbers (or 3x3), pixels;
* optionally ``imageResolution`` / ``resolution`` ``[width, height]`` the intrinsics are for
  (ARKit reports them for the full capture resolution; the importer rescales K to the
  image file when it is a downscaled copy).

Flattened matrices may be row-major or column-major (simd matrices are
column-major): the layout is recognised from where the zeros and the 1 sit
and recorded in ``import.json``. ARKit's camera axes are OpenGL's (x right,
y up, z backward) and its world is Y-up, gravity-aligned, metric; the
importer converts to OpenCV camera axes and a Z-up world (a +90 degree turn
about x: ``(x, y, z) -> (x, -z, y)``).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from atlas.runtime.io import DataError, PathLike
from atlas.data.importers.common import GL_TO_CV, ImportedFrame, _image_size, write_imported_scene

POSE_KEYS = ("cameraPoseARFrame", "cameraTransform", "camera_transform", "transform", "pose", "cam_to_world")
INTRINSICS_KEYS = ("intrinsics", "cameraIntrinsics", "camera_intrinsics", "K")
RESOLUTION_KEYS = ("imageResolution", "resolution", "image_resolution")
#: Y-up world -> Z-up world (+90 degrees about x)
Y_UP_TO_Z_UP = np.array([[1.0, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1]])


def _matrix(values: Any, n: int, where: str, key: str) -> tuple[np.ndarray, str]:
    """An n x n matrix from a nested list or n*n numbers; detects row- vs column-major flattening."""
    a = np.asarray(values, np.float64)
    if a.shape == (n, n):
        flat, nested = a.reshape(-1), True
    elif a.shape == (n * n,):
        flat, nested = a, False
    else:
        raise DataError(f"{where}: {key!r} must hold {n * n} numbers or an {n}x{n} list, got shape {a.shape}")
    M = flat.reshape(n, n)
    # row-major: last row [0 .. 0 1]; column-major: last column [0 .. 0 1]
    row_ok = np.allclose(M[-1, :-1], 0) and np.isclose(M[-1, -1], 1)
    col_ok = np.allclose(M[:-1, -1], 0) and np.isclose(M[-1, -1], 1)
    if row_ok and not col_ok:
        return M, "row-major"
    if col_ok and not row_ok:
        return M.T, "column-major" + (" (nested)" if nested else "")
    if row_ok and col_ok:  # ambiguous only when the last column is also zero (identity-like): same matrix
        return M, "row-major"
    raise DataError(f"{where}: {key!r} is not a {'pose' if n == 4 else 'camera matrix'} "
                    f"(neither its last row nor its last column is [0 ... 0 1])")


def _first(d: dict[str, Any], keys: tuple[str, ...]) -> tuple[str, Any] | None:
    for k in keys:
        if k in d:
            return k, d[k]
    return None


def arkit_frames(folder: PathLike) -> tuple[list[ImportedFrame], list[str]]:
    """Frames of an ARKit-style export (OpenCV camera, Z-up world) and notes on what was converted."""
    folder = Path(folder)
    if not folder.is_dir():
        raise DataError(f"{folder}: export folder does not exist")
    frames, layouts = [], set()
    for meta in sorted(folder.glob("*.json")):
        image = next((meta.with_suffix(e) for e in (".jpg", ".jpeg", ".png") if meta.with_suffix(e).is_file()), None)
        if image is None:
            continue
        try:
            d = json.loads(meta.read_text())
        except (OSError, ValueError) as err:
            raise DataError(f"{meta}: not a readable JSON file ({type(err).__name__}: {err})") from err
        pose, intr = _first(d, POSE_KEYS), _first(d, INTRINSICS_KEYS)
        if pose is None or intr is None:
            raise DataError(f"{meta}: needs a pose ({' / '.join(POSE_KEYS)}) and intrinsics ({' / '.join(INTRINSICS_KEYS)})")
        P, lp = _matrix(pose[1], 4, str(meta), pose[0])
        K, lk = _matrix(intr[1], 3, str(meta), intr[0])
        layouts.add(f"pose {lp}, intrinsics {lk}")
        w, h = _image_size(image)
        res = _first(d, RESOLUTION_KEYS)
        if res is not None:
            pair = (res[1]["width"], res[1]["height"]) if isinstance(res[1], dict) else res[1]
            rw, rh = (float(v) for v in pair)
            if abs(rw / rh - w / h) > 0.01:
                raise DataError(f"{image}: image is {w}x{h} but {meta.name} gives intrinsics for {rw:g}x{rh:g} "
                                "(another aspect ratio: cropped images are not supported)")
            from atlas.geometry.projection import resize_intrinsics

            K = resize_intrinsics(K, (rw, rh), (w, h))
        c2w = Y_UP_TO_Z_UP @ P @ GL_TO_CV
        frames.append(ImportedFrame(image, c2w, K, image.name))
    notes = [f"matrix layout: {', '.join(sorted(layouts))}",
             "ARKit camera axes (y up, z backward) converted to OpenCV (y down, z forward)",
             "ARKit Y-up world turned to Z-up ((x, y, z) -> (x, -z, y))"]
    return frames, notes


def import_arkit(path: PathLike, out: PathLike, overwrite: bool = False) -> Path:
    """Import an ARKit-style export folder into the scene folder ``out``."""
    frames, notes = arkit_frames(path)
    source = {"format": "arkit (per-image JSON)", "folder": str(path), "conversions": notes}
    return write_imported_scene(out, frames, source, origin=path, overwrite=overwrite)
