"""Dataset registry.

A dataset is a ``torch.utils.data.Dataset`` of scene samples (dicts)::

    images:       (T, 3, H, W) float32 in [0, 1]
    intrinsics:   (T, 3, 3) float32, K for the (resized) images
    cam_to_world: (T, 4, 4) float32, OpenCV camera to world (metres, Z up)
    grid:         VoxelGrid of the sample (finest scale)
    scene:        str
    and for training, the ground truth per scale (keys via ``scale_key``):
    tsdf_XX:      (1, X, Y, Z) float32 in [-1, 1], 1 = unobserved
    labels_XX:    (X, Y, Z) int64, NYU40 id, 0 = unlabelled / ignore

Built as ``DATASETS.build(cfg, split=..., ...)``.
"""

from __future__ import annotations

from atlas.runtime.registry import Registry

DATASETS = Registry("datasets")
