"""Prepare raw data for training or reconstruction:

    python prepare_data.py dataset=scannet path=RAW out=PREPARED [scenes=[a,b]] [frame_stride=k] [num_workers=2]
    python prepare_data.py dataset=colmap path=COLMAP_PROJECT out=SCENE_DIR [images=DIR] [fix=[gravity,scale]]
    python prepare_data.py dataset=transforms path=transforms.json out=SCENE_DIR
    python prepare_data.py dataset=arkit path=EXPORT_DIR out=SCENE_DIR

Any dataset registered in ``atlas.datasets`` with a ``from_raw`` function
works (plugins included); see docs/data.md for the formats.
"""

import hydra
from omegaconf import DictConfig


@hydra.main(version_base="1.3", config_path="conf/tools", config_name="prepare_data")
def main(cfg: DictConfig) -> None:
    import sys

    from atlas.data.prepare_cli import run

    sys.exit(run(cfg))


if __name__ == "__main__":
    main()
