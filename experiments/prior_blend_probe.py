"""Does blending the 3D CNN's TSDF with the ray cue's own TSDF prior help? (measured, did not pay; removed after)

    python experiments/prior_blend_probe.py CKPT DATA SCENE,SCENE,... BLEND,BLEND,... TAG

Reconstructs each scene with ``reconstruct_scene(..., mesh_near_prior_vox=1, prior_blend=b)``: where the prior
reached, the meshed TSDF is ``(1 - b c) model + b c prior`` (``c`` the prior's confidence); scores with
``evaluate.py protocol=atlas_fixed``; prints the mean and per-scene F.
"""

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from atlas.inference.reconstruction import reconstruct_scene, save_reconstruction  # noqa: E402
from atlas.inference.run import load_model  # noqa: E402


def main() -> None:
    ckpt, data, scenes, blends, tag = sys.argv[1], sys.argv[2], sys.argv[3].split(","), \
        [float(b) for b in sys.argv[4].split(",")], sys.argv[5]
    model = load_model(ckpt)
    for b in blends:
        out = Path(f"/tmp/blend/{tag}_{b}")
        for s in scenes:
            rec = reconstruct_scene(model, f"{data}/{s}", mesh_near_prior_vox=1, prior_blend=b, log=lambda *a: None,
                                    check=False)
            save_reconstruction(rec, str(out))
        subprocess.run([sys.executable, str(ROOT / "evaluate.py"), f"pred={out}", f"data={data}",
                        f"scenes=[{','.join(scenes)}]", "protocol=atlas_fixed", "pictures=false"], check=True,
                       stdout=subprocess.DEVNULL, cwd=str(ROOT))
        rec = json.loads((out / "metrics_atlas_fixed.json").read_text())
        print(tag, b, round(rec["mean"]["atlas"]["fscore"], 4),
              {s: round(v["fscore"], 3) for s, v in rec["per_scene"]["atlas"].items()}, flush=True)


if __name__ == "__main__":
    main()
