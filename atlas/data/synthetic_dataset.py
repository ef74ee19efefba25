"""The built-in synthetic dataset: procedural rooms, generated on first use."""

from __future__ import annotations

from pathlib import Path
from typing import Any, List, Optional, Sequence, Tuple

from atlas.runtime.io import DataError
from atlas.data.base import DATASETS
from atlas.data.scenes import SceneDataset


def synthetic_split(num_scenes: int, val_scenes: int) -> Tuple[List[str], List[str]]:
    """The room names of the training and the held-out split: the last ``val_scenes`` of ``num_scenes`` are held out."""
    if not 0 < val_scenes < num_scenes:
        raise DataError(f"synthetic dataset: need 0 < val_scenes ({val_scenes}) < num_scenes ({num_scenes})")
    from atlas.data.synthetic import scene_name

    names = [scene_name(i) for i in range(int(num_scenes))]
    return names[: num_scenes - val_scenes], names[num_scenes - val_scenes:]


@DATASETS.register("synthetic")
class SyntheticDataset(SceneDataset):
    """:class:`SceneDataset` over ``num_scenes`` generated rooms; the last ``val_scenes`` are held out.

    :meth:`prepare` (called once, by rank 0) generates missing scenes and their
    ground truth at the needed voxel sizes; generation is deterministic in
    ``seed`` and resumable.
    """

    def __init__(self, root: str, num_scenes: int = 60, val_scenes: int = 4, seed: int = 0,
                 split: str = "train", generator: Optional[dict] = None, **kwargs: Any) -> None:
        train, held_out = synthetic_split(num_scenes, val_scenes)
        scenes = train if split == "train" else held_out
        super().__init__(root, scenes=scenes, split=split, seed=seed, **kwargs)

    @staticmethod
    def prepare(root: str, num_scenes: int = 60, seed: int = 0, gt_voxel_sizes_m: Sequence[float] = (0.08,),
                generator: Optional[dict] = None, **unused: Any) -> None:
        from atlas.data.synthetic import generate_scenes

        generate_scenes(Path(root), num_scenes, seed, gt_voxel_sizes_m=list(gt_voxel_sizes_m), verbose=True,
                        **(generator or {}))
