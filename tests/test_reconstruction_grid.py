"""The reconstruction grid is fitted to what the cameras observe and capped with a message."""

import numpy as np

from atlas.reconstruction import estimate_memory_bytes, fit_grid, frustum_points
from geometry_helpers import look_at


def _cameras(xs):
    K = np.array([[100.0, 0, 80], [0, 100.0, 60], [0, 0, 1]])
    poses = np.stack([look_at((x, 0.0, 1.5), (x + 1.0, 0.0, 1.0)) for x in xs])
    return np.repeat(K[None], len(xs), 0), poses


def test_grid_covers_the_frusta_and_is_divisible():
    K, P = _cameras([0.0, 0.5, 1.0])
    grid, notes = fit_grid(K, P, 160, 120, 0.08, multiple=8, fit_depth_m=3.0)
    assert notes == []
    assert all(d % 8 == 0 for d in grid.dims)
    pts = frustum_points(K, P, 160, 120, [0.1, 1.5, 3.0])
    ijk = grid.world_to_voxel(pts)
    assert (ijk >= -0.5).all() and (ijk <= np.array(grid.dims) - 0.5).all()


def test_grid_larger_than_the_cap_is_clipped_and_says_so():
    K, P = _cameras(np.linspace(0.0, 30.0, 20))
    grid, notes = fit_grid(K, P, 160, 120, 0.08, multiple=8, max_extent_m=(16.0, 16.0, 4.16))
    assert len(notes) == 1 and notes[0].startswith("x:") and "clipped" in notes[0]
    assert grid.extent_m[0] <= 16.0 + 8 * 0.08
    assert estimate_memory_bytes(grid, 32, [32, 64, 128]) > grid.memory_bytes(32)
