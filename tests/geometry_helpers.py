"""Small geometry helpers shared by the tests (not a test module itself).

``tests/`` has no ``__init__.py``, so pytest puts it on ``sys.path`` and the
test files import this as ``from geometry_helpers import look_at``.
"""

from __future__ import annotations

import numpy as np
import torch

from atlas.geometry.grid import VoxelGrid
from atlas.geometry.projection import look_at  # also re-exported for the tests


def small_scene(T=5, seed=0, h=6, w=8):
    """``T`` random feature maps (T, 3, h, w), pinhole K (T, 3, 3) and cameras (T, 4, 4) looking into a 7x6x5 grid of
    10 cm voxels (some from inside it, so voxels lie behind the camera), and the grid."""
    rng = np.random.default_rng(seed)
    grid = VoxelGrid((0.0, 0.1, -0.1), 0.1, (7, 6, 5))
    centre = np.asarray(grid.origin_m) + 0.1 * (np.asarray(grid.dims) - 1) / 2
    Ks, Ps = [], []
    for t in range(T):
        Ks.append(np.array([[rng.uniform(8, 12), 0, (w - 1) / 2 + rng.normal() * 0.3], [0, rng.uniform(8, 12), (h - 1) / 2], [0, 0, 1]]))
        eye = centre + rng.normal(size=3) * 0.6  # sometimes inside the grid: voxels behind the camera
        Ps.append(look_at(eye, centre + rng.normal(size=3) * 0.3))
    feats = torch.randn(T, 3, h, w, generator=torch.Generator().manual_seed(seed))
    return feats, torch.tensor(np.stack(Ks)), torch.tensor(np.stack(Ps)), grid


