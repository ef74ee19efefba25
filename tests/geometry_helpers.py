"""Small geometry helpers shared by the tests (not a test module itself).

``tests/`` has no ``__init__.py``, so pytest puts it on ``sys.path`` and the
test files import this as ``from geometry_helpers import look_at``.
"""

from __future__ import annotations

import numpy as np


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """cam_to_world of an OpenCV camera at ``eye`` looking at ``target``."""
    eye = np.asarray(eye, float)
    f = np.asarray(target, float) - eye
    f /= np.linalg.norm(f)
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    P = np.eye(4)
    P[:3, :3] = np.stack([r, d, f], 1)
    P[:3, 3] = eye
    return P
