"""Reconstruct a mesh from a posed image sequence:

    python reconstruct.py ckpt=PATH scene=SCENE_DIR out=DIR [num_frames=N]

writes DIR/<scene>.ply (coloured by semantic label when the model has the
semseg head) and DIR/<scene>.npz (tsdf, origin, voxel_size, labels).
"""

from atlas.runtime.threads import prepare_openmp

prepare_openmp()  # before torch loads OpenMP: the wait policy (omp_wait_policy=, OMP_WAIT_POLICY)

import hydra  # noqa: E402
from omegaconf import DictConfig  # noqa: E402


@hydra.main(version_base="1.3", config_path="conf", config_name="reconstruct")
def main(cfg: DictConfig) -> None:
    from atlas.runtime.cli import exit_on_input_error
    from atlas.inference.run import run

    exit_on_input_error(run, cfg)  # bad input: one "error: ..." line, exit status 1 (HYDRA_FULL_ERROR=1: traceback)


if __name__ == "__main__":
    main()
