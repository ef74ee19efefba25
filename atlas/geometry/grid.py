"""The voxel grid: one object that carries origin, voxel size and dimensions.

Conventions (used everywhere in atlas):

* World frame: metric (metres), Z up.
* Voxel ``(i, j, k)`` has its *centre* at ``origin_m + voxel_size_m * (i, j, k)``;
  volumes are stored as ``(..., X, Y, Z)`` tensors indexed ``[..., i, j, k]``.
* Coarser scales keep the same origin: ``grid.downsample(2)`` has voxels twice
  as large whose centres coincide with every second fine voxel centre, which is
  what a stride-2, padding-1, 3x3x3 convolution produces.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Dict, List, Mapping, NamedTuple, Optional, Sequence, Tuple, Union

import numpy as np
import torch

ArrayLike = Union[np.ndarray, torch.Tensor]


#: separators of the two scale-key formats in use: volumes and GT files (``tsdf_04``), loss terms (``tsdf/04``)
SCALE_KEY_SEPARATORS = ("_", "/")


def voxel_size_cm(voxel_size_m: float) -> int:
    """The whole centimetres a scale key names for a voxel size in metres (``0.04 -> 4``)."""
    return int(round(float(voxel_size_m) * 100))


def scale_key(name: str, scale: Union[float, "VoxelGrid"], sep: str = "_") -> str:
    """Name of a per-scale volume, e.g. ``scale_key("tsdf", 0.04) == "tsdf_04"`` (centimetres).

    ``scale``: a :class:`VoxelGrid` (its voxel size) or a voxel size in metres.
    ``sep="/"`` gives the name of a loss term (``"tsdf/04"``). The one
    formatter of scale keys; :func:`parse_scale_key` is its inverse.
    """
    if sep not in SCALE_KEY_SEPARATORS:
        raise ValueError(f"scale_key: sep must be one of {SCALE_KEY_SEPARATORS}, got {sep!r}")
    voxel_size_m = scale.voxel_size_m if isinstance(scale, VoxelGrid) else float(scale)
    return f"{name}{sep}{voxel_size_cm(voxel_size_m):02d}"


class ScaleKey(NamedTuple):
    """A parsed scale key: ``name`` (``"tsdf"``), ``cm`` (voxel size in whole centimetres), ``sep``."""

    name: str
    cm: int
    sep: str = "_"

    @property
    def suffix(self) -> str:
        """The centimetre part as written (``"04"``)."""
        return f"{self.cm:02d}"

    def __str__(self) -> str:
        return f"{self.name}{self.sep}{self.suffix}"

    def with_name(self, name: str, sep: Optional[str] = None) -> str:
        """The key of another quantity at the same scale (``tsdf_04 -> labels_04``, or ``tsdf/04`` with ``sep="/"``)."""
        return f"{name}{self.sep if sep is None else sep}{self.suffix}"


def parse_scale_key(key: str) -> ScaleKey:
    """``"tsdf_04"`` / ``"tsdf/04"`` / ``"tsdf_04.npz"`` -> ``ScaleKey("tsdf", 4, sep)``; the inverse of :func:`scale_key`.

    The name may itself hold the separator (``"normals_raw_08"``): the last
    separator splits. Raises :class:`ValueError` for a key that names no scale.
    """
    text = str(key)
    if text.endswith(".npz"):
        text = text[: -len(".npz")]
    cut = max(text.rfind(sep) for sep in SCALE_KEY_SEPARATORS)
    name, suffix = text[:cut], text[cut + 1:]
    if cut <= 0 or not suffix.isdigit() or not suffix.isascii():
        raise ValueError(f"{key!r} is not a scale key '<name>_<cm>' (e.g. 'tsdf_04')")
    return ScaleKey(name, int(suffix), text[cut])


def is_scale_key(key: str, name: Optional[str] = None) -> bool:
    """Whether ``key`` parses as a scale key (of quantity ``name`` when given)."""
    try:
        parsed = parse_scale_key(key)
    except ValueError:
        return False
    return name is None or parsed.name == name


@dataclass(frozen=True)
class VoxelGrid:
    """An axis-aligned grid of voxels in the world frame.

    Attributes:
        origin_m: world coordinates (metres) of the centre of voxel (0, 0, 0).
        voxel_size_m: edge length of one voxel in metres.
        dims: number of voxels along x, y, z.
    """

    origin_m: Tuple[float, float, float]
    voxel_size_m: float
    dims: Tuple[int, int, int]

    def __post_init__(self) -> None:
        object.__setattr__(self, "origin_m", tuple(float(v) for v in self.origin_m))
        object.__setattr__(self, "dims", tuple(int(v) for v in self.dims))
        object.__setattr__(self, "voxel_size_m", float(self.voxel_size_m))
        if len(self.origin_m) != 3 or len(self.dims) != 3:
            raise ValueError(f"VoxelGrid needs 3 origin values and 3 dims, got {self.origin_m}, {self.dims}")
        if not self.voxel_size_m > 0:
            raise ValueError(f"voxel_size_m must be positive, got {self.voxel_size_m}")
        if min(self.dims) <= 0:
            raise ValueError(f"grid dims must be positive, got {self.dims}")

    # -- sizes ------------------------------------------------------------
    @property
    def num_voxels(self) -> int:
        x, y, z = self.dims
        return x * y * z

    @property
    def extent_m(self) -> Tuple[float, float, float]:
        """Edge lengths of the region covered by the voxels, in metres."""
        return tuple(d * self.voxel_size_m for d in self.dims)  # type: ignore[return-value]

    def memory_bytes(self, channels: int, bytes_per_value: int = 4) -> int:
        """Bytes of one ``(channels, X, Y, Z)`` volume on this grid."""
        return int(channels) * self.num_voxels * int(bytes_per_value)

    # -- scales -----------------------------------------------------------
    def downsample(self, factor: int) -> "VoxelGrid":
        """The grid at ``factor`` times the voxel size, same origin, dims divided (rounded up)."""
        factor = int(factor)
        if factor < 1:
            raise ValueError(f"downsample factor must be >= 1, got {factor}")
        dims = tuple(-(-d // factor) for d in self.dims)
        return VoxelGrid(self.origin_m, self.voxel_size_m * factor, dims)

    def with_origin(self, origin_m: Sequence[float]) -> "VoxelGrid":
        return VoxelGrid(tuple(origin_m), self.voxel_size_m, self.dims)

    # -- coordinates ------------------------------------------------------
    def origin_tensor(self, device=None, dtype=torch.float32) -> torch.Tensor:
        return torch.tensor(self.origin_m, device=device, dtype=dtype)

    def voxel_centres(self, device=None, dtype=torch.float32) -> torch.Tensor:
        """World coordinates of all voxel centres, shape ``(X, Y, Z, 3)``, metres."""
        axes = [torch.arange(d, device=device, dtype=dtype) for d in self.dims]
        ijk = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1)
        return self.origin_tensor(device, dtype) + self.voxel_size_m * ijk

    def world_to_voxel(self, points_m: ArrayLike) -> ArrayLike:
        """Continuous voxel coordinates ``(..., 3)`` of world points ``(..., 3)``; integer at centres."""
        if isinstance(points_m, torch.Tensor):
            origin = self.origin_tensor(points_m.device, points_m.dtype)
        else:
            origin = np.asarray(self.origin_m, dtype=np.float64)
        return (points_m - origin) / self.voxel_size_m

    def voxel_to_world(self, ijk: ArrayLike) -> ArrayLike:
        """World coordinates ``(..., 3)`` of (possibly fractional) voxel coordinates ``(..., 3)``."""
        if isinstance(ijk, torch.Tensor):
            origin = self.origin_tensor(ijk.device, ijk.dtype if ijk.is_floating_point() else torch.float32)
            return origin + self.voxel_size_m * ijk.to(origin.dtype)
        return np.asarray(self.origin_m, dtype=np.float64) + self.voxel_size_m * np.asarray(ijk, dtype=np.float64)

    # -- serialisation ----------------------------------------------------
    def to_dict(self) -> dict:
        return {"origin_m": list(self.origin_m), "voxel_size_m": self.voxel_size_m, "dims": list(self.dims)}

    @classmethod
    def from_dict(cls, d: dict) -> "VoxelGrid":
        return cls(tuple(d["origin_m"]), float(d["voxel_size_m"]), tuple(d["dims"]))


# -- the .npz schema of a grid ------------------------------------------------
#: keys that files written before the one schema used for a grid (predictions: ``origin``, ``voxel_size``)
LEGACY_GRID_KEYS = {"origin_m": "origin", "voxel_size_m": "voxel_size"}


class GridSchemaError(ValueError):
    """Arrays that do not describe a grid (a key missing, or old and new keys that disagree)."""


def grid_to_arrays(grid: VoxelGrid, legacy: bool = False) -> Dict[str, np.ndarray]:
    """The arrays of ``grid`` for an ``.npz`` file: :meth:`VoxelGrid.to_dict` as numpy.

    ``{"origin_m": float64 (3,), "voxel_size_m": float64 (), "dims": int64 (3,)}``;
    the one schema of predictions and ground truth. ``legacy``: also the keys
    of files written before (:data:`LEGACY_GRID_KEYS`, same values), for
    readers that predate the schema.
    """
    d = grid.to_dict()
    arrays = {"origin_m": np.asarray(d["origin_m"], np.float64), "voxel_size_m": np.asarray(d["voxel_size_m"], np.float64),
              "dims": np.asarray(d["dims"], np.int64)}
    if legacy:
        arrays.update({old: arrays[new] for new, old in LEGACY_GRID_KEYS.items()})
    return arrays


def grid_from_arrays(arrays: Mapping[str, Any], dims: Optional[Sequence[int]] = None) -> VoxelGrid:
    """The grid of an ``.npz``'s arrays (see :func:`grid_to_arrays`); files written before are read too.

    Each of ``origin_m`` and ``voxel_size_m`` may come under its old name
    (``origin``, ``voxel_size``); where both names are present they must agree.
    ``dims``: the volume's shape, used when the arrays hold no ``dims``.
    Raises :class:`GridSchemaError`.
    """
    values: Dict[str, np.ndarray] = {}
    for new, old in LEGACY_GRID_KEYS.items():
        have = [k for k in (new, old) if k in arrays]
        if not have:
            raise GridSchemaError(f"missing array {new!r} (or {old!r}, as files written before name it)")
        a = np.asarray(arrays[have[0]], np.float64)
        if len(have) == 2:
            b = np.asarray(arrays[old], np.float64)
            if a.shape != b.shape or not np.allclose(a, b, rtol=1e-9, atol=1e-12):
                raise GridSchemaError(f"{new!r} ({a.tolist()}) and {old!r} ({b.tolist()}) disagree")
        values[new] = a
    if "dims" in arrays:
        dims = arrays["dims"]
    if dims is None:
        raise GridSchemaError("missing array 'dims'")
    d = {"origin_m": values["origin_m"].reshape(-1).tolist(), "voxel_size_m": float(values["voxel_size_m"].reshape(())),
         "dims": [int(v) for v in np.asarray(dims).reshape(-1)]}
    try:
        return VoxelGrid.from_dict(d)
    except ValueError as err:
        raise GridSchemaError(str(err)) from err


# -- the pyramid of grids of the decoded scales ----------------------------------
class ScaleMismatch(ValueError):
    """A voxel size given as a float that disagrees with the grids that carry the scale."""


def _same_size(a: float, b: float) -> bool:
    return abs(float(a) - float(b)) <= 1e-6 * max(abs(float(a)), abs(float(b)))


@dataclass(frozen=True)
class GridPyramid:
    """The grid of every decoded scale of one scene: the finest grid and integer voxel-size factors.

    ``scales`` are coarse to fine (e.g. ``(4, 2, 1)``); the grid of scale ``s``
    is ``finest.downsample(s)`` (same origin, ``s`` times the voxel size, dims
    rounded up), as the decoder's strided convolutions produce it. Built once
    per scene (the model's context, the dataset's ground truth) and read by
    everything that needs a scale: grids, keys, integer factors.
    """

    finest: VoxelGrid
    scales: Tuple[int, ...]

    def __post_init__(self) -> None:
        if not isinstance(self.finest, VoxelGrid):
            raise TypeError(f"GridPyramid needs a VoxelGrid, got {type(self.finest).__name__}")
        scales = tuple(int(s) for s in self.scales)
        if not scales or any(s < 1 for s in scales) or any(int(s) != s for s in self.scales):
            raise ValueError(f"GridPyramid scales must be integers >= 1, got {list(self.scales)}")
        if len(set(scales)) != len(scales):
            raise ValueError(f"GridPyramid scales repeat: {list(scales)}")
        object.__setattr__(self, "scales", scales)
        object.__setattr__(self, "grids", tuple(self.finest.downsample(s) for s in scales))
        cms = [voxel_size_cm(g.voxel_size_m) for g in self.grids]
        if len(set(cms)) != len(cms):
            raise ValueError(f"scales {list(scales)} of a {self.finest.voxel_size_m} m grid give the same scale key "
                             f"(centimetres {cms})")

    @classmethod
    def from_voxel_sizes(cls, finest: VoxelGrid, voxel_sizes_m: Sequence[float]) -> "GridPyramid":
        """The pyramid whose grids have ``voxel_sizes_m``; each must be a whole multiple of ``finest``'s voxel."""
        scales = []
        for vs in voxel_sizes_m:
            f = float(vs) / finest.voxel_size_m
            if round(f) < 1 or abs(f - round(f)) > 1e-6:
                raise ScaleMismatch(f"voxel size {vs} m is not a whole multiple of the finest grid's "
                                    f"{finest.voxel_size_m} m")
            scales.append(int(round(f)))
        return cls(finest, tuple(scales))

    @property
    def voxel_size_m(self) -> float:
        """The finest grid's voxel size in metres."""
        return self.finest.voxel_size_m

    def grid(self, scale: int) -> VoxelGrid:
        """The grid of integer factor ``scale`` (one of :attr:`scales`)."""
        try:
            return self.grids[self.scales.index(int(scale))]  # type: ignore[attr-defined]
        except ValueError:
            raise KeyError(f"scale {scale} is not one of the pyramid's {list(self.scales)}") from None

    def key(self, name: str, scale: int, sep: str = "_") -> str:
        """``scale_key(name, grid(scale))``."""
        return scale_key(name, self.grid(scale), sep)

    def keys(self, name: str) -> List[str]:
        """The keys of ``name`` at every scale, coarse to fine."""
        return [scale_key(name, g) for g in self.grids]  # type: ignore[attr-defined]

    def scale_of(self, key: str) -> int:
        """The integer factor of the scale that ``key`` names (``"tsdf_16"`` on a 4 cm pyramid -> 4)."""
        cm = parse_scale_key(key).cm
        for s, g in zip(self.scales, self.grids):  # type: ignore[attr-defined]
            if voxel_size_cm(g.voxel_size_m) == cm:
                return s
        raise KeyError(f"{key!r} does not name a scale of the pyramid "
                       f"({', '.join(scale_key('<name>', g) for g in self.grids)})")  # type: ignore[attr-defined]

    def with_origin(self, origin_m: Sequence[float]) -> "GridPyramid":
        return GridPyramid(self.finest.with_origin(origin_m), self.scales)


# -- the scale in the heads' context ------------------------------------------
def scale_context(grids: Sequence[VoxelGrid], scales: Sequence[int], voxel_size_m: Optional[float] = None
                  ) -> Dict[str, Any]:
    """The scale entries of the heads' context for one batch: grids carry the scale.

    Returns ``{"grids": [finest grid per scene], "pyramids": [GridPyramid per
    scene], "voxel_size_m": finest voxel size}``; ``voxel_size_m`` is derived
    from the grids (kept for heads that read it). Raises :class:`ScaleMismatch`
    when the scenes' grids differ in voxel size or ``voxel_size_m`` (e.g. a
    model's configured one) disagrees with them.
    """
    grids = list(grids)
    if not grids:
        raise ValueError("scale_context needs at least one grid")
    sizes = sorted({g.voxel_size_m for g in grids})
    if not all(_same_size(sizes[0], s) for s in sizes):
        raise ScaleMismatch(f"the scenes of one batch have grids of different voxel sizes: {sizes} m")
    if voxel_size_m is not None and not _same_size(voxel_size_m, grids[0].voxel_size_m):
        raise ScaleMismatch(f"voxel_size_m {float(voxel_size_m)} disagrees with the grids' voxel size "
                            f"{grids[0].voxel_size_m} m; the grids carry the scale")
    return {"grids": grids, "pyramids": [GridPyramid(g, tuple(scales)) for g in grids],
            "voxel_size_m": grids[0].voxel_size_m}


def context_pyramid(context: Mapping[str, Any]) -> Optional[GridPyramid]:
    """The first scene's :class:`GridPyramid` of a heads' context (None for a context without grids).

    Checks that a ``voxel_size_m`` of the context agrees with it
    (:class:`ScaleMismatch` otherwise). Every scene of a batch shares the
    voxel sizes, so keys and factors read from it hold for all.
    """
    pyramids = context.get("pyramids")
    if not pyramids:
        return None
    pyramid = pyramids[0]
    vs = context.get("voxel_size_m")
    if vs is not None and not _same_size(float(vs), pyramid.voxel_size_m):
        raise ScaleMismatch(f"context voxel_size_m {float(vs)} disagrees with its grids' voxel size "
                            f"{pyramid.voxel_size_m} m; the grids carry the scale")
    return pyramid


def context_voxel_size_m(context: Mapping[str, Any]) -> float:
    """The finest voxel size of a heads' context: its grids', else (a context without grids) ``voxel_size_m``."""
    pyramid = context_pyramid(context)
    if pyramid is not None:
        return pyramid.voxel_size_m
    if context.get("voxel_size_m") is None:
        raise KeyError("the heads' context has neither grids ('pyramids') nor 'voxel_size_m'")
    return float(context["voxel_size_m"])


def context_keys(context: Mapping[str, Any], name: str, scales: Sequence[int], sep: str = "_") -> List[str]:
    """``name``'s key at each of ``scales`` (integer factors), from the context's grids.

    A context without grids (a hand-made one: ``{"voxel_size_m": 0.04}``)
    names them from its ``voxel_size_m``.
    """
    pyramid = context_pyramid(context)
    if pyramid is not None:
        return [pyramid.key(name, s, sep) for s in scales]
    vs = context_voxel_size_m(context)
    return [scale_key(name, vs * int(s), sep) for s in scales]


def context_scale_of(context: Mapping[str, Any], key: str, scales: Sequence[int]) -> int:
    """The factor among ``scales`` of the scale that ``key`` names, from the context's grids."""
    cm = parse_scale_key(key).cm
    names = context_keys(context, "x", scales)
    for s, k in zip(scales, names):
        if parse_scale_key(k).cm == cm:
            return int(s)
    raise KeyError(f"{key!r} does not name a decoded scale ({', '.join(n.replace('x', '<name>', 1) for n in names)})")
