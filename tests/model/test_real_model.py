"""The shipped real-capture model keeps reconstructing a real scene it was not trained on (``weights/real.ckpt``).

``sun3d_studyroom_b`` (``../shared/real/``, read only: copied to a temporary folder, checked and prepared
there) is reconstructed from every frame and scored as ``benchmarks/real_scenes.py`` does (8 cm, protocol
``atlas_fixed``, threshold 12 cm). The floor sits a little under the F measured for the shipped checkpoint
(``weights/real.json``), so that a later change cannot silently break real captures.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
REAL = Path(os.environ.get("ATLAS_REAL_ROOT", ROOT.parent / "shared" / "real"))
SCENE = "sun3d_studyroom_b"
CKPT = ROOT / "weights" / "real.ckpt"
F_FLOOR = 0.68  # 0.715 measured with the shipped checkpoint and the default meshing: weights/real.json (real_scenes.per_scene.sun3d_studyroom_b.model)


def _run(*args: str) -> str:
    done = subprocess.run([sys.executable, *args], cwd=str(ROOT), capture_output=True, text=True)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-4000:]
    return done.stdout


@pytest.mark.slow
def test_the_real_model_reconstructs_a_real_room_it_never_saw(tmp_path):
    if not (REAL / SCENE / "pose").is_dir():
        pytest.skip(f"{REAL / SCENE}: the shared real scenes are not on this machine (ATLAS_REAL_ROOT moves them)")
    record = json.loads((ROOT / "weights" / "real.json").read_text())
    assert SCENE in record["held_out_real"], f"weights/real.json: {SCENE} must be a scene the model never trained on"
    data = tmp_path / "data"
    shutil.copytree(REAL / SCENE, data / SCENE)
    for dirpath, dirs, files in os.walk(data):
        os.chmod(dirpath, 0o755)
        for f in files:
            os.chmod(os.path.join(dirpath, f), 0o644)
    _run("-m", "atlas.data.check", f"scene={data / SCENE}")
    _run("-m", "atlas.data.prepare", str(data / SCENE), "voxel_sizes_m=[0.08]")
    pred = tmp_path / "pred"
    _run("reconstruct.py", f"ckpt={CKPT}", f"scene={data / SCENE}", f"out={pred}")
    _run("evaluate.py", f"pred={pred}", f"data={data}", f"scenes=[{SCENE}]", "protocol=atlas_fixed",
         "threshold_m=0.12", "pictures=false", "depth_metrics=false")
    f = json.loads((pred / "metrics_atlas_fixed.json").read_text())["mean"]["atlas"]["fscore"]
    assert f >= F_FLOOR, f"{SCENE}: F {f:.3f} with {CKPT.name}, below the floor {F_FLOOR} (weights/real.json)"
