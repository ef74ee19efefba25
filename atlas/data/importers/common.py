"""Writing an imported scene in the custom folder format (see :mod:`atlas.data.importers`)."""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from atlas.geometry.projection import GL_TO_CV  # noqa: F401  (one definition; the importers read it from here)
from atlas.runtime.io import (
    DataError,
    PathLike,
    write_bytes_atomic,
    write_json_atomic,
    write_text_atomic,
)


@dataclass
class ImportedFrame:
    """One frame to write.

    Attributes:
        image_path: the source image (jpg / png).
        cam_to_world: (4, 4) camera-to-world, OpenCV camera axes, in the source's world units.
        K: (3, 3) intrinsics of the image, pixels.
        name: the source's name of the frame (recorded in ``import.json``).
        size_wh: (width, height) the intrinsics were given for, or None when the source does not say.
        depth_path: optional single-channel depth image.
        depth_units_per_m: depth value per metre of ``depth_path`` (1000: millimetres).
    """

    image_path: Path
    cam_to_world: np.ndarray
    K: np.ndarray
    name: str
    size_wh: tuple[int, int] | None = None
    depth_path: Path | None = None
    depth_units_per_m: float = 1000.0
    extra: dict[str, Any] = field(default_factory=dict)
    distortion: dict[str, float] | None = None


#: distortion coefficients understood by :func:`distort_normalized` (OpenCV's names)
DISTORTION_KEYS = ("k1", "k2", "k3", "k4", "k5", "k6", "p1", "p2")


def distort_normalized(x: np.ndarray, y: np.ndarray, d: dict[str, float]) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's lens model on normalised camera coordinates (x = X/Z, y = Y/Z).

    Radial ``(1 + k1 r^2 + k2 r^4 + k3 r^6) / (1 + k4 r^2 + k5 r^4 + k6 r^6)`` and
    tangential ``p1, p2`` terms (missing coefficients are 0); COLMAP's
    SIMPLE_RADIAL, RADIAL, OPENCV and FULL_OPENCV are special cases.
    """
    k = {key: float(d.get(key, 0.0)) for key in DISTORTION_KEYS}
    r2 = x * x + y * y
    radial = (1 + r2 * (k["k1"] + r2 * (k["k2"] + r2 * k["k3"]))) / (1 + r2 * (k["k4"] + r2 * (k["k5"] + r2 * k["k6"])))
    xd = x * radial + 2 * k["p1"] * x * y + k["p2"] * (r2 + 2 * x * x)
    yd = y * radial + k["p1"] * (r2 + 2 * y * y) + 2 * k["p2"] * x * y
    return xd, yd


def undistort_image(image: np.ndarray, K: np.ndarray, d: dict[str, float]) -> np.ndarray:
    """The pinhole image (same size, same K) of a distorted (H, W, C) uint8 image.

    Every output pixel (u, v) looks up the distorted image at
    ``K distort(K^-1 (u, v, 1))`` with bilinear interpolation; pixels that fall
    outside it are black.
    """
    from scipy.ndimage import map_coordinates

    H, W = image.shape[:2]
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    xd, yd = distort_normalized((u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], d)
    us, vs = K[0, 0] * xd + K[0, 2], K[1, 1] * yd + K[1, 2]
    img = image.reshape(H, W, -1)
    out = np.stack([map_coordinates(img[..., c].astype(np.float32), [vs, us], order=1, mode="constant", cval=0.0)
                    for c in range(img.shape[2])], -1)
    return np.clip(np.round(out), 0, 255).astype(np.uint8).reshape(image.shape)


def fmt_matrix(M: np.ndarray) -> str:
    """Rows of a matrix, space separated, with enough digits to round-trip float64."""
    return "".join(" ".join(repr(float(v)) for v in row) + "\n" for row in np.asarray(M, np.float64))


def _image_size(path: Path) -> tuple[int, int]:
    from PIL import Image

    try:
        with Image.open(path) as im:
            return int(im.size[0]), int(im.size[1])
    except FileNotFoundError:
        raise DataError(f"{path}: image not found") from None
    except Exception as err:
        raise DataError(f"{path}: unreadable or corrupt image ({type(err).__name__}: {err})") from err


def check_intrinsics(path: Path, K: np.ndarray, size_wh: tuple[int, int], declared: tuple[int, int] | None) -> None:
    """DataError naming ``path`` when the image size disagrees with the intrinsics it comes with."""
    w, h = size_wh
    if declared is not None and tuple(int(v) for v in declared) != (w, h):
        raise DataError(f"{path}: image is {w}x{h} but its camera says {declared[0]}x{declared[1]}; "
                        "import the images the intrinsics were estimated on (or rescale the camera)")
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if not np.isfinite(K).all() or fx <= 0 or fy <= 0:
        raise DataError(f"{path}: invalid intrinsics fx={fx}, fy={fy}")
    if not (0 < cx < w and 0 < cy < h):
        raise DataError(f"{path}: principal point ({cx:.1f}, {cy:.1f}) lies outside the {w}x{h} image: "
                        "the intrinsics belong to an image of another size")


def write_imported_scene(out_dir: PathLike, frames: list[ImportedFrame], source: dict[str, Any], origin: PathLike,
                         overwrite: bool = False) -> Path:
    """Write ``frames`` as a scene folder at ``out_dir`` (atomically, see the package docstring).

    Args:
        out_dir: the scene folder to create.
        frames: the frames, in the order they get ids 0, 1, ...
        source: what to record in ``import.json`` (format, files, conversions).
        origin: the source file or folder, named in error messages.
        overwrite: replace an existing ``out_dir``.

    Raises:
        DataError: empty scene, missing / corrupt image or depth, an image size
            that disagrees with its intrinsics, or an existing ``out_dir``.
    """
    out = Path(out_dir)
    if not frames:
        raise DataError(f"{origin}: empty scene (no registered images)")
    if out.exists() and not overwrite and (not out.is_dir() or any(out.iterdir())):
        raise DataError(f"{out}: already exists (pass overwrite=true to replace it)")
    sizes = [_image_size(f.image_path) for f in frames]
    for f, s in zip(frames, sizes):
        check_intrinsics(f.image_path, f.K, s, f.size_wh)
    stage = out.parent / f".{out.name}.partial-{os.getpid()}"
    if stage.exists():
        shutil.rmtree(stage)
    try:
        (stage / "color").mkdir(parents=True)
        (stage / "pose").mkdir()
        (stage / "intrinsic").mkdir()
        shared = all(np.allclose(f.K, frames[0].K, rtol=0, atol=1e-9) for f in frames) and len(set(sizes)) == 1
        if shared:
            write_text_atomic(stage / "intrinsic" / "intrinsic_color.txt", fmt_matrix(_k4(frames[0].K)))
        record_frames = []
        depth_K = None
        for i, f in enumerate(frames):
            ext = f.image_path.suffix.lower()
            if f.distortion:
                from PIL import Image

                from atlas.data.scene import read_image

                flat = undistort_image(read_image(f.image_path, "RGB"), f.K, f.distortion)
                Image.fromarray(flat).save(stage / "color" / f"{i}.png")
            elif ext in (".jpg", ".jpeg", ".png"):
                shutil.copyfile(f.image_path, stage / "color" / f"{i}{'.jpg' if ext == '.jpeg' else ext}")
            else:
                from PIL import Image

                with Image.open(f.image_path) as im:
                    im.convert("RGB").save(stage / "color" / f"{i}.png")
            write_text_atomic(stage / "pose" / f"{i}.txt", fmt_matrix(f.cam_to_world))
            if not shared:
                write_text_atomic(stage / "intrinsic" / "color" / f"{i}.txt", fmt_matrix(_k4(f.K)))
            if f.depth_path is not None:
                depth_K = _write_depth(stage, i, f, sizes[i], depth_K)
            record_frames.append({"id": i, "name": f.name, **f.extra})
        write_json_atomic(stage / "import.json", {**source, "num_frames": len(frames), "frames": record_frames})
        old = out.parent / f".{out.name}.old-{os.getpid()}"
        if out.exists():
            os.replace(out, old)
        os.replace(stage, out)
        shutil.rmtree(old, ignore_errors=True)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    return out


def _k4(K: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = np.asarray(K, np.float64)[:3, :3]
    return out


def _write_depth(stage: Path, i: int, f: ImportedFrame, image_wh: tuple[int, int], depth_K: np.ndarray | None) -> np.ndarray:
    """Write depth/<i>.png (uint16 mm) and, once, intrinsic_depth.txt (K scaled to the depth size)."""
    import io

    from PIL import Image

    from atlas.geometry.projection import resize_intrinsics
    from atlas.data.scene import read_image

    assert f.depth_path is not None
    d = read_image(f.depth_path)
    if d.ndim != 2:
        raise DataError(f"{f.depth_path}: expected a single-channel depth image, got shape {d.shape}")
    mm = np.clip(np.round(d.astype(np.float64) * (1000.0 / float(f.depth_units_per_m))), 0, 65535).astype(np.uint16)
    mm[~np.isfinite(d)] = 0
    buf = io.BytesIO()
    Image.fromarray(mm).save(buf, format="PNG")
    write_bytes_atomic(stage / "depth" / f"{i}.png", buf.getvalue())
    K = resize_intrinsics(f.K, image_wh, (d.shape[1], d.shape[0]))  # depth of another size than the image
    if depth_K is None:
        write_text_atomic(stage / "intrinsic" / "intrinsic_depth.txt", fmt_matrix(_k4(K)))
        return K
    if not np.allclose(K, depth_K, atol=1e-6):
        raise DataError(f"{f.depth_path}: depth intrinsics differ between frames (only one depth camera is supported)")
    return depth_K
