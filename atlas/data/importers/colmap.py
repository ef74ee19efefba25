"""COLMAP sparse models (text ``cameras.txt`` / ``images.txt`` or binary ``.bin``) -> custom scene folder.

COLMAP stores world-to-camera poses ``x_cam = R(q) x_world + t`` with the
quaternion ``q = (qw, qx, qy, qz)`` and OpenCV camera axes; the importer
inverts them to camera-to-world. Pinhole cameras (PINHOLE, SIMPLE_PINHOLE)
are taken as they are, as are SIMPLE_RADIAL, RADIAL, OPENCV and FULL_OPENCV
with zero distortion (a model written by ``colmap image_undistorter``); with
non-zero distortion their images are undistorted to the pinhole camera of the
same K (:func:`~atlas.data.importers.common.undistort_image`). Fisheye and
FOV cameras are refused with the reason. The
world frame of COLMAP is arbitrary (no metric scale, no gravity): run the
pose-convention checker with ``fix=gravity,scale`` afterwards.
"""

from __future__ import annotations

import struct
from pathlib import Path
from typing import Any

import numpy as np

from atlas.runtime.io import DataError, PathLike, write_bytes_atomic, write_text_atomic
from atlas.data.importers.common import ImportedFrame, write_imported_scene

#: model id -> (name, number of parameters)
CAMERA_MODELS = {
    0: ("SIMPLE_PINHOLE", 3), 1: ("PINHOLE", 4), 2: ("SIMPLE_RADIAL", 4), 3: ("RADIAL", 5), 4: ("OPENCV", 8),
    5: ("OPENCV_FISHEYE", 8), 6: ("FULL_OPENCV", 12), 7: ("FOV", 5), 8: ("SIMPLE_RADIAL_FISHEYE", 4),
    9: ("RADIAL_FISHEYE", 5), 10: ("THIN_PRISM_FISHEYE", 12),
}
MODEL_IDS = {name: (i, n) for i, (name, n) in CAMERA_MODELS.items()}


def quaternion_to_rotation(q: np.ndarray) -> np.ndarray:
    """Rotation (3, 3) of a unit quaternion ``(w, x, y, z)`` (Hamilton convention, normalised first)."""
    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def rotation_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Unit quaternion ``(w, x, y, z)`` with w >= 0 of a rotation matrix (3, 3)."""
    R = np.asarray(R, np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(max(1.0 + R[i, i] - R[j, j] - R[k, k], 1e-300))
        q = [0.0, 0.0, 0.0, 0.0]
        q[0] = (R[k, j] - R[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (R[j, i] + R[i, j]) / s
        q[1 + k] = (R[k, i] + R[i, k]) / s
    q = np.array(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


#: names of the distortion parameters of each supported model, in COLMAP's order after the pinhole ones
_DISTORTION_NAMES = {"SIMPLE_PINHOLE": (), "PINHOLE": (), "SIMPLE_RADIAL": ("k1",), "RADIAL": ("k1", "k2"),
                     "OPENCV": ("k1", "k2", "p1", "p2"), "FULL_OPENCV": ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")}


def camera_matrix(model: str, params: np.ndarray, where: str, undistort: bool = True) -> tuple[np.ndarray, dict[str, float] | None]:
    """``(K (3, 3), distortion or None)`` of a COLMAP camera.

    Non-zero distortion is returned for the importer to undistort the images
    (``undistort=True``) or refused; fisheye and FOV models are refused.
    """
    p = np.asarray(params, np.float64)
    if model not in _DISTORTION_NAMES:
        raise DataError(f"{where}: camera model {model} is not supported (fisheye / FOV); undistort the images with "
                        "`colmap image_undistorter` and import the undistorted model")
    if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
        fx = fy = p[0]
        cx, cy = p[1:3]
        rest = p[3:]
    else:
        fx, fy, cx, cy = p[:4]
        rest = p[4:]
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    if not np.any(np.abs(rest) > 1e-12):
        return K, None
    if not undistort:
        raise DataError(f"{where}: camera model {model} has non-zero distortion {rest.tolist()}; undistort the images "
                        "with `colmap image_undistorter` and import the undistorted model (PINHOLE), or pass undistort=true")
    return K, dict(zip(_DISTORTION_NAMES[model], (float(v) for v in rest)))


# ---------------------------------------------------------------------------
# reading
# ---------------------------------------------------------------------------
def _data_lines(path: Path) -> list[str]:
    try:
        return [ln.rstrip("\n") for ln in path.read_text().splitlines() if not ln.startswith("#")]
    except OSError as err:
        raise DataError(f"{path}: cannot read ({err})") from err


def _read_cameras_text(path: Path) -> dict[int, dict[str, Any]]:
    cams = {}
    for n, line in enumerate(_data_lines(path), 1):
        parts = line.split()
        if not parts:
            continue
        try:
            cid, model, w, h = int(parts[0]), parts[1], int(parts[2]), int(parts[3])
            params = np.array([float(v) for v in parts[4:]])
        except (ValueError, IndexError):
            raise DataError(f"{path}: malformed camera line {line!r}") from None
        if model not in MODEL_IDS:
            raise DataError(f"{path}: unknown camera model {model!r}")
        if len(params) != MODEL_IDS[model][1]:
            raise DataError(f"{path}: camera {cid} ({model}) has {len(params)} parameters, expected {MODEL_IDS[model][1]}")
        cams[cid] = {"model": model, "width": w, "height": h, "params": params}
    return cams


def _read_images_text(path: Path) -> dict[int, dict[str, Any]]:
    lines = _data_lines(path)
    images = {}
    j = 0
    while j < len(lines):
        if not lines[j].strip():
            j += 1
            continue
        parts = lines[j].split()
        try:
            iid = int(parts[0])
            q = np.array([float(v) for v in parts[1:5]])
            t = np.array([float(v) for v in parts[5:8]])
            cid = int(parts[8])
            name = " ".join(parts[9:])
        except (ValueError, IndexError):
            raise DataError(f"{path}: malformed image line {lines[j]!r}") from None
        if not name:
            raise DataError(f"{path}: image {iid} has no file name")
        images[iid] = {"q": q, "t": t, "camera_id": cid, "name": name}
        j += 2  # the POINTS2D line follows (possibly empty)
    return images


class _Reader:
    def __init__(self, path: Path) -> None:
        self.path = path
        self.data = path.read_bytes()
        self.pos = 0

    def take(self, fmt: str) -> tuple:
        size = struct.calcsize(fmt)
        if self.pos + size > len(self.data):
            raise DataError(f"{self.path}: truncated file (needs {size} bytes at offset {self.pos}, size {len(self.data)})")
        out = struct.unpack_from(fmt, self.data, self.pos)
        self.pos += size
        return out

    def cstring(self) -> str:
        end = self.data.find(b"\x00", self.pos)
        if end < 0:
            raise DataError(f"{self.path}: truncated file (unterminated image name at offset {self.pos})")
        s = self.data[self.pos:end].decode("utf-8", "replace")
        self.pos = end + 1
        return s


def _read_cameras_bin(path: Path) -> dict[int, dict[str, Any]]:
    r = _Reader(path)
    cams = {}
    for _ in range(r.take("<Q")[0]):
        cid, mid, w, h = r.take("<iiQQ")
        if mid not in CAMERA_MODELS:
            raise DataError(f"{path}: unknown camera model id {mid}")
        name, n = CAMERA_MODELS[mid]
        cams[cid] = {"model": name, "width": int(w), "height": int(h), "params": np.array(r.take(f"<{n}d"))}
    return cams


def _read_images_bin(path: Path) -> dict[int, dict[str, Any]]:
    r = _Reader(path)
    images = {}
    for _ in range(r.take("<Q")[0]):
        iid, qw, qx, qy, qz, tx, ty, tz, cid = r.take("<i7di")
        name = r.cstring()
        (npts,) = r.take("<Q")
        if r.pos + 24 * npts > len(r.data):
            raise DataError(f"{path}: truncated file (image {iid} lists {npts} points beyond the end)")
        r.pos += 24 * npts
        images[iid] = {"q": np.array([qw, qx, qy, qz]), "t": np.array([tx, ty, tz]), "camera_id": cid, "name": name}
    return images


def find_model_dir(path: PathLike) -> Path:
    """The folder holding ``cameras.{txt,bin}``: ``path``, ``path/sparse/0`` or ``path/sparse``."""
    path = Path(path)
    for d in (path, path / "sparse" / "0", path / "sparse"):
        if (d / "cameras.txt").is_file() or (d / "cameras.bin").is_file():
            return d
    raise DataError(f"{path}: no COLMAP model (cameras.txt / cameras.bin) here or in sparse/0, sparse/")


def read_colmap_model(model_dir: PathLike) -> tuple[dict[int, dict[str, Any]], dict[int, dict[str, Any]], str]:
    """``(cameras, images, "text" | "binary")`` of a model folder; the text form is preferred when both exist."""
    d = Path(model_dir)
    if (d / "cameras.txt").is_file() and (d / "images.txt").is_file():
        return _read_cameras_text(d / "cameras.txt"), _read_images_text(d / "images.txt"), "text"
    if (d / "cameras.bin").is_file() and (d / "images.bin").is_file():
        return _read_cameras_bin(d / "cameras.bin"), _read_images_bin(d / "images.bin"), "binary"
    raise DataError(f"{d}: needs cameras.txt + images.txt or cameras.bin + images.bin")


def colmap_frames(model_dir: PathLike, image_dir: PathLike, undistort: bool = True) -> tuple[list[ImportedFrame], str]:
    """The model's images as camera-to-world frames (sorted by image name) and the model's form."""
    model_dir, image_dir = Path(model_dir), Path(image_dir)
    cams, images, form = read_colmap_model(model_dir)
    cam_file = model_dir / ("cameras.txt" if form == "text" else "cameras.bin")
    frames = []
    for iid, im in sorted(images.items(), key=lambda kv: kv[1]["name"]):
        cam = cams.get(im["camera_id"])
        if cam is None:
            raise DataError(f"{model_dir}: image {im['name']!r} refers to camera {im['camera_id']}, which is not in {cam_file.name}")
        K, dist = camera_matrix(cam["model"], cam["params"], f"{cam_file} camera {im['camera_id']}", undistort)
        R = quaternion_to_rotation(im["q"])
        c2w = np.eye(4)
        c2w[:3, :3] = R.T
        c2w[:3, 3] = -R.T @ im["t"]
        frames.append(ImportedFrame(image_dir / im["name"], c2w, K, im["name"], (cam["width"], cam["height"]),
                                    extra={"colmap_image_id": int(iid), "colmap_camera_id": int(im["camera_id"]),
                                           **({"undistorted": dist} if dist else {})}, distortion=dist))
    return frames, form


def import_colmap(path: PathLike, out: PathLike, images: PathLike | None = None, overwrite: bool = False,
                  undistort: bool = True) -> Path:
    """Import a COLMAP project (or model folder) into the scene folder ``out``.

    Args:
        path: the COLMAP project (with ``sparse/0``) or the model folder itself.
        out: the scene folder to write.
        images: the image folder (default: ``path/images``, else the model's parent's ``images``).
        undistort: images of cameras with lens distortion (SIMPLE_RADIAL, RADIAL, OPENCV,
            FULL_OPENCV) are resampled to the pinhole camera of the same K (written as PNG);
            with False such cameras are refused.
    """
    path = Path(path)
    model_dir = find_model_dir(path)
    if images is None:
        for cand in (path / "images", model_dir.parent / "images", model_dir.parent.parent / "images"):
            if cand.is_dir():
                images = cand
                break
        else:
            raise DataError(f"{path}: no images/ folder found; pass images=DIR")
    frames, form = colmap_frames(model_dir, images, undistort)
    source = {"format": f"colmap ({form})", "model": str(model_dir), "images": str(images),
              "conversions": ["world-to-camera inverted to camera-to-world"]}
    return write_imported_scene(out, frames, source, origin=model_dir, overwrite=overwrite)


# ---------------------------------------------------------------------------
# writing (tests, exports)
# ---------------------------------------------------------------------------
def write_colmap_model(model_dir: PathLike, names: list[str], cam_to_world: np.ndarray, K: np.ndarray, size_wh: tuple[int, int],
                       binary: bool = False) -> None:
    """Write a one-camera PINHOLE COLMAP model (no 3D points) of camera-to-world poses (T, 4, 4)."""
    d = Path(model_dir)
    fx, fy, cx, cy = (float(v) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
    w2c = [np.linalg.inv(np.asarray(T, np.float64)) for T in cam_to_world]
    if not binary:
        write_text_atomic(d / "cameras.txt", "# Camera list\n"
                          f"1 PINHOLE {size_wh[0]} {size_wh[1]} {fx!r} {fy!r} {cx!r} {cy!r}\n")
        lines = ["# Image list with two lines of data per image"]
        for i, (name, M) in enumerate(zip(names, w2c), 1):
            q = rotation_to_quaternion(M[:3, :3])
            lines.append(" ".join([str(i), *(repr(float(v)) for v in q), *(repr(float(v)) for v in M[:3, 3]), "1", name]))
            lines.append("")
        write_text_atomic(d / "images.txt", "\n".join(lines) + "\n")
        write_text_atomic(d / "points3D.txt", "# 3D point list\n")
        return
    write_bytes_atomic(d / "cameras.bin", struct.pack("<QiiQQ4d", 1, 1, 1, size_wh[0], size_wh[1], fx, fy, cx, cy))
    chunks = [struct.pack("<Q", len(names))]
    for i, (name, M) in enumerate(zip(names, w2c), 1):
        q = rotation_to_quaternion(M[:3, :3])
        chunks.append(struct.pack("<i7di", i, *q, *M[:3, 3], 1) + name.encode() + b"\x00" + struct.pack("<Q", 0))
    write_bytes_atomic(d / "images.bin", b"".join(chunks))
    write_bytes_atomic(d / "points3D.bin", struct.pack("<Q", 0))
