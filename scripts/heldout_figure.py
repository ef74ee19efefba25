"""The README's picture: the best and the worst held-out room of an evaluation, GT | prediction | error.

    python scripts/heldout_figure.py [eval_dir=outputs/ship_eval] [title="weights/synthetic.ckpt ..."]
        [out=docs/img/shipped_heldout.png]

Reads ``<eval_dir>/metrics_atlas_fixed.json`` (per-room F) and the pictures ``evaluate.py`` drew
(``pictures/<room>_gt.png``, ``<room>_atlas.png``, ``<room>_atlas_error.png``), and lays the best
and the worst room out with matplotlib. Written atomically.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from atlas.runtime.cli import tool_args  # noqa: E402


def main(argv=None) -> None:
    args = tool_args(argv, {"eval_dir": "outputs/ship_eval", "out": "docs/img/shipped_heldout.png",
                           "title": "weights/synthetic.ckpt on held-out rooms (best and worst of four), ceiling cut away"},
                    __doc__)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.image as mpimg
    import matplotlib.pyplot as plt

    ev = Path(args["eval_dir"])
    per = json.loads((ev / "metrics_atlas_fixed.json").read_text())["per_scene"]["atlas"]
    ranked = sorted(per, key=lambda r: per[r]["fscore"], reverse=True)
    rooms = [ranked[0], ranked[-1]]
    fig, axes = plt.subplots(len(rooms), 3, figsize=(10.5, 3.0 * len(rooms)))
    for row, room in zip(axes, rooms):
        for ax, (suffix, label) in zip(row, [("gt", f"{room}: ground truth"),
                                             ("atlas", f"prediction, F {per[room]['fscore']:.2f}"),
                                             ("atlas_error", "its error (blue 0, red >= 2x threshold)")]):
            ax.imshow(mpimg.imread(str(ev / "pictures" / f"{room}_{suffix}.png")))
            ax.set_title(label, fontsize=9)
            ax.axis("off")
    fig.suptitle(str(args["title"]), fontsize=10)
    fig.tight_layout()
    out = ROOT / str(args["out"])
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name("." + out.name + ".tmp.png")
    fig.savefig(str(tmp), dpi=80)
    tmp.replace(out)
    print(f"heldout_figure: {out} ({', '.join(rooms)})")


if __name__ == "__main__":
    main()
