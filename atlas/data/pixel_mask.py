"""Pixels that carry no colour in a whole capture: undistortion borders, black lens corners.

An undistorted capture (``tum_fr1_xyz``: the Kinect's published distortion removed; COLMAP's and most phone
pipelines' undistortion too) has regions where no source pixel maps, filled with black. They sit at the
same pixels in every frame, so a photo-consistency cue finds them perfectly consistent wherever they
project: a false surface. Real dark content moves across the image as the camera moves, so the
test is temporal: a pixel is *colourless* when it is darker than ``threshold`` in every frame.

The ray cue leaves such pixels out (:class:`atlas.accumulators.ray_cue.RayCueAccumulator`, ``valid``);
reconstruction finds them first (:func:`atlas.inference.reconstruction.reconstruct_scene`, ``mask_colourless``).
"""

from __future__ import annotations

from typing import Optional, Sequence

import numpy as np
import torch

__all__ = ["COLOURLESS_GREY", "MIN_FRAMES", "colourless_from_max", "colourless_pixels", "mask_share"]

#: a pixel whose brightest channel stays below this in every frame (16 of 255) carries no colour
COLOURLESS_GREY = 16.0 / 255.0
#: fewer frames than this and no pixel is called colourless (a short capture need not move enough)
MIN_FRAMES = 10


def colourless_from_max(brightest: torch.Tensor, num_frames: int, threshold: float = COLOURLESS_GREY,
                        min_frames: int = MIN_FRAMES) -> torch.Tensor:
    """``(H, W)`` bool: True where ``brightest`` (the largest channel value over every frame, in [0, 1]) stays
    below ``threshold``; all False when ``num_frames < min_frames``."""
    if brightest.dim() != 2:
        raise ValueError(f"colourless_from_max: brightest must be (H, W), got {tuple(brightest.shape)}")
    if num_frames < int(min_frames):
        return torch.zeros(brightest.shape, dtype=torch.bool)
    return brightest < float(threshold)


def colourless_pixels(scene, frame_ids: Sequence[int], image_size: Sequence[int], chunk_frames: int = 32,
                      threshold: float = COLOURLESS_GREY, min_frames: int = MIN_FRAMES,
                      loader=None) -> Optional[torch.Tensor]:
    """The colourless pixels of ``scene``'s frames ``frame_ids`` at ``image_size`` (W, H): ``(H, W)`` bool, or
    None when there is none.

    Reads the frames in chunks (:func:`atlas.data.scenes.load_frames`, or ``loader(scene, ids, image_size)``
    returning ``{"images": (T, 3, H, W)}`` in [0, 1]) and keeps the brightest value of each pixel.
    """
    if loader is None:
        from atlas.data.scenes import load_frames as loader
    ids = list(frame_ids)
    brightest: Optional[torch.Tensor] = None
    for start in range(0, len(ids), int(chunk_frames)):
        images = loader(scene, ids[start:start + int(chunk_frames)], image_size)["images"]
        top = images.amax(dim=(0, 1))
        brightest = top if brightest is None else torch.maximum(brightest, top)
    if brightest is None:
        return None
    mask = colourless_from_max(brightest, len(ids), threshold, min_frames)
    return mask if bool(mask.any()) else None


def mask_share(mask: Optional[torch.Tensor]) -> float:
    """The share of the pixels a mask marks (0 for None)."""
    return 0.0 if mask is None else float(np.asarray(mask, dtype=bool).mean())
