"""Headless ray casting of triangle meshes with Open3D (no OpenGL).

Used to render the synthetic scenes (colour, depth, labels), to render depth
from a predicted mesh at the ground-truth poses (trimming, depth metrics) and
to make preview images.
"""

from __future__ import annotations

from typing import Dict

import numpy as np


class MeshRaycaster:
    """Casts pinhole-camera rays against one triangle mesh.

    Args:
        vertices: (V, 3) world coordinates, metres.
        faces: (F, 3) vertex indices.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        import open3d as o3d

        self._o3d = o3d
        self.scene = o3d.t.geometry.RaycastingScene()
        vertices = np.ascontiguousarray(vertices, dtype=np.float32).reshape(-1, 3)
        faces = np.ascontiguousarray(faces, dtype=np.uint32).reshape(-1, 3)
        self.num_faces = len(faces)
        if len(faces):
            self.scene.add_triangles(o3d.core.Tensor(vertices), o3d.core.Tensor(faces))

    def cast(self, intrinsics: np.ndarray, cam_to_world: np.ndarray, height: int, width: int) -> Dict[str, np.ndarray]:
        """Render one view.

        Args:
            intrinsics: (3, 3) K of the rendered image (pixel centres at integer + 0.5
                convention is *not* used: pixel (u, v) looks along K^-1 (u, v, 1)).
            cam_to_world: (4, 4) OpenCV camera (x right, y down, z forward) to world.

        Returns:
            ``depth`` (H, W) float32 metres along the camera z axis (0 = no hit),
            ``face_id`` (H, W) int64 (-1 = no hit), ``points`` (H, W, 3) world
            hit points, ``normals`` (H, W, 3) unit face normals (world).
        """
        K = np.asarray(intrinsics, dtype=np.float64)
        T = np.asarray(cam_to_world, dtype=np.float64)
        u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
        pix = np.stack([u, v, np.ones_like(u)], -1)  # (H, W, 3)
        dirs_cam = pix @ np.linalg.inv(K).T  # z component == 1
        dirs_world = dirs_cam @ T[:3, :3].T
        origins = np.broadcast_to(T[:3, 3], dirs_world.shape)
        rays = np.concatenate([origins, dirs_world], -1).astype(np.float32)
        if self.num_faces == 0:
            return {
                "depth": np.zeros((height, width), np.float32),
                "face_id": np.full((height, width), -1, np.int64),
                "points": np.zeros((height, width, 3), np.float32),
                "normals": np.zeros((height, width, 3), np.float32),
            }
        ans = self.scene.cast_rays(self._o3d.core.Tensor(rays))
        t_hit = ans["t_hit"].numpy()  # in units of the direction vector, whose camera z is 1
        hit = np.isfinite(t_hit)
        depth = np.where(hit, t_hit, 0.0).astype(np.float32)
        face_id = ans["primitive_ids"].numpy().astype(np.int64)
        face_id[~hit] = -1
        points = (origins + dirs_world * depth[..., None]).astype(np.float32)
        normals = ans["primitive_normals"].numpy().astype(np.float32)
        normals[~hit] = 0
        return {"depth": depth, "face_id": face_id, "points": points, "normals": normals}
