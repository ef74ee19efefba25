"""Evaluate reconstructions (the "atlas" protocol: trimmed prediction, Prec/Recall the right way round):

    python evaluate.py pred=DIR data=DATA_ROOT [scenes=[a,b]] [threshold_m=0.12] [upper_bound=true]

DIR holds <scene>.npz / <scene>.ply from reconstruct.py; writes DIR/metrics.{json,csv,md}.
"""

import hydra
from omegaconf import DictConfig


@hydra.main(version_base="1.3", config_path="conf/tools", config_name="evaluate")
def main(cfg: DictConfig) -> None:
    from pathlib import Path

    from atlas.evaluation.report import write_report
    from atlas.evaluation.scene_eval import SceneEvaluator, load_prediction

    pred = Path(cfg.pred)
    scenes = list(cfg.scenes) if cfg.scenes else sorted(p.stem for p in pred.glob("*.npz"))
    if not scenes:
        raise SystemExit(f"evaluate: no <scene>.npz predictions in {pred}")
    results = {"atlas": {}}
    if cfg.upper_bound:
        results["tsdf fusion of true depth"] = {}
    params = None
    for scene in scenes:
        tsdf, grid, verts, faces = load_prediction(str(pred), scene)
        ev = SceneEvaluator(str(Path(cfg.data) / scene), grid.voxel_size_m, threshold_m=cfg.threshold_m,
                            max_depth_m=cfg.max_depth_m, point_voxel_m=cfg.point_voxel_m)
        params = ev.params
        results["atlas"][scene] = ev.evaluate(tsdf, grid, verts, faces, trim=cfg.trim)
        if cfg.upper_bound:
            results["tsdf fusion of true depth"][scene] = ev.fusion_upper_bound(grid)
        print(scene, {k: round(v, 4) for k, v in results["atlas"][scene].items()})
    paths = write_report(str(pred), results, params)
    print(paths["md"].read_text())


if __name__ == "__main__":
    main()
