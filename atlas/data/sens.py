"""ScanNet ``.sens`` RGB-D streams: a streaming reader and a writer.

Layout (little-endian; ``shared/formats/scannet.md``)::

    header  version uint32 (= 4), sensor-name length uint64 + bytes,
            intrinsic_color, extrinsic_color, intrinsic_depth, extrinsic_depth
            (each 16 float32, row-major 4x4), colour compression int32
            (0 raw RGB, 1 png, 2 jpeg), depth compression int32 (0 raw uint16,
            1 zlib uint16), colour width / height, depth width / height (uint32),
            depth shift float32 (units per metre, 1000 = millimetres), frames uint64
    frame   camera_to_world 16 float32 (row-major 4x4, OpenCV camera axes, metres;
            -inf where tracking was lost), timestamp colour / depth uint64,
            colour bytes / depth bytes uint64, then the colour and depth bytes

:class:`SensFile` reads the header, then indexes every frame by seeking past
its payload, so a truncated or inconsistent file is reported (naming the file
and the frame) before anything is decoded or written. :func:`write_sens`
writes the same layout atomically; the tests build ``.sens`` files with it.
"""

from __future__ import annotations

import io
import struct
import zlib
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

import numpy as np

from atlas.runtime.io import DataError, PathLike, atomic_path

SENS_VERSION = 4
COLOR_COMPRESSION = {"unknown": -1, "raw": 0, "png": 1, "jpeg": 2}
DEPTH_COMPRESSION = {"unknown": -1, "raw": 0, "zlib": 1, "occi": 2}
_FRAME_HEAD = struct.Struct("<16f4Q")  # pose, ts colour, ts depth, colour size, depth size
#: a frame's payload larger than this is treated as corruption, not data
_MAX_PAYLOAD = 1 << 30


@dataclass
class SensHeader:
    """The header of a ``.sens`` file. Matrices are (4, 4) float64 (stored as float32)."""

    sensor_name: str
    intrinsic_color: np.ndarray
    extrinsic_color: np.ndarray
    intrinsic_depth: np.ndarray
    extrinsic_depth: np.ndarray
    color_compression: int
    depth_compression: int
    color_width: int
    color_height: int
    depth_width: int
    depth_height: int
    depth_shift: float
    num_frames: int
    version: int = SENS_VERSION


@dataclass
class SensFrame:
    """One RGB-D frame: compressed payloads plus pose and timestamps.

    ``cam_to_world`` is (4, 4) float64 (float32 in the file), OpenCV camera,
    metres; it holds non-finite values for frames without tracking.
    """

    cam_to_world: np.ndarray
    timestamp_color: int
    timestamp_depth: int
    color_bytes: bytes
    depth_bytes: bytes
    header: SensHeader | None = field(default=None, repr=False)
    source: str = field(default="", repr=False)
    index: int = -1

    def _where(self) -> str:
        return f"{self.source}: frame {self.index}"

    def decode_color(self) -> np.ndarray:
        """The colour image (color_height, color_width, 3) uint8 RGB."""
        h = self.header
        if h is None:
            raise ValueError("SensFrame without a header cannot be decoded")
        if h.color_compression == COLOR_COMPRESSION["raw"]:
            want = h.color_width * h.color_height * 3
            if len(self.color_bytes) != want:
                raise DataError(f"{self._where()}: raw colour holds {len(self.color_bytes)} bytes, expected {want}")
            img = np.frombuffer(self.color_bytes, np.uint8).reshape(h.color_height, h.color_width, 3).copy()
        elif h.color_compression in (COLOR_COMPRESSION["png"], COLOR_COMPRESSION["jpeg"]):
            from PIL import Image

            try:
                with Image.open(io.BytesIO(self.color_bytes)) as im:
                    im.load()
                    img = np.array(im.convert("RGB"))
            except Exception as err:
                raise DataError(f"{self._where()}: colour image does not decode ({type(err).__name__}: {err})") from err
        else:
            raise DataError(f"{self.source}: unsupported colour compression {h.color_compression}")
        if img.shape[:2] != (h.color_height, h.color_width):
            raise DataError(f"{self._where()}: colour image is {img.shape[1]}x{img.shape[0]}, "
                            f"the header says {h.color_width}x{h.color_height}")
        return img

    def decode_depth_raw(self) -> np.ndarray:
        """The depth image (depth_height, depth_width) uint16 in file units (``depth_shift`` per metre)."""
        h = self.header
        if h is None:
            raise ValueError("SensFrame without a header cannot be decoded")
        if h.depth_compression == DEPTH_COMPRESSION["zlib"]:
            try:
                raw = zlib.decompress(self.depth_bytes)
            except zlib.error as err:
                raise DataError(f"{self._where()}: depth does not decompress (zlib: {err})") from err
        elif h.depth_compression == DEPTH_COMPRESSION["raw"]:
            raw = self.depth_bytes
        else:
            raise DataError(f"{self.source}: unsupported depth compression {h.depth_compression} "
                            "(only raw and zlib uint16 are read)")
        want = h.depth_width * h.depth_height * 2
        if len(raw) != want:
            raise DataError(f"{self._where()}: depth holds {len(raw)} bytes, expected {want} "
                            f"({h.depth_width}x{h.depth_height} uint16)")
        return np.frombuffer(raw, "<u2").reshape(h.depth_height, h.depth_width).copy()

    def decode_depth(self) -> np.ndarray:
        """Depth (depth_height, depth_width) float32 metres along the camera z axis, 0 = invalid."""
        assert self.header is not None
        return (self.decode_depth_raw().astype(np.float32) / np.float32(self.header.depth_shift)).astype(np.float32)


def _read_exact(f: BinaryIO, n: int, path: Path, what: str) -> bytes:
    data = f.read(n)
    if len(data) != n:
        raise DataError(f"{path}: truncated file: {what} needs {n} bytes at offset {f.tell() - len(data)}, "
                        f"only {len(data)} remain")
    return data


def _mat(values: Sequence[float]) -> np.ndarray:
    return np.asarray(values, np.float64).reshape(4, 4)


class SensFile:
    """A ``.sens`` file opened for reading.

    The constructor parses the header and indexes every frame (offsets only),
    raising :class:`DataError` naming the file when it is truncated, has an
    unknown version or compression, or sizes that make no sense. Frames are
    then read one at a time (:meth:`frame`, :meth:`frames`), so memory does not
    depend on the length of the stream.
    """

    def __init__(self, path: PathLike) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise DataError(f"{self.path}: .sens file not found")
        self._offsets: list[int] = []
        self._sizes: list[tuple] = []
        with open(self.path, "rb") as f:
            self.header = self._read_header(f)
            self.file_size = self.path.stat().st_size
            self._index(f)

    def _read_header(self, f: BinaryIO) -> SensHeader:
        p = self.path
        (version,) = struct.unpack("<I", _read_exact(f, 4, p, "the version"))
        if version != SENS_VERSION:
            raise DataError(f"{p}: not a ScanNet .sens file of version {SENS_VERSION} (found version {version})")
        (name_len,) = struct.unpack("<Q", _read_exact(f, 8, p, "the sensor-name length"))
        if name_len > 4096:
            raise DataError(f"{p}: sensor-name length {name_len} is implausible (corrupt header)")
        name = _read_exact(f, name_len, p, "the sensor name").decode("utf-8", "replace")
        mats = struct.unpack("<64f", _read_exact(f, 256, p, "the intrinsics and extrinsics"))
        cc, dc = struct.unpack("<ii", _read_exact(f, 8, p, "the compression types"))
        cw, ch, dw, dh = struct.unpack("<4I", _read_exact(f, 16, p, "the image sizes"))
        (shift,) = struct.unpack("<f", _read_exact(f, 4, p, "the depth shift"))
        (n,) = struct.unpack("<Q", _read_exact(f, 8, p, "the frame count"))
        if cc not in (0, 1, 2):
            raise DataError(f"{p}: unsupported colour compression {cc} (0 raw, 1 png, 2 jpeg are read)")
        if dc not in (0, 1):
            raise DataError(f"{p}: unsupported depth compression {dc} (0 raw, 1 zlib are read)")
        if min(cw, ch, dw, dh) == 0 or max(cw, ch, dw, dh) > 1 << 15:
            raise DataError(f"{p}: implausible image sizes colour {cw}x{ch}, depth {dw}x{dh}")
        if not np.isfinite(shift) or shift <= 0:
            raise DataError(f"{p}: depth shift must be positive, found {shift}")
        return SensHeader(name, _mat(mats[0:16]), _mat(mats[16:32]), _mat(mats[32:48]), _mat(mats[48:64]),
                          cc, dc, cw, ch, dw, dh, float(shift), int(n), version)

    def _index(self, f: BinaryIO) -> None:
        pos = f.tell()
        n = self.header.num_frames
        for i in range(n):
            if pos + _FRAME_HEAD.size > self.file_size:
                raise DataError(f"{self.path}: truncated file: frame {i} of {n} starts at byte {pos}, "
                                f"the file ends at {self.file_size}")
            f.seek(pos)
            head = _FRAME_HEAD.unpack(f.read(_FRAME_HEAD.size))
            cs, ds = int(head[18]), int(head[19])
            if cs > _MAX_PAYLOAD or ds > _MAX_PAYLOAD:
                raise DataError(f"{self.path}: frame {i} of {n} declares {cs} colour / {ds} depth bytes (corrupt)")
            end = pos + _FRAME_HEAD.size + cs + ds
            if end > self.file_size:
                raise DataError(f"{self.path}: truncated file: frame {i} of {n} needs bytes up to {end}, "
                                f"the file ends at {self.file_size}")
            self._offsets.append(pos)
            self._sizes.append((cs, ds))
            pos = end

    def __len__(self) -> int:
        return self.header.num_frames

    def __repr__(self) -> str:
        h = self.header
        return (f"SensFile({str(self.path)!r}, frames={h.num_frames}, colour {h.color_width}x{h.color_height}, "
                f"depth {h.depth_width}x{h.depth_height})")

    def _frame_at(self, f: BinaryIO, i: int) -> SensFrame:
        f.seek(self._offsets[i])
        head = _FRAME_HEAD.unpack(_read_exact(f, _FRAME_HEAD.size, self.path, f"frame {i}"))
        cs, ds = self._sizes[i]
        color = _read_exact(f, cs, self.path, f"frame {i} colour")
        depth = _read_exact(f, ds, self.path, f"frame {i} depth")
        return SensFrame(_mat(head[:16]), int(head[16]), int(head[17]), color, depth, self.header, str(self.path), i)

    def frame(self, i: int) -> SensFrame:
        """Frame ``i`` (0-based)."""
        i = int(i)
        if not 0 <= i < len(self):
            raise IndexError(f"{self.path}: frame {i} out of range (0..{len(self) - 1})")
        with open(self.path, "rb") as f:
            return self._frame_at(f, i)

    def frames(self, indices: Iterable[int] | None = None) -> Iterator[SensFrame]:
        """Frames in ``indices`` order (default all), read lazily from one open file."""
        with open(self.path, "rb") as f:
            for i in (range(len(self)) if indices is None else indices):
                yield self._frame_at(f, int(i))

    def poses(self) -> np.ndarray:
        """All camera-to-world poses (T, 4, 4) float64, without reading the images."""
        out = np.empty((len(self), 4, 4))
        with open(self.path, "rb") as f:
            for i, off in enumerate(self._offsets):
                f.seek(off)
                out[i] = _mat(struct.unpack("<16f", f.read(64)))
        return out


def encode_depth(depth_raw: np.ndarray, compression: int = DEPTH_COMPRESSION["zlib"]) -> bytes:
    """Bytes of a (H, W) uint16 depth image for the given depth compression (0 raw, 1 zlib)."""
    raw = np.ascontiguousarray(depth_raw, "<u2").tobytes()
    if compression == DEPTH_COMPRESSION["zlib"]:
        return zlib.compress(raw, 1)
    if compression == DEPTH_COMPRESSION["raw"]:
        return raw
    raise ValueError(f"cannot encode depth compression {compression}")


def encode_color(image: np.ndarray, compression: int = COLOR_COMPRESSION["jpeg"], quality: int = 90) -> bytes:
    """Bytes of a (H, W, 3) uint8 image for the given colour compression (0 raw, 1 png, 2 jpeg)."""
    image = np.ascontiguousarray(image, np.uint8)
    if compression == COLOR_COMPRESSION["raw"]:
        return image.tobytes()
    from PIL import Image

    buf = io.BytesIO()
    if compression == COLOR_COMPRESSION["png"]:
        Image.fromarray(image).save(buf, format="PNG")
    elif compression == COLOR_COMPRESSION["jpeg"]:
        Image.fromarray(image).save(buf, format="JPEG", quality=int(quality))
    else:
        raise ValueError(f"cannot encode colour compression {compression}")
    return buf.getvalue()


def write_sens(path: PathLike, header: SensHeader, frames: Iterable[SensFrame]) -> None:
    """Write a ``.sens`` file atomically.

    ``header.num_frames`` is ignored: the count written is the number of
    ``frames`` (whose ``color_bytes`` / ``depth_bytes`` must already be encoded
    with the header's compressions, e.g. by :func:`encode_color` /
    :func:`encode_depth`).
    """
    frames = list(frames)
    h = header
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        name = h.sensor_name.encode("utf-8")
        f.write(struct.pack("<IQ", SENS_VERSION, len(name)))
        f.write(name)
        f.writelines(struct.pack("<16f", *np.asarray(m, np.float64).reshape(16)) for m in (h.intrinsic_color, h.extrinsic_color, h.intrinsic_depth, h.extrinsic_depth))
        f.write(struct.pack("<ii4IfQ", int(h.color_compression), int(h.depth_compression), int(h.color_width),
                            int(h.color_height), int(h.depth_width), int(h.depth_height), float(h.depth_shift), len(frames)))
        for fr in frames:
            f.write(struct.pack("<16f4Q", *np.asarray(fr.cam_to_world, np.float64).reshape(16), int(fr.timestamp_color),
                                int(fr.timestamp_depth), len(fr.color_bytes), len(fr.depth_bytes)))
            f.write(fr.color_bytes)
            f.write(fr.depth_bytes)


def intrinsic_4x4(K: np.ndarray | Sequence[Sequence[float]]) -> np.ndarray:
    """A 3x3 K embedded in a 4x4 identity (ScanNet's intrinsic files and ``.sens`` header)."""
    out = np.eye(4)
    out[:3, :3] = np.asarray(K, np.float64)[:3, :3]
    return out


def write_sens_from_folder(scene_dir: PathLike, path: PathLike, sensor_name: str = "atlas export",
                           frame_ids: Sequence[int] | None = None) -> None:
    """Pack a scene folder in ScanNet's export layout into a ``.sens`` file (JPEG colour, zlib depth).

    JPEG colour files are stored byte for byte (so they decode to the same
    pixels); depth PNGs must be uint16 millimetres; frame ``n`` of the stream
    is the n-th of ``frame_ids`` (default: every pose file, numerically).
    Poses, including non-finite ones, are stored as they are (float32).
    """
    from atlas.data.scene import read_image, read_matrix_file

    scene_dir = Path(scene_dir)
    if frame_ids is None:
        frame_ids = sorted(int(p.stem) for p in (scene_dir / "pose").glob("*.txt") if p.stem.isdigit())
    Kc = read_matrix_file(scene_dir / "intrinsic" / "intrinsic_color.txt", ((4, 4), (3, 3)))
    Kd = read_matrix_file(scene_dir / "intrinsic" / "intrinsic_depth.txt", ((4, 4), (3, 3)))
    frames = []
    size_c = size_d = None
    for i in frame_ids:
        jpg = scene_dir / "color" / f"{i}.jpg"
        color = jpg.read_bytes()
        depth = read_image(scene_dir / "depth" / f"{i}.png")
        if size_c is None:
            size_c = read_image(jpg).shape[1::-1]
            size_d = depth.shape[::-1]
        pose = read_matrix_file(scene_dir / "pose" / f"{i}.txt")
        frames.append(SensFrame(pose, 1000 * int(i), 1000 * int(i), color, encode_depth(depth.astype(np.uint16))))
    if not frames:
        raise DataError(f"{scene_dir}: no frames to pack")
    header = SensHeader(sensor_name, intrinsic_4x4(Kc[:3, :3]), np.eye(4), intrinsic_4x4(Kd[:3, :3]), np.eye(4),
                        COLOR_COMPRESSION["jpeg"], DEPTH_COMPRESSION["zlib"], int(size_c[0]), int(size_c[1]),
                        int(size_d[0]), int(size_d[1]), 1000.0, len(frames))
    write_sens(path, header, frames)


def export_sens(path: PathLike, out_dir: PathLike, frame_stride: int = 1) -> int:
    """Unpack a ``.sens`` file into ScanNet's exported frame layout (``color/ depth/ pose/ intrinsic/``).

    JPEG colour is written byte for byte (other colour as ``<i>.png``); depth becomes
    16-bit PNGs in the file's depth units; poses are written with full float
    precision (non-finite ones as they are). Returns the number of frames
    written. Every file is written atomically.
    """
    from PIL import Image

    from atlas.runtime.io import write_bytes_atomic, write_text_atomic

    sens = SensFile(path)
    out = Path(out_dir)
    h = sens.header

    def fmt(M: np.ndarray) -> str:
        return "".join(" ".join(repr(float(v)) for v in row) + "\n" for row in np.asarray(M, np.float64))

    for name, M in (("intrinsic_color", h.intrinsic_color), ("extrinsic_color", h.extrinsic_color),
                    ("intrinsic_depth", h.intrinsic_depth), ("extrinsic_depth", h.extrinsic_depth)):
        write_text_atomic(out / "intrinsic" / f"{name}.txt", fmt(M))
    count = 0
    for fr in sens.frames(range(0, len(sens), max(1, int(frame_stride)))):
        if h.color_compression == COLOR_COMPRESSION["jpeg"]:
            write_bytes_atomic(out / "color" / f"{fr.index}.jpg", fr.color_bytes)
        else:
            buf = io.BytesIO()
            Image.fromarray(fr.decode_color()).save(buf, format="PNG")
            write_bytes_atomic(out / "color" / f"{fr.index}.png", buf.getvalue())
        buf = io.BytesIO()
        Image.fromarray(fr.decode_depth_raw()).save(buf, format="PNG")
        write_bytes_atomic(out / "depth" / f"{fr.index}.png", buf.getvalue())
        write_text_atomic(out / "pose" / f"{fr.index}.txt", fmt(fr.cam_to_world))
        count += 1
    return count
