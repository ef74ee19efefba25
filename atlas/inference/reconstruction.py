"""Reconstruct a mesh from a posed image sequence with a trained model.

Frames are streamed in chunks through the backbone into the accumulator, which
keeps one running sum and count in place: memory depends on the grid, not on
the number of frames. The grid is fitted to the region the cameras observe
(their frustums up to ``fit_depth_m``), capped at ``max_extent_m`` with a
message saying what was clipped; one 3D-CNN pass follows, then marching cubes.
"""

from __future__ import annotations

import contextlib
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch

from atlas.accumulators.base import volume_result
from atlas.accumulators.ray_cue import frames_confidence
from atlas.data.check import check_scene
from atlas.data.pixel_mask import colourless_pixels, mask_share
from atlas.data.scene import SceneFolder
from atlas.data.scenes import load_frames, select_frames
from atlas.geometry.fitting import fit_grid
from atlas.geometry.grid import VoxelGrid, grid_to_arrays
from atlas.geometry.meshing import dilate_mask, tsdf_to_mesh
from atlas.geometry.points import frustum_points  # noqa: F401  (moved to atlas.geometry; importable from here too)
from atlas.runtime.io import DataError, save_npz_atomic, write_ply
from atlas.semantics.labels import SEMANTIC_SUFFIX, write_legend


class GridTooLargeError(MemoryError):
    """The requested grid would not fit in memory; raised before allocating anything."""


def estimate_memory_bytes(grid: VoxelGrid, feature_channels: int, decoder_channels: Sequence[int],
                          head_channels: int = 1, tiled: bool = True) -> int:
    """Rough peak bytes of accumulating and decoding on ``grid`` (fp32 volumes, inference).

    ``decoder_channels`` finest first; ``head_channels``: output channels of
    the heads at the finest scale (1 for the TSDF alone). Two moments peak:
    the accumulator's ``result()`` (sum and mean alive together, 2C values
    per voxel, plus count and weight), and the 3D CNN: the mean volume, about
    four activations per coarser scale, the heads' outputs at every scale and
    either one tile's activations (``tiled``, the default of
    :func:`reconstruct_scene`) or about four finest-scale activations (dense).
    """
    n = grid.num_voxels
    C = int(feature_channels)
    chans = list(decoder_channels)
    result = (2 * C + 2) * n * 4
    coarse = sum(4 * c * n / 8 ** i * 4 for i, c in enumerate(chans[1:], start=1))
    heads = int(head_channels) * n * 4 * 8 / 7 + n  # all scales (1 + 1/8 + ...) and the clamping masks
    if tiled:
        fine = 6 * chans[0] * min(n, 96 * 96 * 150) * 4  # one tile of at most (64 + 2 halo)^2 x 128 voxels
    else:
        fine = 4 * chans[0] * n * 4
    return int(max(result, (C + 1) * n * 4 + coarse + heads + fine))


def available_memory_bytes() -> int:
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))


@dataclass
class Reconstruction:
    scene: str
    grid: VoxelGrid
    volumes: Dict[str, np.ndarray]          # finest-scale volumes (tsdf, labels, ...)
    vertices: np.ndarray
    faces: np.ndarray
    vertex_attributes: Dict[str, np.ndarray] = field(default_factory=dict)
    notes: List[str] = field(default_factory=list)
    num_frames: int = 0
    num_skipped_frames: int = 0
    timings_s: Dict[str, float] = field(default_factory=dict)


def _check_near_vox(near_vox: Optional[int]) -> None:
    if near_vox is not None and (int(near_vox) != near_vox or int(near_vox) < 0):
        raise ValueError(f"mesh_near_prior_vox must be null or an integer >= 0, got {near_vox!r}")


def _check_min_frames(min_frames: int) -> None:
    if isinstance(min_frames, bool) or int(min_frames) != min_frames or int(min_frames) < 1:
        raise ValueError(f"mesh_prior_min_frames must be an integer >= 1, got {min_frames!r}")


def prior_reached(confidence: np.ndarray, min_frames: int = 1) -> np.ndarray:
    """The voxels a TSDF prior reached (bool): fused by at least ``min_frames`` frames' ray depths.

    ``confidence`` is the prior's second channel, ``w / (w + 2)`` of the ``w`` frames that fused each voxel
    (:func:`~atlas.accumulators.ray_cue.frames_confidence`); ``w`` is a whole number, so the threshold sits half
    a frame below ``min_frames`` and rounding of the stored confidence cannot move a voxel across it.
    """
    _check_min_frames(min_frames)
    return np.asarray(confidence) >= frames_confidence(float(min_frames) - 0.5)


def mesh_mask(views: np.ndarray, reached: Optional[np.ndarray], min_views: int,
              near_vox: Optional[int]) -> Optional[np.ndarray]:
    """The voxels a mesh cell may touch (None: all): seen by ``>= min_views`` frames (0: any), and with a prior
    (``reached``: bool, voxels the TSDF prior reached) within ``near_vox`` face-neighbour steps of a reached voxel."""
    _check_near_vox(near_vox)
    seen = views >= int(min_views) if int(min_views) > 0 else None
    if reached is not None and near_vox is not None:
        near = dilate_mask(reached, int(near_vox))
        seen = near if seen is None else seen & near
    return seen


@torch.no_grad()
def reconstruct_scene(model, scene_dir: str, num_frames: Optional[int] = None, image_size: Optional[Sequence[int]] = None,
                      chunk_frames: int = 16, fit_depth_m: float = 3.0, max_extent_m: Sequence[float] = (16.0, 16.0, 4.16),
                      max_memory_bytes: Optional[int] = None, device: str = "cpu", autocast_dtype: Optional[torch.dtype] = None,
                      log=print, check: bool = True, mesh_min_views: int = 1,
                      mesh_near_prior_vox: Optional[int] = 1, mask_colourless: bool = True,
                      mesh_prior_min_frames: int = 2) -> Reconstruction:
    """Reconstruct one scene folder (ScanNet export layout) with ``model`` (an :class:`AtlasModel`).

    ``mesh_min_views``: the mesh keeps only the cells whose 8 corner voxels were seen by at least
    this many of the frames (0: every cell). A voxel no camera saw carries no image evidence; the
    3D CNN's guess there (often "solid", as in the unobserved columns it was trained on) would
    otherwise close a false surface around the camera path (docs/results.md measures it).

    ``mesh_near_prior_vox``: with an accumulator that gives a TSDF prior (``accumulator=ray_cue``: the TSDF
    fused from each ray's depth of least photo-inconsistency, :class:`~atlas.accumulators.base.VolumeResult`),
    the mesh keeps only the cells whose 8 corner voxels lie within this many face-neighbour steps of a voxel
    the prior reached (``mesh_prior_min_frames``); None: everywhere. A surface the 3D CNN draws farther from any ray's
    evidence is a guess (on real captures the lumpy blanket over unseen space); measured in docs/results.md.
    Without a prior it does nothing. ``mesh_prior_min_frames``: a voxel counts as reached where at least this
    many frames' ray depths fused it (in its truncation band or the free space in front of it;
    :func:`prior_reached`); 1 = any. On real captures the surfaces supported by fewer frames are mostly the 3D CNN's
    guesses (docs/results.md measures 1, 2, 4 and 8; more frames trade recall for precision).

    ``mask_colourless``: with an accumulator that takes a pixel mask (``valid`` among its ``batch_keys``:
    ``accumulator=ray_cue``), the pixels darker than 16/255 in every frame (an undistortion border,
    :mod:`atlas.data.pixel_mask`) are found first, in one more pass over the frames, and left out of the
    accumulation; a capture without any is accumulated as before.

    With ``check`` the pose-convention checker (:func:`atlas.data.check.check_scene`) runs
    first: its warnings are logged, and any error raises :class:`DataError` with its report.
    """
    t0 = time.perf_counter()
    _check_near_vox(mesh_near_prior_vox)  # a bad value fails before the frames are read
    _check_min_frames(mesh_prior_min_frames)
    if check:
        report = check_scene(scene_dir, max_extent_m=tuple(max_extent_m), fit_depth_m=fit_depth_m)
        if not report.ok:
            raise DataError(report.text())
        for f in report.findings:
            log(f"atlas: pose check {f.severity}: {f.code}: {f.message}")
    scene = SceneFolder(scene_dir)
    image_size = tuple(image_size or model.cfg.get("image_size") or (640, 480))
    ids = np.asarray(scene.frame_ids)[select_frames(len(scene.frame_ids), num_frames, None)]
    if len(ids) == 0:
        raise DataError(f"{scene_dir}: no frame with a valid pose")
    poses = np.stack([scene.read_pose(i) for i in ids])
    Ks = np.stack([scene.color_intrinsics(i) for i in ids]).astype(np.float64)
    first = scene.read_color(ids[0])
    H0, W0 = first.shape[:2]
    grid, notes = fit_grid(Ks, poses, W0, H0, model.voxel_size_m,
                           multiple=model.input_multiple, fit_depth_m=fit_depth_m, max_extent_m=max_extent_m)
    for n in notes:
        log(f"atlas: {n}")
    volume_channels = model.accumulator.out_channels(model.backbone.out_channels)
    head_channels = sum(int(h.out_channels) for h in model.heads.values())  # declared by each head (Head.out_channels)
    need = estimate_memory_bytes(grid, volume_channels, list(model.decoder.out_channels)[::-1], head_channels)
    limit = max_memory_bytes or available_memory_bytes()
    if need > limit:
        raise GridTooLargeError(
            f"grid {grid.dims} at {grid.voxel_size_m} m needs about {need / 2**30:.1f} GiB, more than the "
            f"{limit / 2**30:.1f} GiB available; lower max_extent_m or use a larger voxel size")
    model.eval().to(device)
    valid = None
    if mask_colourless and "valid" in tuple(getattr(model.accumulator, "batch_keys", ())):
        colourless = colourless_pixels(scene, ids, image_size)
        if colourless is not None:
            valid = ~colourless
            note = (f"{100 * mask_share(colourless):.1f} % of the pixels are dark in every frame (an undistortion "
                    f"border?) and are left out of the accumulation")
            notes = list(notes) + [note]
            log(f"atlas: {note}")
    model.accumulator.reset(grid, device=device)
    ac = torch.autocast(device_type=device.split(":")[0], dtype=autocast_dtype) if autocast_dtype else contextlib.nullcontext()
    for start in range(0, len(ids), chunk_frames):
        frames = load_frames(scene, ids[start:start + chunk_frames], image_size)
        with ac:
            feats, K = model.extract_features(frames["images"].to(device), frames["intrinsics"].to(device))
        if valid is None:
            model.accumulator.add(feats.float(), K, frames["cam_to_world"].to(device))
        else:
            model.accumulator.add(feats.float(), K, frames["cam_to_world"].to(device), valid=valid.to(device))
    # mean: in the sum's storage, no second volume (default: result()); a plain (volume, weight) pair is wrapped
    result = volume_result(model.accumulator.take_result(), model.accumulator)
    volume, weight, prior = result.features, result.weight, result.prior
    del result
    views = weight[0].round().clamp(max=65535).to(torch.int32).cpu().numpy().reshape(grid.dims).astype(np.uint16)
    reached = None if prior is None else prior_reached(prior[1].float().cpu().numpy().reshape(grid.dims),
                                                        mesh_prior_min_frames)
    seen = mesh_mask(views, reached, mesh_min_views, mesh_near_prior_vox)
    model.accumulator.reset(grid, device=device)  # frees the running sum before the 3D CNN
    t1 = time.perf_counter()
    with ac:  # tile by tile: no full-grid finest-scale activation (same result as model.decode)
        outputs, _ = model.decode_tiled(volume[None], [grid], weight[None],
                                        prior=None if prior is None else prior[None])
    del volume, prior  # (the prior may be a view of the volume's storage)
    t2 = time.perf_counter()
    volumes: Dict[str, np.ndarray] = {}
    for head in model.heads.values():
        for k, v in head.volumes_to_save(outputs).items():
            volumes[k] = v[0].float().cpu().numpy() if v.is_floating_point() else v[0].cpu().numpy()
    tsdf = volumes["tsdf"].reshape(grid.dims)
    volumes["tsdf"] = tsdf.astype(np.float32)
    volumes["views"] = views  # frames that saw each voxel
    verts, faces = tsdf_to_mesh(tsdf, grid, observed=seen)
    attrs: Dict[str, np.ndarray] = {}
    for head in model.heads.values():
        attrs.update(head.vertex_attributes(outputs, verts, grid, 0))
    t3 = time.perf_counter()
    return Reconstruction(scene=Path(scene_dir).name, grid=grid, volumes=volumes, vertices=verts, faces=faces,
                          vertex_attributes=attrs, notes=notes, num_frames=len(ids),
                          num_skipped_frames=int(getattr(scene, "num_invalid_poses", 0)),
                          timings_s={"frames": t1 - t0, "decode": t2 - t1, "mesh": t3 - t2})


def save_reconstruction(rec: Reconstruction, out_dir: str) -> Tuple[Path, Path]:
    """Write ``<out>/<scene>.ply`` and ``<out>/<scene>.npz`` atomically.

    With a semantic head (vertex labels and colours) also ``<scene>_semantic.ply`` (the same mesh, vertex
    colours in the NYU40 palette of :func:`atlas.semantics.labels.label_colors`) and its legend
    ``<scene>_semantic_legend.png``; the geometry mesh then carries the labels as a vertex property only.

    The ``.npz`` holds the saved volumes and the grid in the one schema of
    predictions and ground truth (:func:`atlas.geometry.grid.grid_to_arrays`:
    ``origin_m``, ``voxel_size_m``, ``dims``), plus the keys files written
    before had (``origin``, ``voxel_size``, same values) for older readers.
    """
    out = Path(out_dir)
    attrs = dict(rec.vertex_attributes)
    colors = attrs.pop("colors", None)
    ply = out / f"{rec.scene}.ply"
    npz = out / f"{rec.scene}.npz"
    arrays = {k: v for k, v in rec.volumes.items()}
    arrays.update(grid_to_arrays(rec.grid, legacy=True))
    save_npz_atomic(npz, arrays)
    labels = attrs.get("label")
    if labels is not None and colors is not None:
        # with a semantic head: the geometry mesh keeps each vertex's label as a property (what evaluate.py
        # reads), and the semantic mesh beside it is coloured by class, with its legend
        write_ply(ply, rec.vertices, rec.faces, vertex_properties=attrs)
        write_ply(out / f"{rec.scene}{SEMANTIC_SUFFIX}.ply", rec.vertices, rec.faces, colors=colors,
                  vertex_properties=attrs)
        write_legend(out / f"{rec.scene}{SEMANTIC_SUFFIX}_legend.png", labels, title=f"{rec.scene}: predicted classes")
    else:
        write_ply(ply, rec.vertices, rec.faces, colors=colors, vertex_properties=attrs or None)
    return ply, npz
