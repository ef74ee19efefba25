"""Headless preview images of meshes (Open3D ray casting, no OpenGL).

A virtual pinhole camera is placed above and to the side of the mesh's
bounding box, looking at its centre (world Z up), so that the whole box fits
in the view. Shading is Lambertian from the face normals, two-sided (a face
seen from its back is lit like its front), with a light at the camera plus an
ambient term. Colour: interpolated vertex colours when given, else neutral
grey. The background is white.
"""

from __future__ import annotations

import os
from typing import Optional, Tuple

import numpy as np
from PIL import Image

from atlas.geometry.raycast import MeshRaycaster
from atlas.runtime.io import atomic_path

__all__ = ["preview_camera", "render_preview", "save_png"]

_BACKGROUND = np.array([255, 255, 255], np.uint8)
_GREY = np.array([180, 180, 180], np.float64)


def preview_camera(vertices: np.ndarray, width: int, height: int, fov_deg: float = 50.0,
                   view_dir: Tuple[float, float, float] = (-1.0, -1.3, 1.1)) -> Tuple[np.ndarray, np.ndarray]:
    """``(K (3, 3), cam_to_world (4, 4))`` of the automatic preview camera.

    The camera looks at the bounding-box centre from the direction
    ``view_dir`` (normalised; by default above and to the side; it must not
    be vertical), at a distance at which the bounding sphere fits the smaller
    field of view.
    """
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    lo, hi = v.min(0), v.max(0)
    centre = (lo + hi) / 2
    radius = max(float(np.linalg.norm(hi - lo)) / 2, 1e-3)
    f = 0.5 * width / np.tan(np.radians(fov_deg) / 2)  # horizontal fov = fov_deg
    half_fov_min = np.arctan(0.5 * min(width, height) / f)
    dist = radius / np.sin(half_fov_min) * 1.05
    view_dir = np.asarray(view_dir, dtype=np.float64)
    view_dir = view_dir / np.linalg.norm(view_dir)
    eye = centre + dist * view_dir
    fwd = (centre - eye) / np.linalg.norm(centre - eye)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    P = np.eye(4)
    P[:3, :3] = np.stack([right, down, fwd], axis=1)
    P[:3, 3] = eye
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]])
    return K, P


def render_preview(
    vertices: np.ndarray,
    faces: np.ndarray,
    vertex_colors: Optional[np.ndarray] = None,
    width: int = 640,
    height: int = 480,
    camera: Optional[Tuple[np.ndarray, np.ndarray]] = None,
) -> np.ndarray:
    """Render a shaded ``(height, width, 3)`` uint8 RGB image of a mesh.

    Args:
        vertices: ``(V, 3)`` world coordinates, metres (Z up).
        faces: ``(F, 3)`` vertex indices.
        vertex_colors: optional ``(V, 3)`` uint8 RGB.
        width, height: image size in pixels.
        camera: optional ``(K (3, 3), cam_to_world (4, 4))``; default
            :func:`preview_camera` of the mesh (pass one camera to several
            meshes to render them from the same viewpoint).

    An empty mesh gives a plain white image.
    """
    image = np.empty((height, width, 3), np.uint8)
    image[:] = _BACKGROUND
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    fcs = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if len(v) == 0 or len(fcs) == 0:
        return image
    K, P = camera if camera is not None else preview_camera(v[np.unique(fcs)], width, height)
    hit = MeshRaycaster(v, fcs).cast(K, P, height, width)
    fid = hit["face_id"]
    mask = fid >= 0
    if not mask.any():
        return image
    fid_m = fid[mask]
    n = hit["normals"][mask].astype(np.float64)
    pts = hit["points"][mask].astype(np.float64)
    to_cam = P[:3, 3] - pts
    to_cam /= np.maximum(np.linalg.norm(to_cam, axis=1, keepdims=True), 1e-12)
    light = to_cam + np.array([0.0, 0.0, 0.6])  # camera-side light, a little from above
    light /= np.linalg.norm(light, axis=1, keepdims=True)
    shade = 0.25 + 0.75 * np.abs(np.sum(n * light, axis=1))  # two-sided Lambert + ambient
    if vertex_colors is not None:
        col = np.asarray(vertex_colors).reshape(len(v), -1)[:, :3].astype(np.float64)
        tri = v[fcs[fid_m]]  # (M, 3, 3)
        bary = _barycentric(pts, tri)
        rgb = np.einsum("mk,mkc->mc", bary, col[fcs[fid_m]])
    else:
        rgb = np.broadcast_to(_GREY, (len(fid_m), 3))
    image[mask] = np.clip(rgb * shade[:, None], 0, 255).astype(np.uint8)
    return image


def _barycentric(p: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Barycentric weights ``(M, 3)`` of points ``(M, 3)`` in triangles ``(M, 3, 3)``, clipped to [0, 1]."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    v0, v1, v2 = b - a, c - a, p - a
    d00 = np.sum(v0 * v0, 1)
    d01 = np.sum(v0 * v1, 1)
    d11 = np.sum(v1 * v1, 1)
    d20 = np.sum(v2 * v0, 1)
    d21 = np.sum(v2 * v1, 1)
    den = d00 * d11 - d01 * d01
    den = np.where(np.abs(den) > 1e-20, den, 1.0)
    wb = (d11 * d20 - d01 * d21) / den
    wc = (d00 * d21 - d01 * d20) / den
    w = np.clip(np.stack([1 - wb - wc, wb, wc], 1), 0, 1)
    return w / np.maximum(w.sum(1, keepdims=True), 1e-12)


def save_png(path: "str | os.PathLike", image: np.ndarray) -> None:
    """Write an ``(H, W, 3)`` (or ``(H, W)``) uint8 image as PNG, atomically."""
    arr = np.asarray(image)
    if arr.dtype != np.uint8:
        raise ValueError(f"save_png expects uint8, got {arr.dtype}")
    with atomic_path(path) as tmp:
        Image.fromarray(arr).save(tmp, format="PNG")
