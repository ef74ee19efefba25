"""``reconstruct.py``: load a checkpoint, reconstruct one scene, write mesh and volumes."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Dict, List, Optional

from omegaconf import DictConfig

from atlas.model.checkpoint import load_model as _load_checkpoint_model
from atlas.runtime.io import ensure_writable_dir, write_json_atomic
from atlas.model.module import AtlasModel
from atlas.inference.reconstruction import reconstruct_scene, save_reconstruction
from atlas.runtime.precision import autocast_dtype, precision_name
from atlas.runtime.threads import apply_torch_threads


def load_model(ckpt: str, device: str = "cpu") -> AtlasModel:
    """The model of a checkpoint: read with ``weights_only=True``, its parts checked against the registries."""
    return _load_checkpoint_model(ckpt, map_location=device)


def run(cfg: DictConfig) -> None:
    apply_torch_threads(cfg.get("torch_threads", "auto"), log=print)
    ensure_writable_dir(cfg.out)  # an unwritable output folder fails now, before the expensive work
    dtype = autocast_dtype(cfg.precision)  # a bad precision fails now, before the model loads
    model = load_model(cfg.ckpt, cfg.device)
    rec = reconstruct_scene(model, cfg.scene, num_frames=cfg.num_frames, image_size=cfg.image_size,
                            chunk_frames=int(cfg.chunk_frames), fit_depth_m=float(cfg.fit_depth_m),
                            max_extent_m=list(cfg.max_extent_m), device=cfg.device, autocast_dtype=dtype,
                            check=bool(cfg.get("check", True)), **reconstruct_options(cfg))
    ply, npz = save_reconstruction(rec, cfg.out)
    info = {"scene": rec.scene, "grid": rec.grid.to_dict(), "num_frames": rec.num_frames,
            "skipped_frames_invalid_pose": rec.num_skipped_frames, "clipped": rec.notes,
            "precision": precision_name(dtype), "num_vertices": int(len(rec.vertices)), "num_faces": int(len(rec.faces)), "timings_s": rec.timings_s}
    write_json_atomic(Path(cfg.out) / f"{rec.scene}.json", info)
    print(f"atlas: wrote {ply} and {npz} ({len(rec.vertices)} vertices, {rec.num_frames} frames"
          f"{', ' + str(rec.num_skipped_frames) + ' frames skipped (invalid pose)' if rec.num_skipped_frames else ''})")
    print(json.dumps(rec.timings_s))


def reconstruct_all(ckpt: str, data: str, scenes: List[str], out: Path, num_frames: Optional[int], precision: str,
                    chunk_frames: int, mesh_min_views: int = 1, mesh_near_prior_vox: Optional[int] = 1,
                    mask_colourless: bool = True, mesh_prior_min_frames: int = 2) -> Dict[str, Any]:
    """Reconstruct every scene with the checkpoint into ``out``; returns the parameters to record.

    The reconstruct step of ``evaluate.py ckpt=...`` (:mod:`atlas.inference.evaluate_cli`), which then scores the files.
    """
    dtype = autocast_dtype(precision)
    model = load_model(ckpt)
    for scene in scenes:
        rec = reconstruct_scene(model, str(Path(data) / scene), num_frames=num_frames, autocast_dtype=dtype,
                                chunk_frames=chunk_frames, mesh_min_views=mesh_min_views,
                                mesh_near_prior_vox=mesh_near_prior_vox, mask_colourless=bool(mask_colourless),
                                mesh_prior_min_frames=int(mesh_prior_min_frames))
        save_reconstruction(rec, str(out))
        print(f"evaluate: reconstructed {scene} from {rec.num_frames} frames -> {out / (scene + '.ply')}")
    return {"checkpoint": str(ckpt), "train_num_frames": model.cfg.get("num_frames"), "precision": precision_name(dtype),
            "mesh_min_views": int(mesh_min_views), "mesh_near_prior_vox": mesh_near_prior_vox,
            "mask_colourless": bool(mask_colourless), "mesh_prior_min_frames": int(mesh_prior_min_frames)}


RECONSTRUCT_KEYS = ("mesh_min_views", "mesh_near_prior_vox", "mesh_prior_min_frames", "mask_colourless")


def reconstruct_options(cfg) -> Dict[str, Any]:
    """The meshing and pixel-mask options a config sets (:data:`RECONSTRUCT_KEYS`); a key it lacks keeps
    :func:`~atlas.inference.reconstruction.reconstruct_scene`'s default (a hand-built config may name none)."""
    return {k: cfg[k] for k in RECONSTRUCT_KEYS if k in cfg}
