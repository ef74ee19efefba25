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
from typing import Sequence, Tuple, Union

import numpy as np
import torch

ArrayLike = Union[np.ndarray, torch.Tensor]


def scale_key(name: str, voxel_size_m: float) -> str:
    """Name of a per-scale volume, e.g. ``scale_key("tsdf", 0.04) == "tsdf_04"`` (centimetres)."""
    return f"{name}_{int(round(voxel_size_m * 100)):02d}"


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
