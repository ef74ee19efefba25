"""The frames of a raw ScanNet scene, from its ``.sens`` stream or from the exported layout.

:func:`open_source` picks the source of a raw scene folder; both kinds give the
colour / depth intrinsics and extrinsics, the depth scale, the poses of every
frame and :class:`RawFrame` s with the colour already resized.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from atlas.runtime.io import DataError
from atlas.data.scene import check_principal_point, read_image, read_matrix_file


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


class SensSource:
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


class ExportSource:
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
        return SensSource(sens)
    if (raw_dir / "pose").is_dir():
        return ExportSource(raw_dir)
    raise DataError(f"{raw_dir}: neither {name}.sens nor an exported pose/ folder")
