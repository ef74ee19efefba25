"""Evaluate reconstructions under the protocols in use (see docs/evaluation.md):

    python evaluate.py pred=DIR data=DATA_ROOT [scenes=[a,b]] [protocol=atlas|atlas_fixed|occlusion_mask|all]
                       [baselines=[gt_fusion,mvs]] [points=dense|vertices|samples] [threshold_m=0.05]
    python evaluate.py ckpt=CKPT pred=OUT data=DATA_ROOT scenes=[a,b] [reconstruct.num_frames=25]
    python evaluate.py -m ckpt=CKPT pred=OUT data=DATA_ROOT scenes=[a,b] reconstruct.num_frames=10,25,50,100,all

DIR holds <scene>.ply (+ <scene>.npz) from reconstruct.py; writes metrics_<protocol>.{json,csv,md}
(metrics.* too for a single protocol), pictures/ and report.md. A multirun aggregates its jobs
into OUT/sweep/ablation.{md,png}.
"""

from atlas.runtime.threads import prepare_openmp

prepare_openmp()  # before torch loads OpenMP: the wait policy (omp_wait_policy=, OMP_WAIT_POLICY)

import hydra  # noqa: E402
from omegaconf import DictConfig  # noqa: E402


@hydra.main(version_base="1.3", config_path="conf/tools", config_name="evaluate")
def main(cfg: DictConfig) -> None:
    from atlas.runtime.cli import exit_on_input_error
    from atlas.inference.evaluate_cli import run_from_config

    exit_on_input_error(run_from_config, cfg)  # bad input: one "error: ..." line, exit 1 (HYDRA_FULL_ERROR=1: traceback)


if __name__ == "__main__":
    main()
