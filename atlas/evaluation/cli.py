"""``evaluate.py``'s configuration -> :func:`atlas.evaluation.run.evaluate_predictions` (optionally reconstructing first)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, List, Optional

from omegaconf import DictConfig, OmegaConf


def _num_frames(value: Any) -> Optional[int]:
    """``null`` / ``all`` -> None (every frame); else a positive int."""
    if value is None or str(value).lower() in ("all", "none", "null"):
        return None
    n = int(value)
    if n <= 0:
        raise ValueError(f"reconstruct.num_frames must be positive or 'all', got {value!r}")
    return n


def _output_dir(cfg: DictConfig) -> Path:
    try:
        from hydra.core.hydra_config import HydraConfig

        return Path(HydraConfig.get().runtime.output_dir)
    except (ImportError, ValueError):
        return Path(cfg.pred)


def reconstruct_all(ckpt: str, data: str, scenes: List[str], out: Path, num_frames: Optional[int], precision: str,
                    chunk_frames: int) -> Dict[str, Any]:
    """Reconstruct every scene with the checkpoint into ``out``; returns the parameters to record."""
    import torch

    from ..reconstruction import reconstruct_scene, save_reconstruction
    from ..reconstruction_cli import load_model

    model = load_model(ckpt)
    dtype = {"bf16": torch.bfloat16, "16": torch.float16}.get(str(precision))
    for scene in scenes:
        rec = reconstruct_scene(model, str(Path(data) / scene), num_frames=num_frames, autocast_dtype=dtype,
                                chunk_frames=chunk_frames)
        save_reconstruction(rec, str(out))
        print(f"evaluate: reconstructed {scene} from {rec.num_frames} frames -> {out / (scene + '.ply')}")
    return {"checkpoint": str(ckpt), "train_num_frames": model.cfg.get("num_frames"), "precision": str(precision)}


def run_from_config(cfg: DictConfig) -> None:
    from .run import evaluate_predictions

    if cfg.get("torch_threads"):
        import torch

        torch.set_num_threads(int(cfg.torch_threads))
    out = _output_dir(cfg)
    scenes = list(cfg.scenes) if cfg.scenes else None
    num_frames = _num_frames(cfg.reconstruct.num_frames)
    extra: Dict[str, Any] = {"num_frames": "all" if num_frames is None else num_frames}
    if cfg.ckpt:
        if scenes is None:
            scenes = sorted(p.name for p in Path(cfg.data).iterdir() if (p / "gt").is_dir())
        extra.update(reconstruct_all(cfg.ckpt, cfg.data, scenes, out, num_frames, cfg.reconstruct.precision,
                                     int(cfg.reconstruct.chunk_frames)))
        pred_dir = out
    else:
        pred_dir = Path(cfg.pred)
        if scenes is None:
            scenes = sorted({p.stem for p in pred_dir.glob("*.ply")} | {p.stem for p in pred_dir.glob("*.npz")})
        if not scenes:
            raise SystemExit(f"evaluate: no <scene>.ply predictions in {pred_dir}")
    baselines = list(cfg.baselines or [])
    if cfg.upper_bound and "gt_fusion" not in baselines:
        baselines.insert(0, "gt_fusion")
    protocol = cfg.protocol if isinstance(cfg.protocol, str) else list(cfg.protocol)
    evaluate_predictions(
        str(pred_dir), str(cfg.data), scenes, str(out), protocol=protocol, method=str(cfg.method),
        baselines=baselines, mvs_options=OmegaConf.to_container(cfg.mvs), pictures=bool(cfg.pictures),
        extra_params=extra, trim=bool(cfg.trim), threshold_m=cfg.threshold_m, max_depth_m=float(cfg.max_depth_m),
        trunc_vox=float(cfg.trunc_vox), point_voxel_m=float(cfg.point_voxel_m), points=str(cfg.points),
        num_samples=int(cfg.num_samples), seed=int(cfg.seed), gt_surface=str(cfg.gt_surface),
        frame_step=int(cfg.frame_step), depth_metrics=bool(cfg.depth_metrics))
