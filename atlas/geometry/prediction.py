"""A scene's reconstruction as data: mesh, optional TSDF on its voxel grid, optional vertex labels.

Whatever makes a reconstruction (a baseline, a file read back, a probe) returns a
:class:`Prediction`, and the evaluator scores it; living on the ground floor, next
to the grid it is defined on, it ties neither side to the other.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Optional

import numpy as np

from atlas.geometry.grid import VoxelGrid

__all__ = ["Prediction"]


@dataclass
class Prediction:
    """One scene's reconstruction: TSDF on its grid (optional) and mesh (world metres, Z up).

    ``labels``: optional ``(V,)`` NYU40 id per vertex. ``source``: file name for messages.
    ``notes``: warnings found while loading (e.g. a non-manifold mesh).
    """

    vertices: np.ndarray
    faces: np.ndarray
    tsdf: Optional[np.ndarray] = None
    grid: Optional[VoxelGrid] = None
    labels: Optional[np.ndarray] = None
    source: str = ""
    notes: List[str] = field(default_factory=list)
