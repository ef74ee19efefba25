"""``evaluate.py``'s configuration -> :func:`atlas.evaluation.run.evaluate_predictions`.

With ``ckpt=`` the scenes are first reconstructed by :func:`atlas.inference.run.reconstruct_all`. Driving
both the reconstruction and the evaluation, this module stands above both: :mod:`atlas.evaluation` imports
nothing from :mod:`atlas.inference`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, Optional

from omegaconf import DictConfig, OmegaConf

from atlas.semantics.labels import SEMANTIC_SUFFIX
from atlas.runtime.threads import apply_torch_threads
from atlas.evaluation.run import evaluate_predictions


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


def run_from_config(cfg: DictConfig) -> None:
    apply_torch_threads(cfg.get("torch_threads", "auto"), log=print)
    out = _output_dir(cfg)
    scenes = list(cfg.scenes) if cfg.scenes else None
    num_frames = _num_frames(cfg.reconstruct.num_frames)
    extra: Dict[str, Any] = {"num_frames": "all" if num_frames is None else num_frames}
    if cfg.ckpt:
        # the model only with ckpt=: scoring files needs no model, so evaluate.py pred=... does not load it
        from atlas.inference.run import reconstruct_all, reconstruct_options

        if scenes is None:
            scenes = sorted(p.name for p in Path(cfg.data).iterdir() if (p / "gt").is_dir())
        extra.update(reconstruct_all(cfg.ckpt, cfg.data, scenes, out, num_frames, cfg.reconstruct.precision,
                                     int(cfg.reconstruct.chunk_frames), **reconstruct_options(cfg.reconstruct)))
        pred_dir = out
    else:
        pred_dir = Path(cfg.pred)
        if scenes is None:
            scenes = sorted(({p.stem for p in pred_dir.glob("*.ply")} | {p.stem for p in pred_dir.glob("*.npz")})
                            - {p.stem for p in pred_dir.glob(f"*{SEMANTIC_SUFFIX}.ply")})  # a semantic mesh is no scene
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
