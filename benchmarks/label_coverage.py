"""How much of the GT surface band carries a label, at each scale.

    python benchmarks/label_coverage.py [data=data/synthetic] [scenes=[synth_0000,...]]
        [voxel_sizes_m=[0.08,0.16,0.32]] [out=benchmarks/results/label_coverage.md]

The GT labels a voxel by the labelled mesh within 5 cm of its centre (SPEC §4). The semantic loss is applied
to the band voxels (``|tsdf| < 1``) that carry a label, and a reconstruction labels each mesh vertex from its
nearest voxel, which lies in the band. This prints, per voxel size, the share of band voxels labelled in the
scenes' GT volumes, summed over the scenes. No model, no training: numpy on the GT files. (The shares after
carrying the labels 1-3 face steps through the band, the measured and removed ``label_spread`` of the
``semseg`` head, came from this script at commit ``cba1d23``; docs/results.md "Semantics".)
"""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from atlas.data.prepare import load_scene_gt  # noqa: E402
from atlas.data.scene import SceneFolder  # noqa: E402
from atlas.runtime.cli import tool_args  # noqa: E402
from atlas.runtime.io import write_text_atomic  # noqa: E402


def main(argv=None) -> None:
    args = tool_args(argv, {"data": "data/synthetic", "scenes": None, "voxel_sizes_m": [0.08, 0.16, 0.32],
                            "out": "benchmarks/results/label_coverage.md"}, __doc__)
    root = Path(args["data"])
    scenes = args["scenes"] or sorted(p.name for p in root.iterdir() if (p / "scene.json").is_file())
    rows = []
    for vs in args["voxel_sizes_m"]:
        band_total, labelled = 0, 0
        for name in scenes:
            _, tsdf, labels = load_scene_gt(SceneFolder(root / name), float(vs))
            if labels is None:
                continue
            band = np.abs(tsdf) < 1
            band_total += int(band.sum())
            labelled += int(((labels > 0) & band).sum())
        rows.append((vs, band_total, labelled / max(1, band_total)))
    lines = [f"# Labelled share of the GT surface band ({len(scenes)} scenes of `{root}`)", "",
             "`python benchmarks/label_coverage.py` (GT labels within 5 cm of the labelled mesh, SPEC §4)", "",
             "| voxel | band voxels | labelled share |", "|---|---|---|"]
    for vs, n, share in rows:
        lines.append(f"| {vs * 100:.0f} cm | {n} | {share:.3f} |")
    text = "\n".join(lines) + "\n"
    print(text)
    out = Path(args["out"])
    out.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out, text)


if __name__ == "__main__":
    main()
