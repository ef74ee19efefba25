"""Command line of the synthetic scene generator (``python -m atlas.data.synthetic``)."""

from __future__ import annotations

import sys
from typing import Any, Dict, Optional, Sequence

from ...io import DataError
from .writer import DEFAULT_OPTIONS, generate_scenes

CLI_HELP = """\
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
  gt_voxel_sizes_m=0.08,0.16,0.32   GT TSDF scales to prepare ("none" for none)
  overwrite=false       regenerate complete scenes too
"""


def _parse_value(key: str, text: str) -> Any:
    low = text.strip().lower()
    if key == "gt_voxel_sizes_m":
        if low in ("", "none", "null", "[]"):
            return []
        return [float(v) for v in low.strip("[]()").split(",") if v.strip()]
    if key == "out":
        return text
    if low in ("none", "null"):
        return None
    if low in ("true", "false"):
        return low == "true"
    for conv in (int, float):
        try:
            return conv(text)
        except ValueError:
            pass
    return text


def main(argv: Optional[Sequence[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if any(a in ("-h", "--help", "help") for a in argv):
        print(CLI_HELP, end="")
        return 0
    kwargs: Dict[str, Any] = {}
    allowed = {"out", "num_scenes", "seed", "first_index", "gt_voxel_sizes_m", "overwrite", *DEFAULT_OPTIONS}
    for a in argv:
        if "=" not in a:
            print(f"error: expected key=value, got {a!r}\n\n{CLI_HELP}", file=sys.stderr, end="")
            return 2
        k, v = a.split("=", 1)
        k = k.lstrip("-+")
        if k not in allowed:
            print(f"error: unknown option {k!r}\n\n{CLI_HELP}", file=sys.stderr, end="")
            return 2
        kwargs[k] = _parse_value(k, v)
    if "out" not in kwargs:
        print(f"error: out=DIR is required\n\n{CLI_HELP}", file=sys.stderr, end="")
        return 2
    out = kwargs.pop("out")
    num = int(kwargs.pop("num_scenes", 1))
    seed = int(kwargs.pop("seed", 0))
    try:
        generate_scenes(out, num, seed, verbose=True, **kwargs)
    except DataError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    return 0
