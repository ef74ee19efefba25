"""\
usage: python -m atlas.data.synthetic out=DIR num_scenes=N seed=S [key=value ...]

Render procedural indoor scenes in ScanNet's export layout (synth_XXXX folders).

  out=DIR               dataset folder (required)
  num_scenes=N          number of scenes (default 1)
  seed=S                base seed; scene i depends only on (seed, i) (default 0)
  first_index=I         index of the first scene (default 0)
  width=320 height=240  image size in pixels
  num_frames=N          frames per scene (default: drawn in [min_frames, max_frames])
  min_frames=80 max_frames=150
  max_edge_m=0.10       longest GT-mesh edge, metres
  l_shape_prob=0.4      probability of an L-shaped room
  jpeg_quality=90
  occluders=0           extra free-standing dividers / tall furniture per room
  gt_voxel_sizes_m=[0.08,0.16,0.32]  GT TSDF scales to prepare ([] for none)
  overwrite=false       regenerate complete scenes too
"""

from __future__ import annotations

import sys
from typing import Any, Callable, Dict, List, Optional, Sequence

from atlas.runtime.cli import print_error, tool_args
from atlas.runtime.io import DataError
from atlas.data.synthetic.writer import DEFAULT_GT_VOXEL_SIZES_M, DEFAULT_OPTIONS, generate_scenes

CLI_HELP = __doc__

#: argument types the defaults do not tell (the rest are typed from their defaults)
TYPES: Dict[str, Any] = {"num_frames": Optional[int], "gt_voxel_sizes_m": List[float]}


def parse_args(argv: Optional[Sequence[str]] = None) -> Dict[str, Any]:
    """The generator's arguments (``key=value``) over their defaults; bad ones exit with one ``error:`` line."""
    argv = list(sys.argv[1:] if argv is None else argv)
    defaults: Dict[str, Any] = {"out": ..., "num_scenes": 1, "seed": 0, "first_index": 0,
                                "gt_voxel_sizes_m": list(DEFAULT_GT_VOXEL_SIZES_M), "overwrite": False,
                                **DEFAULT_OPTIONS}
    return tool_args(argv, defaults, CLI_HELP, types=TYPES)


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Generate the scenes; returns the exit status (0 done or ``--help``, 1 bad data, 2 bad arguments)."""
    try:
        kwargs = parse_args(argv)
    except SystemExit as stop:  # --help, or a bad argument (its error line is printed)
        return int(stop.code or 0)
    out = kwargs.pop("out")
    num = kwargs.pop("num_scenes")
    seed = kwargs.pop("seed")
    try:
        generate_scenes(out, num, seed, verbose=True, **kwargs)
    except DataError as err:
        print_error(err)
        return 1
    return 0
