"""Atomic file output and small readers/writers shared by the whole package.

Every file atlas writes goes through :func:`atomic_path`: the data is written to
a temporary file in the destination folder and moved into place with
``os.replace`` only once complete, so a crash or a full disk never leaves a
half-written mesh, volume or checkpoint behind and never destroys the previous
version of the file.
"""

from __future__ import annotations

import contextlib
import errno
import io
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Dict, Iterator, Mapping, Optional, Union

import numpy as np

PathLike = Union[str, os.PathLike]


class DataError(ValueError):
    """Bad input data; the message names the file and the problem."""


def resolve_inside(root: PathLike, relative: Union[str, os.PathLike], source: str) -> Path:
    """``root / relative`` resolved, refusing a path that would leave ``root``.

    For paths read from index, list or JSON files (scene names, frame files):
    an absolute path, a ``..`` that climbs out, or a symlink pointing outside
    ``root`` raises :class:`DataError` naming ``source`` (the file or setting
    the path came from).
    """
    text = os.fspath(relative)
    if not text or "\x00" in text:
        raise DataError(f"{source}: empty or invalid path {text!r}")
    if Path(text).is_absolute():
        raise DataError(f"{source}: absolute path {text!r} is not allowed; paths are relative to {root}")
    base = Path(root).resolve()
    target = (base / text).resolve()
    if target != base and base not in target.parents:
        raise DataError(f"{source}: path {text!r} leaves the dataset root {base}")
    return target


def ensure_writable_dir(path: PathLike) -> Path:
    """Create ``path`` if needed and prove it writable by creating and removing a file in it.

    Call it before expensive work whose result goes there. Raises
    :class:`PermissionError` / :class:`OSError` naming the folder.
    """
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise OSError(err.errno, f"cannot create output folder {path}: {err.strerror or err}") from err
    if not path.is_dir():
        raise NotADirectoryError(f"output path {path} exists and is not a folder")
    try:
        fd, probe = tempfile.mkstemp(prefix=".atlas-write-test.", dir=path)
        os.close(fd)
        os.unlink(probe)
    except OSError as err:
        raise PermissionError(err.errno, f"output folder {path} is not writable: {err.strerror or err}") from err
    return path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_path(path: PathLike) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on success it replaces ``path`` atomically.

    On an exception the temporary file is removed and ``path`` is untouched.
    A full disk (``ENOSPC``) or exceeded quota (``EDQUOT``) is re-raised as an
    :class:`OSError` that names ``path`` and says the previous file was kept.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise OSError(f"cannot create output folder {path.parent}: {err}") from err
    if not os.access(path.parent, os.W_OK):
        raise PermissionError(f"output folder {path.parent} is not writable")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp" + "".join(path.suffixes[-1:]), dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    with contextlib.suppress(OSError):  # mkstemp makes 0600; outputs get the usual umask-based mode
        os.chmod(tmp_path, 0o666 & ~_umask())
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    except BaseException as err:
        with contextlib.suppress(OSError):
            tmp_path.unlink()
        if isinstance(err, OSError) and err.errno in (errno.ENOSPC, errno.EDQUOT):
            kept = "the previous file is kept" if path.exists() else "nothing was written"
            raise OSError(err.errno, f"disk full while writing {path} ({err.strerror or err}); "
                                     f"the partial file was removed and {kept}") from err
        raise


#: bytes handed to one ``write`` call; a failure between chunks leaves only the temporary file
WRITE_CHUNK_BYTES = 1 << 20


def _open_for_write(path: Path):
    """Opening point of every atomic write (tests replace it to simulate failing disks)."""
    return open(path, "wb")


def write_bytes_atomic(path: PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temporary file, ``fsync``, rename)."""
    view = memoryview(data)
    with atomic_path(path) as tmp:
        with _open_for_write(tmp) as f:
            for start in range(0, len(view), WRITE_CHUNK_BYTES):
                f.write(view[start:start + WRITE_CHUNK_BYTES])
            f.flush()
            os.fsync(f.fileno())


def write_text_atomic(path: PathLike, text: str) -> None:
    write_bytes_atomic(path, text.encode("utf-8"))


def write_json_atomic(path: PathLike, obj: Any) -> None:
    write_text_atomic(path, json.dumps(obj, indent=2, sort_keys=True) + "\n")


def save_npz_atomic(path: PathLike, arrays: Mapping[str, Any], compressed: bool = True) -> None:
    """``np.savez`` to ``path`` atomically (the file name is kept as given)."""
    buf = io.BytesIO()
    (np.savez_compressed if compressed else np.savez)(buf, **{k: np.asarray(v) for k, v in arrays.items()})
    write_bytes_atomic(path, buf.getvalue())


def load_npz(path: PathLike) -> Dict[str, np.ndarray]:
    """Read an ``.npz`` without pickle; a clear :class:`DataError` on a damaged file."""
    try:
        with np.load(path, allow_pickle=False) as f:
            return {k: f[k] for k in f.files}
    except FileNotFoundError:
        raise DataError(f"{path}: file not found") from None
    except Exception as err:
        raise DataError(f"{path}: not a readable .npz file ({type(err).__name__}: {err})") from err


# -- PLY ---------------------------------------------------------------------
_PLY_TYPES = {
    np.dtype("float32"): "float",
    np.dtype("float64"): "double",
    np.dtype("uint8"): "uchar",
    np.dtype("int8"): "char",
    np.dtype("uint16"): "ushort",
    np.dtype("int16"): "short",
    np.dtype("uint32"): "uint",
    np.dtype("int32"): "int",
}


def write_ply(
    path: PathLike,
    vertices: np.ndarray,
    faces: Optional[np.ndarray] = None,
    colors: Optional[np.ndarray] = None,
    vertex_properties: Optional[Mapping[str, np.ndarray]] = None,
) -> None:
    """Write a binary little-endian PLY mesh (or point cloud) atomically.

    Args:
        vertices: (V, 3) positions, metres (stored as float32).
        faces: (F, 3) vertex indices, or None for a point cloud.
        colors: (V, 3) uint8 RGB, optional.
        vertex_properties: extra per-vertex scalar properties, e.g.
            ``{"label": (V,) uint16}`` (ScanNet's ``*.labels.ply`` uses ``label``).
    """
    vertices = np.asarray(vertices, dtype=np.float32).reshape(-1, 3)
    n = len(vertices)
    fields = [("x", np.float32), ("y", np.float32), ("z", np.float32)]
    columns = [vertices[:, 0], vertices[:, 1], vertices[:, 2]]
    if colors is not None:
        colors = np.asarray(colors, dtype=np.uint8)
        colors = colors.reshape(n, colors.shape[-1] if colors.ndim > 1 else 3)[:, :3]
        for i, c in enumerate(("red", "green", "blue")):
            fields.append((c, np.uint8))
            columns.append(colors[:, i])
    for name, values in (vertex_properties or {}).items():
        values = np.asarray(values).reshape(n)
        if values.dtype not in _PLY_TYPES:
            values = values.astype(np.float32 if values.dtype.kind == "f" else np.int32)
        fields.append((name, values.dtype))
        columns.append(values)
    vert = np.empty(n, dtype=[(f, np.dtype(t).newbyteorder("<")) for f, t in fields])
    for (f, _), col in zip(fields, columns):
        vert[f] = col
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {n}"]
    header += [f"property {_PLY_TYPES[np.dtype(t)]} {f}" for f, t in fields]
    face_bytes = b""
    if faces is not None:
        faces = np.asarray(faces, dtype=np.int32).reshape(-1, 3)
        header += [f"element face {len(faces)}", "property list uchar int vertex_indices"]
        rec = np.empty(len(faces), dtype=[("n", "u1"), ("v", "<i4", (3,))])
        rec["n"] = 3
        rec["v"] = faces
        face_bytes = rec.tobytes()
    header.append("end_header")
    data = ("\n".join(header) + "\n").encode("ascii") + vert.tobytes() + face_bytes
    write_bytes_atomic(path, data)


def read_ply(path: PathLike) -> Dict[str, np.ndarray]:
    """Read a PLY mesh with every vertex property (e.g. ScanNet's ``label``).

    Returns a dict with ``vertices`` (V, 3) float64, ``faces`` (F, 3) int64
    (empty when absent), ``colors`` (V, 3) uint8 when present, and one entry
    per other vertex property.
    """
    import trimesh

    try:
        mesh = trimesh.load(str(path), process=False, force="mesh")
    except Exception as err:
        raise DataError(f"{path}: not a readable PLY mesh ({type(err).__name__}: {err})") from err
    out: Dict[str, np.ndarray] = {
        "vertices": np.asarray(mesh.vertices, dtype=np.float64),
        "faces": np.asarray(mesh.faces, dtype=np.int64).reshape(-1, 3),
    }
    raw = mesh.metadata.get("_ply_raw", {}).get("vertex", {}).get("data")
    if raw is not None and raw.dtype.names:
        names = set(raw.dtype.names)
        if {"red", "green", "blue"} <= names:
            out["colors"] = np.stack([raw["red"], raw["green"], raw["blue"]], -1).astype(np.uint8)
        for name in names - {"x", "y", "z", "red", "green", "blue", "alpha", "nx", "ny", "nz"}:
            out[name] = np.asarray(raw[name]).reshape(-1)
    return out
