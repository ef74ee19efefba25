"""Ray-cast rendering of a :class:`~.layout.SceneModel`: camera intrinsics, shading, :class:`Renderer`."""

from __future__ import annotations

from typing import TYPE_CHECKING, Dict

import numpy as np

from atlas.data.synthetic.textures import surface_albedo

if TYPE_CHECKING:
    from atlas.data.synthetic.layout import SceneModel


def camera_intrinsics(width: int, height: int) -> np.ndarray:
    """K (3, 3) of the synthetic camera: fx = fy = 0.9 * width, principal point (width/2, height/2)."""
    return np.array([[0.9 * width, 0.0, width / 2.0], [0.0, 0.9 * width, height / 2.0], [0.0, 0.0, 1.0]])


def shade(points: np.ndarray, normals: np.ndarray, cam_centre: np.ndarray, light_m: np.ndarray) -> np.ndarray:
    """Lambertian shading factor (N,) float32 of world points (N, 3) with face normals (N, 3).

    A point light at ``light_m`` (world, metres) with a soft distance fall-off,
    plus ambient; normals are flipped to face the camera centre.
    """
    P = np.ascontiguousarray(np.asarray(points, np.float32).T)
    Nn = np.ascontiguousarray(np.asarray(normals, np.float32).T)
    cx, cy, cz = (np.float32(v) for v in cam_centre)
    lx, ly, lz = (np.float32(v) for v in light_m)
    lxv, lyv, lzv = lx - P[0], ly - P[1], lz - P[2]
    facing = (cx - P[0]) * Nn[0] + (cy - P[1]) * Nn[1] + (cz - P[2]) * Nn[2]
    ndotl = lxv * Nn[0] + lyv * Nn[1] + lzv * Nn[2]
    ndotl = np.where(facing < 0, -ndotl, ndotl)
    d2 = lxv * lxv + lyv * lyv + lzv * lzv + np.float32(1e-6)
    lam = np.maximum(ndotl, np.float32(0.0)) / np.sqrt(d2)
    return np.float32(0.35) + np.float32(0.75) * lam / (np.float32(1.0) + np.float32(0.05) * d2)


class Renderer:
    """Renders a :class:`SceneModel` with :class:`~atlas.geometry.raycast.MeshRaycaster`'s ray-casting scene.

    Camera rays are precomputed once per image size: pixel ``(u, v)`` looks along
    ``K^-1 (u, v, 1)`` (camera z component 1, so the ray parameter is the depth).
    """

    def __init__(self, model: "SceneModel", intrinsics: np.ndarray, height: int, width: int) -> None:
        import open3d as o3d

        from atlas.geometry.raycast import MeshRaycaster

        self._o3d = o3d
        self.model = model
        self.height, self.width = int(height), int(width)
        self.intrinsics = np.asarray(intrinsics, np.float64)
        self.raycaster = MeshRaycaster(model.render_mesh["vertices"], model.render_mesh["faces"])
        u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
        pix = np.stack([u, v, np.ones_like(u)], -1).reshape(-1, 3)
        self._dirs_cam_t = np.ascontiguousarray((pix @ np.linalg.inv(self.intrinsics).T).T.astype(np.float32))  # (3, HW)
        self._rays = np.empty((height * width, 6), np.float32)

    def render(self, cam_to_world: np.ndarray) -> Dict[str, np.ndarray]:
        """Ray cast one view.

        Returns ``color`` (H,W,3) uint8, ``depth`` (H,W) float32 metres along the
        camera z axis (0 = no hit), ``label`` (H,W) uint16 NYU40 (0 = no hit),
        ``face_id`` (H,W) int64 (-1 = no hit).
        """
        H, W = self.height, self.width
        T = np.asarray(cam_to_world, np.float64)
        origin = T[:3, 3].astype(np.float32)
        R = T[:3, :3].astype(np.float32)
        d = self._dirs_cam_t  # (3, HW) camera-frame directions
        rays = self._rays
        rays[:, :3] = origin
        for a in range(3):  # world directions, component by component (fast on contiguous rows)
            rays[:, 3 + a] = R[a, 0] * d[0] + R[a, 1] * d[1] + R[a, 2] * d[2]
        dirs = rays[:, 3:]
        ans = self.raycaster.scene.cast_rays(self._o3d.core.Tensor.from_numpy(rays))
        t_hit = ans["t_hit"].numpy()
        hit = np.isfinite(t_hit)
        all_hit = bool(hit.all())
        t = t_hit if all_hit else np.where(hit, t_hit, np.float32(0.0))
        face = ans["primitive_ids"].numpy().astype(np.int64)
        if not all_hit:
            face[~hit] = -1
        fh = np.maximum(face, 0)  # misses are zeroed below
        pts = dirs * t[:, None]
        pts += origin
        nrm = ans["primitive_normals"].numpy()
        mesh = self.model.render_mesh
        albedo = surface_albedo(pts, np.take(mesh["face_axis"], fh), np.take(mesh["face_material"], fh), self.model.materials)
        col = albedo * shade(pts, nrm, T[:3, 3], self.model.light_m)[:, None]
        color = np.clip(col * 255.0 + 0.5, 0, 255).astype(np.uint8)
        label = np.take(mesh["face_label"], fh)
        if not all_hit:
            color[~hit] = 0
            label[~hit] = 0
        depth = t.astype(np.float32)
        return {
            "color": color.reshape(H, W, 3),
            "depth": depth.reshape(H, W),
            "label": label.reshape(H, W),
            "face_id": face.reshape(H, W),
        }
