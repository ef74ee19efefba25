"""Train Atlas. Examples:

    python train.py                                       # CPU recipe on the built-in synthetic scenes
    python train.py backbone=resnet50_fpn heads=[tsdf,semseg]
    python train.py experiment=paper data=scannet ...      # the paper's recipe (GPUs)
    python train.py --cfg job                             # print the composed config
"""

from atlas.runtime.threads import prepare_openmp

prepare_openmp()  # before torch loads OpenMP: the wait policy (omp_wait_policy=, OMP_WAIT_POLICY)

import hydra  # noqa: E402
from omegaconf import DictConfig  # noqa: E402


@hydra.main(version_base="1.3", config_path="conf", config_name="train")
def main(cfg: DictConfig) -> None:
    from atlas.training.run import run_training

    run_training(cfg)


if __name__ == "__main__":
    main()
