"""What evaluation scores: one scene's reconstruction, from a file or from a baseline.

Its own module, below :mod:`atlas.evaluation.scene_eval` and :mod:`atlas.baselines`,
so that the baselines build predictions without importing the evaluator that
runs them.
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
