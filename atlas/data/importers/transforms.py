"""nerfstudio / instant-ngp ``transforms.json`` -> custom scene folder.

The file holds camera-to-world ``transform_matrix`` (4x4, or 3x4) per frame
with OpenGL camera axes (x right, y up, z backward); the importer multiplies
by ``diag(1, -1, -1, 1)`` on the right to get OpenCV axes. Intrinsics are
``fl_x, fl_y, cx, cy, w, h`` at the top level or per frame (per-frame values
win); without focal lengths, ``camera_angle_x`` (and ``camera_angle_y``)
give them (``fl = w / 2 / tan(angle / 2)``) and the principal point defaults
to the image centre. Images with OpenCV distortion (``k1, k2, k3, p1, p2``)
are undistorted to the pinhole camera of the same K; fisheye models are
refused. ``depth_file_path`` (nerfstudio, millimetres unless
``depth_unit_scale_factor`` says otherwise) is copied as depth. The world
frame is whatever the tool chose (often not metric, not Z-up; instant-ngp
rescales scenes): check it with ``python -m atlas.data.check``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from atlas.runtime.io import DataError, PathLike, write_json_atomic
from atlas.data.importers.common import GL_TO_CV, ImportedFrame, write_imported_scene

_DISTORTION = ("k1", "k2", "k3", "k4", "p1", "p2")


def _resolve_image(base: Path, file_path: str) -> Path:
    p = (base / file_path).resolve() if not Path(file_path).is_absolute() else Path(file_path)
    if p.suffix == "" or not p.is_file():
        for ext in (".png", ".jpg", ".jpeg"):
            q = p.with_name(p.name + ext)
            if q.is_file():
                return q
    return p


def _intrinsics(d: dict[str, Any], top: dict[str, Any], image_path: Path,
                where: str) -> tuple[np.ndarray, tuple[int, int] | None, dict[str, float] | None]:
    def get(key: str) -> Any:
        return d.get(key, top.get(key))

    w, h = get("w"), get("h")
    if w is None or h is None:
        from PIL import Image

        try:
            with Image.open(image_path) as im:
                size = im.size
        except Exception as err:
            raise DataError(f"{image_path}: unreadable or missing image ({type(err).__name__}: {err})") from err
        w, h = size if w is None else (w, size[1]) if h is None else (w, h)
        declared = None
    else:
        declared = (int(w), int(h))
    fx, fy = get("fl_x"), get("fl_y")
    if fx is None and get("camera_angle_x") is not None:
        fx = 0.5 * float(w) / math.tan(0.5 * float(get("camera_angle_x")))
    if fy is None and get("camera_angle_y") is not None:
        fy = 0.5 * float(h) / math.tan(0.5 * float(get("camera_angle_y")))
    if fx is None and fy is None:
        raise DataError(f"{where}: no focal length (fl_x / fl_y or camera_angle_x)")
    fx = float(fx if fx is not None else fy)
    fy = float(fy if fy is not None else fx)
    cx = float(get("cx") if get("cx") is not None else w / 2.0)
    cy = float(get("cy") if get("cy") is not None else h / 2.0)
    dist = {k: float(get(k)) for k in _DISTORTION if get(k) is not None and abs(float(get(k))) > 1e-12}
    if dist and "FISHEYE" in str(get("camera_model") or "").upper():
        raise DataError(f"{where}: fisheye distortion {dist} is not supported; undistort the images first "
                        "(e.g. `colmap image_undistorter`)")
    if "k4" in dist:  # OPENCV in nerfstudio has k1..k3, p1, p2; k4 only comes with fisheye models
        raise DataError(f"{where}: distortion coefficient k4 = {dist['k4']} (a fisheye model) is not supported")
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]), declared, dist or None


def transforms_frames(path: PathLike) -> list[ImportedFrame]:
    """The frames of a ``transforms.json`` as OpenCV camera-to-world frames, sorted by file name."""
    path = Path(path)
    if path.is_dir():
        path = path / "transforms.json"
    try:
        top = json.loads(path.read_text())
    except FileNotFoundError:
        raise DataError(f"{path}: file not found") from None
    except (OSError, ValueError) as err:
        raise DataError(f"{path}: not a readable JSON file ({type(err).__name__}: {err})") from err
    raw = top.get("frames") if isinstance(top, dict) else None
    if not isinstance(raw, list):
        raise DataError(f"{path}: no 'frames' list")
    depth_scale = float(top.get("depth_unit_scale_factor", 1e-3))
    frames = []
    for n, fr in enumerate(raw):
        where = f"{path} frame {n}"
        if "file_path" not in fr or "transform_matrix" not in fr:
            raise DataError(f"{where}: needs 'file_path' and 'transform_matrix'")
        M = np.asarray(fr["transform_matrix"], np.float64)
        if M.shape == (3, 4):
            M = np.vstack([M, [0.0, 0.0, 0.0, 1.0]])
        if M.shape != (4, 4):
            raise DataError(f"{where}: transform_matrix must be 4x4 or 3x4, got shape {M.shape}")
        image = _resolve_image(path.parent, fr["file_path"])
        K, declared, dist = _intrinsics(fr, top, image, where)
        depth = None
        if fr.get("depth_file_path"):
            depth = _resolve_image(path.parent, fr["depth_file_path"])
        frames.append(ImportedFrame(image, M @ GL_TO_CV, K, str(fr["file_path"]), declared, depth,
                                    depth_units_per_m=1.0 / float(fr.get("depth_unit_scale_factor", depth_scale)),
                                    distortion=dist, extra={"undistorted": dist} if dist else {}))
    frames.sort(key=lambda f: f.name)
    return frames


def import_transforms(path: PathLike, out: PathLike, overwrite: bool = False) -> Path:
    """Import a ``transforms.json`` (or the folder holding it) into the scene folder ``out``."""
    path = Path(path)
    frames = transforms_frames(path)
    source = {"format": "transforms.json (nerfstudio / instant-ngp)", "file": str(path),
              "conversions": ["OpenGL camera axes (y up, z backward) converted to OpenCV (y down, z forward)"]}
    return write_imported_scene(out, frames, source, origin=path, overwrite=overwrite)


def write_transforms(path: PathLike, file_paths: list[str], cam_to_world: np.ndarray, K: np.ndarray, size_wh: tuple[int, int],
                     depth_paths: list[str] | None = None) -> None:
    """Write a nerfstudio-style ``transforms.json`` from OpenCV camera-to-world poses (T, 4, 4)."""
    frames = []
    for i, (fp, T) in enumerate(zip(file_paths, cam_to_world)):
        fr: dict[str, Any] = {"file_path": fp, "transform_matrix": (np.asarray(T, np.float64) @ GL_TO_CV).tolist()}
        if depth_paths:
            fr["depth_file_path"] = depth_paths[i]
        frames.append(fr)
    write_json_atomic(path, {"camera_model": "OPENCV", "fl_x": float(K[0, 0]), "fl_y": float(K[1, 1]), "cx": float(K[0, 2]),
                             "cy": float(K[1, 2]), "w": int(size_wh[0]), "h": int(size_wh[1]), "frames": frames})
