"""Triangle meshes built from axis-aligned planar patches (:class:`MeshBuilder`)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np


@dataclass
class MeshBuilder:
    """Collects axis-aligned planar patches (parallelograms) and turns them into triangle meshes.

    :meth:`build` subdivides every patch into a grid of cells with edges of at
    most ``max_edge_m``, diagonals included (the GT mesh) or leaves it as two triangles (the mesh
    used for ray casting: the same surface, far fewer triangles). Every vertex
    belongs to exactly one patch, so it has one label, one material and one
    plane axis (the axis of the patch normal).
    """

    patches: List[Tuple[np.ndarray, np.ndarray, np.ndarray, int, int]] = field(default_factory=list)

    def quad(self, origin: Sequence[float], u: Sequence[float], v: Sequence[float], label: int, material: int) -> None:
        """Add the parallelogram ``origin + a u + b v`` (a, b in [0, 1], metres) with normal along ``u x v``."""
        self.patches.append((np.asarray(origin, np.float64), np.asarray(u, np.float64), np.asarray(v, np.float64), int(label), int(material)))

    def transform(self, T: np.ndarray) -> None:
        """Apply a rigid 4x4 transform to every patch (in place)."""
        R, t = T[:3, :3], T[:3, 3]
        self.patches = [(R @ o + t, R @ u, R @ v, lab, mat) for o, u, v, lab, mat in self.patches]

    def box(self, lo: Sequence[float], hi: Sequence[float], label: int, material: int, skip: Sequence[str] = ()) -> None:
        """Add an axis-aligned box ``[lo, hi]`` (metres) with outward normals.

        ``skip`` names faces to leave out: ``"-x" "+x" "-y" "+y" "-z" "+z"``.
        """
        x0, y0, z0 = lo
        x1, y1, z1 = hi
        dx, dy, dz = x1 - x0, y1 - y0, z1 - z0
        faces = {
            "-z": ((x0, y0, z0), (0, dy, 0), (dx, 0, 0)),
            "+z": ((x0, y0, z1), (dx, 0, 0), (0, dy, 0)),
            "-y": ((x0, y0, z0), (dx, 0, 0), (0, 0, dz)),
            "+y": ((x0, y1, z0), (0, 0, dz), (dx, 0, 0)),
            "-x": ((x0, y0, z0), (0, 0, dz), (0, dy, 0)),
            "+x": ((x1, y0, z0), (0, dy, 0), (0, 0, dz)),
        }
        for name, (o, u, v) in faces.items():
            if name not in skip:
                self.quad(np.array(o), np.array(u, float), np.array(v, float), label, material)

    def build(self, max_edge_m: Optional[float] = None) -> Dict[str, np.ndarray]:
        """Triangulate: ``vertices`` (V,3) float64 metres, ``faces`` (F,3) int64 (normals along
        ``u x v``), per-face ``face_label`` uint16 / ``face_material`` int32 / ``face_axis`` int8
        (axis of the normal), per-vertex ``vertex_label``, ``vertex_material``, ``vertex_axis``.

        ``max_edge_m=None``: two triangles per patch.
        """
        verts, faces, flab, fmat, fax, vlab, vmat, vax = [], [], [], [], [], [], [], []
        nv_total = 0
        for origin, u, v, label, material in self.patches:
            if max_edge_m is None:
                nu = nv = 1
            else:
                side = max_edge_m / math.sqrt(2.0)  # so that the cell diagonals are <= max_edge_m too
                nu = max(1, int(math.ceil(np.linalg.norm(u) / side - 1e-9)))
                nv = max(1, int(math.ceil(np.linalg.norm(v) / side - 1e-9)))
            A, B = np.meshgrid(np.linspace(0.0, 1.0, nu + 1), np.linspace(0.0, 1.0, nv + 1), indexing="ij")
            pv = origin + A.reshape(-1, 1) * u + B.reshape(-1, 1) * v
            idx = np.arange((nu + 1) * (nv + 1)).reshape(nu + 1, nv + 1)
            v00, v10 = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel()
            v11, v01 = idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
            tris = np.concatenate([np.stack([v00, v10, v11], 1), np.stack([v00, v11, v01], 1)], 0)
            axis = int(np.argmax(np.abs(np.cross(u, v))))
            verts.append(pv)
            faces.append(tris + nv_total)
            nv_total += len(pv)
            flab.append(np.full(len(tris), label, np.uint16))
            fmat.append(np.full(len(tris), material, np.int32))
            fax.append(np.full(len(tris), axis, np.int8))
            vlab.append(np.full(len(pv), label, np.uint16))
            vmat.append(np.full(len(pv), material, np.int32))
            vax.append(np.full(len(pv), axis, np.int8))
        return {
            "vertices": np.concatenate(verts, 0),
            "faces": np.concatenate(faces, 0).astype(np.int64),
            "face_label": np.concatenate(flab),
            "face_material": np.concatenate(fmat),
            "face_axis": np.concatenate(fax),
            "vertex_label": np.concatenate(vlab),
            "vertex_material": np.concatenate(vmat),
            "vertex_axis": np.concatenate(vax),
        }
