"""Reading one scene folder in ScanNet's export layout (ScanNet exports and synthetic scenes).

Layout (see ``shared/formats/scannet.md``)::

    color/<i>.jpg             (H, W, 3) RGB
    depth/<i>.png             (H', W') uint16 depth, millimetres (``depth_scale`` units per metre), 0 = invalid
    label-filt/<i>.png        (H', W') uint16 labels (optional; NYU40 ids for synthetic scenes,
                              ScanNet label ids for ScanNet -- map them with ``label_map``)
    pose/<i>.txt              4x4 camera-to-world, OpenCV camera (x right, y down, z forward), metres
    intrinsic/intrinsic_color.txt, intrinsic_depth.txt   4x4 (or 3x3); top-left 3x3 is K
    intrinsic/color/<i>.txt   optional per-frame K of colour frame i (overrides intrinsic_color.txt)
    <scene>_vh_clean_2.labels.ply / <scene>_vh_clean_2.ply   GT mesh (metres, Z up)

Frames whose pose holds inf / NaN (ScanNet marks lost tracking with -inf)
are skipped and counted in :attr:`SceneFolder.num_invalid_poses`. All bad
input raises :class:`atlas.runtime.io.DataError` naming the file and the problem.
"""

from __future__ import annotations

import io
from functools import cached_property
from pathlib import Path
from typing import Dict, List, Optional, Tuple, Union

import numpy as np

from atlas.runtime.io import DataError, PathLike

COLOR_EXTENSIONS = (".jpg", ".jpeg", ".png")


def read_matrix_file(path: PathLike, shapes: Tuple[Tuple[int, int], ...] = ((4, 4),)) -> np.ndarray:
    """Read a whitespace-separated text matrix (float64) whose shape is one of ``shapes``.

    Raises DataError (naming the file) when it is missing, unreadable, not
    numbers, or of another shape. inf / NaN entries are returned as they are.
    """
    try:
        with open(path, "rb") as f:  # bytes, decoded here: a pose file is read per frame, text mode costs more
            text = f.read().decode("utf-8")
    except FileNotFoundError:
        raise DataError(f"{path}: file not found") from None
    except (OSError, UnicodeDecodeError) as err:
        raise DataError(f"{path}: cannot read ({type(err).__name__}: {err})") from err
    rows = [line.replace(",", " ").split() for line in text.splitlines() if line.strip()]
    try:
        values = [[float(v) for v in row] for row in rows]
    except ValueError:
        raise DataError(f"{path}: expected a matrix of numbers, found non-numeric text") from None
    shape = (len(values), len(values[0]) if values else 0)
    if not values or any(len(r) != shape[1] for r in values) or shape not in shapes:
        lens = [len(r) for r in values]
        want = " or ".join(f"{a}x{b}" for a, b in shapes)
        raise DataError(f"{path}: expected a {want} matrix, found {len(values)} rows with {lens} values")
    return np.array(values, dtype=np.float64)


def _plain_jpeg(data: bytes) -> bool:
    """Whether ``data`` is a baseline or extended sequential JPEG of 3 components without an Adobe colour marker:
    the kind whose RGB decoding is libjpeg's own YCbCr conversion in every reader (walks the marker segments up
    to the frame header)."""
    if data[:2] != b"\xff\xd8":
        return False
    i, n = 2, len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:
            return False
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker == 0xEE:  # APP14 "Adobe": its transform flag decides RGB / YCbCr / CMYK; left to PIL
            return False
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):  # a start-of-frame header
            return marker in (0xC0, 0xC1) and i + 9 < n and data[i + 9] == 3
        i += 2 + int.from_bytes(data[i + 2:i + 4], "big")
    return False


def _decode_jpeg_rgb(data: bytes) -> Optional[np.ndarray]:
    """(H, W, 3) uint8 of a plain JPEG's bytes (:func:`_plain_jpeg`) by torchvision's decoder, faster than PIL's
    (``benchmarks/data_sample.py`` times a sample's frames both ways) and the same bytes (libjpeg's integer IDCT
    and upsampling in both; tested); None for anything else, or when torchvision cannot read it (PIL then
    decodes it, or names the problem)."""
    if not _plain_jpeg(data):
        return None
    try:
        from torchvision.io import ImageReadMode, decode_jpeg
        import torch

        img = decode_jpeg(torch.frombuffer(bytearray(data), dtype=torch.uint8), mode=ImageReadMode.RGB)
    except Exception:  # no torchvision image backend, or a file it refuses
        return None
    return np.ascontiguousarray(img.permute(1, 2, 0).numpy())


def read_image(path: PathLike, mode: Optional[str] = None) -> np.ndarray:
    """Decode an image file fully into a numpy array; DataError when missing or corrupt.

    Args:
        mode: PIL mode to convert to (e.g. ``"RGB"``), or None to keep it. ``"RGB"`` of a plain
            JPEG is decoded by torchvision (the same bytes as PIL's, faster; :func:`_decode_jpeg_rgb`).
    """
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    source: Union[Path, io.BytesIO] = path
    try:
        if mode == "RGB" and path.suffix.lower() in (".jpg", ".jpeg"):
            data = path.read_bytes()  # read once: torchvision decodes a plain JPEG, PIL anything else
            fast = _decode_jpeg_rgb(data)
            if fast is not None:
                return fast
            source = io.BytesIO(data)
        with Image.open(source) as img:
            img.load()
            if mode is not None and img.mode != mode:
                img = img.convert(mode)
            return np.array(img)
    except FileNotFoundError:
        raise DataError(f"{path}: file not found") from None
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as err:
        raise DataError(f"{path}: unreadable or corrupt image ({type(err).__name__}: {err})") from err


def check_principal_point(K: np.ndarray, width: int, height: int) -> bool:
    """Whether K's principal point lies in the central half of a ``width`` x ``height`` image.

    Real cameras have it near the image centre; K written for another image
    size (images resized without rescaling K, or the depth K used for the
    colour images) puts it far off, e.g. (648, 484) on a 640x480 image.
    """
    cx, cy = float(K[0, 2]), float(K[1, 2])
    return 0.25 * width <= cx <= 0.75 * width and 0.25 * height <= cy <= 0.75 * height


def _subfolders(path: Path) -> List[Path]:
    try:
        return sorted(p for p in path.iterdir() if p.is_dir())
    except OSError:
        return []


def _names(folders: List[Path], limit: int = 3) -> str:
    shown = ", ".join(p.name for p in folders[:limit])
    return shown + (f", ... ({len(folders)} in all)" if len(folders) > limit else "")


def wrong_folder_hint(path: PathLike) -> Optional[str]:
    """What ``path`` is when it is not a scene folder but another known layout, and what to run instead.

    Recognised: a raw ScanNet scene (``<name>.sens``), a raw ScanNet ``scans/`` folder or
    the folder above it (scene folders holding ``.sens`` files), and a prepared dataset
    root (several scene folders with ``pose/``). None for anything else.
    """
    path = Path(path)
    if any(path.glob("*.sens")):
        return (f"this is a raw ScanNet scene (.sens file), not a prepared scene folder; prepare it first: "
                f"python prepare_data.py dataset=scannet path={path.parent} scenes=[{path.name}] out=PREPARED, "
                f"then use PREPARED/{path.name}")
    for where in (path, path / "scans"):
        raw = [d for d in _subfolders(where) if (d / f"{d.name}.sens").is_file()]
        if raw:
            return (f"this is a raw ScanNet folder ({where} holds {len(raw)} scene folder(s) with .sens files: "
                    f"{_names(raw)}), not a scene folder; prepare it first: python prepare_data.py dataset=scannet "
                    f"path={path} out=PREPARED, then use one scene, e.g. PREPARED/{raw[0].name}")
    scenes = [d for d in _subfolders(path) if (d / "pose").is_dir()]
    if scenes:
        return (f"this is a dataset folder holding {len(scenes)} scene folder(s) ({_names(scenes)}), not a scene "
                f"folder; pass one scene, e.g. scene={scenes[0]}")
    return None


class SceneFolder:
    """One scene in ScanNet's export layout.

    Args:
        path: the scene folder.
        depth_scale: depth PNG units per metre (1000: millimetres).
        label_map: optional lookup table mapping stored label values to NYU40 ids
            (``label_map[stored]``), e.g. ScanNet label id -> nyu40id.

    Attributes:
        name: folder name.
        frame_ids: ids of the frames with a valid pose, sorted numerically.
        num_invalid_poses: frames skipped because their pose holds inf / NaN.
    """

    def __init__(self, path: PathLike, depth_scale: float = 1000.0, label_map: Optional[np.ndarray] = None) -> None:
        self.path = Path(path)
        self.depth_scale = float(depth_scale)
        if not np.isfinite(self.depth_scale) or self.depth_scale <= 0:
            raise DataError(f"{path}: depth_scale must be a positive number of depth units per metre, got {depth_scale}")
        self.label_map = None if label_map is None else np.asarray(label_map)
        if not self.path.is_dir():
            raise DataError(f"{self.path}: scene folder does not exist")
        self.name = self.path.name
        pose_dir = self.path / "pose"
        if not pose_dir.is_dir():
            hint = wrong_folder_hint(self.path)
            if hint:
                raise DataError(f"{self.path}: {hint}")
            raise DataError(f"{pose_dir}: pose folder does not exist (expected pose/<i>.txt files)")
        ids: List[int] = []
        for p in pose_dir.iterdir():
            if p.suffix == ".txt" and p.stem.isdigit():
                ids.append(int(p.stem))
        ids.sort()
        self._poses: Dict[int, np.ndarray] = {}
        self.num_invalid_poses = 0
        for i in ids:
            pose = read_matrix_file(pose_dir / f"{i}.txt")
            if not np.isfinite(pose).all():
                self.num_invalid_poses += 1
                continue
            self._poses[i] = pose
        self.frame_ids: List[int] = sorted(self._poses)
        if not self.frame_ids:
            why = f"all {len(ids)} poses are invalid (inf/NaN)" if ids else "no pose/<i>.txt files"
            raise DataError(f"{self.path}: scene has no valid frames ({why})")

    def __len__(self) -> int:
        return len(self.frame_ids)

    def __repr__(self) -> str:
        return f"SceneFolder({str(self.path)!r}, frames={len(self.frame_ids)}, invalid_poses={self.num_invalid_poses})"

    # -- intrinsics -------------------------------------------------------
    def _intrinsics(self, which: str) -> np.ndarray:
        path = self.path / "intrinsic" / f"intrinsic_{which}.txt"
        if which == "color" and not path.is_file() and (self.path / "intrinsic" / "color").is_dir():
            path = self.path / "intrinsic" / "color" / f"{self.frame_ids[0]}.txt"  # per-frame intrinsics only
        return self._read_K(path)

    @staticmethod
    def _read_K(path: Path) -> np.ndarray:
        K = read_matrix_file(path, shapes=((4, 4), (3, 3)))[:3, :3]
        if not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise DataError(f"{path}: invalid focal lengths {K[0, 0]}, {K[1, 1]}")
        return K

    @cached_property
    def intrinsics_color(self) -> np.ndarray:
        """K (3, 3) float64 of the colour images (pixels); with per-frame intrinsics, the first frame's."""
        return self._intrinsics("color")

    def color_intrinsics(self, i: int) -> np.ndarray:
        """K (3, 3) float64 of colour frame ``i``: ``intrinsic/color/<i>.txt`` when present, else the shared one."""
        p = self.path / "intrinsic" / "color" / f"{self._check_id(i)}.txt"
        return self._read_K(p) if p.is_file() else self.intrinsics_color

    @cached_property
    def intrinsics_depth(self) -> np.ndarray:
        """K (3, 3) float64 of the depth images (pixels)."""
        return self._intrinsics("depth")

    # -- frames -----------------------------------------------------------
    def _check_id(self, i: int) -> int:
        i = int(i)
        if i not in self._poses:
            raise DataError(f"{self.path}: frame {i} does not exist or has an invalid pose")
        return i

    def color_path(self, i: int) -> Path:
        for ext in COLOR_EXTENSIONS:
            p = self.path / "color" / f"{int(i)}{ext}"
            if p.exists():
                return p
        return self.path / "color" / f"{int(i)}.jpg"

    def read_color(self, i: int) -> np.ndarray:
        """Colour frame ``i``: (H, W, 3) uint8 RGB; DataError when its size disagrees with its intrinsics."""
        p = self.color_path(self._check_id(i))
        img = read_image(p, "RGB")
        K = self.color_intrinsics(i)
        if not check_principal_point(K, img.shape[1], img.shape[0]):
            own = self.path / "intrinsic" / "color" / f"{int(i)}.txt"
            k_file = own if own.is_file() else self.path / "intrinsic" / "intrinsic_color.txt"
            raise DataError(
                f"{p}: image size {img.shape[1]}x{img.shape[0]} disagrees with the intrinsics in {k_file} "
                f"(principal point {K[0, 2]:.1f}, {K[1, 2]:.1f} is not in the central half of the image); "
                f"were the images resized without rescaling K?")
        return img

    def depth_path(self, i: int) -> Path:
        return self.path / "depth" / f"{int(i)}.png"

    def read_depth(self, i: int) -> np.ndarray:
        """Depth frame ``i``: (H, W) float32 metres along the camera z axis, 0 = invalid.

        Raises DataError naming the file when its size differs from the scene's first
        depth frame (:attr:`depth_size`): all depth frames of a scene share one size,
        the one ``intrinsic_depth.txt`` belongs to (the colour images may have another).
        """
        d = self._read_depth_file(self._check_id(i))
        W, H = self.depth_size
        if d.shape != (H, W):
            first = self.depth_path(self.frame_ids[0])
            raise DataError(f"{self.depth_path(i)}: depth image is {d.shape[1]}x{d.shape[0]} but the scene's depth frames "
                            f"are {W}x{H} (as {first}, the size intrinsic_depth.txt is for); all depth frames of a scene "
                            "must have one size")
        return d

    def _read_depth_file(self, i: int) -> np.ndarray:
        p = self.depth_path(i)
        d = read_image(p)
        if d.ndim != 2 or d.dtype.kind not in "ui":
            raise DataError(f"{p}: expected a single-channel 16-bit depth PNG, got shape {d.shape} dtype {d.dtype}")
        if d.dtype.kind == "i" and d.size and d.min() < 0:
            raise DataError(f"{p}: negative depth values (min {d.min()}); depth must be >= 0, with 0 = invalid")
        return (d.astype(np.float32) / np.float32(self.depth_scale)).astype(np.float32)

    @property
    def has_labels(self) -> bool:
        return (self.path / "label-filt").is_dir()

    def read_label(self, i: int) -> np.ndarray:
        """Label frame ``i``: (H, W) int64 (NYU40 ids for synthetic scenes; mapped by ``label_map`` if given)."""
        p = self.path / "label-filt" / f"{self._check_id(i)}.png"
        lab = read_image(p)
        if lab.ndim != 2:
            raise DataError(f"{p}: expected a single-channel label PNG, got shape {lab.shape}")
        lab = lab.astype(np.int64)
        if self.label_map is not None:
            inside = lab < len(self.label_map)
            lab = np.where(inside, self.label_map[np.minimum(lab, len(self.label_map) - 1)], 0).astype(np.int64)
        return lab

    def read_pose(self, i: int) -> np.ndarray:
        """Camera-to-world (4, 4) float64 of frame ``i`` (OpenCV camera, metres)."""
        return self._poses[self._check_id(i)].copy()

    def poses(self) -> np.ndarray:
        """All valid camera-to-world poses (T, 4, 4), in :attr:`frame_ids` order."""
        return np.stack([self._poses[i] for i in self.frame_ids])

    # -- sizes and mesh ---------------------------------------------------
    @cached_property
    def color_size(self) -> Tuple[int, int]:
        """(width, height) of the first colour frame."""
        from PIL import Image

        p = self.color_path(self.frame_ids[0])
        try:
            with Image.open(p) as img:
                return tuple(img.size)  # type: ignore[return-value]
        except (OSError, ValueError) as err:
            raise DataError(f"{p}: unreadable or corrupt image ({type(err).__name__}: {err})") from err

    @cached_property
    def depth_size(self) -> Tuple[int, int]:
        """(width, height) of the first depth frame."""
        d = self._read_depth_file(self.frame_ids[0])
        return (int(d.shape[1]), int(d.shape[0]))

    @property
    def gt_mesh_path(self) -> Optional[Path]:
        """The GT mesh: ``<name>_vh_clean_2.labels.ply``, else ``<name>_vh_clean_2.ply``, else None."""
        for suffix in ("_vh_clean_2.labels.ply", "_vh_clean_2.ply"):
            p = self.path / f"{self.name}{suffix}"
            if p.is_file():
                return p
        for pattern in ("*_vh_clean_2.labels.ply", "*_vh_clean_2.ply"):
            found = sorted(self.path.glob(pattern))
            if found:
                return found[0]
        return None
