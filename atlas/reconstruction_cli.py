"""``reconstruct.py``: load a checkpoint, reconstruct one scene, write mesh and volumes."""

from __future__ import annotations

import json
from pathlib import Path

import torch
from omegaconf import DictConfig

from .checkpoint_io import load_model as _load_checkpoint_model
from .io import ensure_writable_dir, write_json_atomic
from .model import AtlasModel
from .reconstruction import reconstruct_scene, save_reconstruction


def load_model(ckpt: str, device: str = "cpu") -> AtlasModel:
    """The model of a checkpoint: read with ``weights_only=True``, its parts checked against the registries."""
    return _load_checkpoint_model(ckpt, map_location=device)


def run(cfg: DictConfig) -> None:
    if cfg.get("torch_threads"):
        torch.set_num_threads(int(cfg.torch_threads))
    ensure_writable_dir(cfg.out)  # an unwritable output folder fails now, before the expensive work
    model = load_model(cfg.ckpt, cfg.device)
    dtype = {"bf16": torch.bfloat16, "16": torch.float16, "32": None, "fp32": None}[str(cfg.precision)]
    rec = reconstruct_scene(model, cfg.scene, num_frames=cfg.num_frames, image_size=cfg.image_size,
                            chunk_frames=int(cfg.chunk_frames), fit_depth_m=float(cfg.fit_depth_m),
                            max_extent_m=list(cfg.max_extent_m), device=cfg.device, autocast_dtype=dtype,
                            check=bool(cfg.get("check", True)))
    ply, npz = save_reconstruction(rec, cfg.out)
    info = {"scene": rec.scene, "grid": rec.grid.to_dict(), "num_frames": rec.num_frames,
            "skipped_frames_invalid_pose": rec.num_skipped_frames, "clipped": rec.notes,
            "num_vertices": int(len(rec.vertices)), "num_faces": int(len(rec.faces)), "timings_s": rec.timings_s}
    write_json_atomic(Path(cfg.out) / f"{rec.scene}.json", info)
    print(f"atlas: wrote {ply} and {npz} ({len(rec.vertices)} vertices, {rec.num_frames} frames"
          f"{', ' + str(rec.num_skipped_frames) + ' frames skipped (invalid pose)' if rec.num_skipped_frames else ''})")
    print(json.dumps(rec.timings_s))
