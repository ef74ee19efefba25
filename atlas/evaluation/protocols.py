"""The evaluation protocols in use, by name; every result file records the one it used.

* ``atlas`` -- the paper's (SPEC §8) with precision and recall the right way
  round: the *prediction* is trimmed by rendering its depth at the GT poses
  and re-fusing it; the ground-truth surface is used whole.
* ``atlas_fixed`` -- the same, and the *ground truth* is trimmed the same way
  (rendered at the GT poses, re-fused, re-meshed), so both sides are the
  double-walled, view-limited surfaces the trimming produces.
* ``occlusion_mask`` -- as in later work: nothing is re-fused; predicted and
  GT points lying in space no camera observed (GT TSDF voxel unobserved,
  ``t* = 1``, or outside the GT grid) are dropped, nearest-neighbour
  distances are clamped at ``clamp_m`` (1 m), and a scene without a
  prediction scores worst-case instead of stopping the evaluation.

Points on a surface (``points``), for every protocol:

* ``dense`` (default): the surface sampled at ``point_voxel_m / 2`` spacing,
  then one point per ``point_voxel_m`` cube -- the paper's "vertices after
  2 cm downsampling" made independent of the mesh's own vertex spacing;
* ``vertices``: the mesh vertices after ``point_voxel_m`` downsampling,
  literally as the paper (fine for meshes at least as dense as 2 cm);
* ``samples``: ``num_samples`` (200k) area-weighted random surface points
  with a fixed ``seed``, as later work.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Dict, List, Optional, Sequence

__all__ = ["Protocol", "PROTOCOLS", "POINT_MODES", "get_protocol", "parse_protocols"]

POINT_MODES = ("dense", "vertices", "samples")


@dataclass(frozen=True)
class Protocol:
    """What a protocol does to the prediction and the ground truth before scoring.

    Attributes:
        name: the name recorded with every number.
        trim_pred: re-fuse the prediction's rendered depth to cut unobserved geometry.
        trim_gt: trim the ground-truth mesh the same way.
        occlusion_mask: drop points (both sides) in space that no camera observed.
        clamp_m: cap on nearest-neighbour distances (metres) before Acc / Comp, or None.
        missing_is_worst: a missing prediction scores worst-case (else it is an error).
    """

    name: str
    trim_pred: bool
    trim_gt: bool
    occlusion_mask: bool
    clamp_m: Optional[float]
    missing_is_worst: bool

    def to_dict(self) -> Dict[str, object]:
        return asdict(self)


PROTOCOLS: Dict[str, Protocol] = {
    "atlas": Protocol("atlas", trim_pred=True, trim_gt=False, occlusion_mask=False, clamp_m=None, missing_is_worst=False),
    "atlas_fixed": Protocol("atlas_fixed", trim_pred=True, trim_gt=True, occlusion_mask=False, clamp_m=None,
                            missing_is_worst=False),
    "occlusion_mask": Protocol("occlusion_mask", trim_pred=False, trim_gt=False, occlusion_mask=True, clamp_m=1.0,
                               missing_is_worst=True),
}


def get_protocol(name: str) -> Protocol:
    """The protocol called ``name``; a ValueError listing the known ones otherwise."""
    try:
        return PROTOCOLS[str(name)]
    except KeyError:
        raise ValueError(f"unknown evaluation protocol {name!r}; known: {', '.join(PROTOCOLS)}") from None


def parse_protocols(value: "str | Sequence[str]") -> List[Protocol]:
    """``"atlas"``, ``"atlas,occlusion_mask"``, ``"all"`` or a list of names -> protocols, in order."""
    if isinstance(value, str):
        names = list(PROTOCOLS) if value == "all" else [v.strip() for v in value.split(",") if v.strip()]
    else:
        names = [str(v) for v in value]
    if not names:
        raise ValueError("no evaluation protocol given")
    return [get_protocol(n) for n in names]
