"""Ship a trained checkpoint: a weights-only copy under ``weights/`` and its record (the ``.json`` beside it).

    python scripts/record_weights.py src=outputs/run/checkpoints/last.ckpt dst=weights/synthetic.ckpt \
        command="python train.py ..." [real=true] [held_out_real=[sun3d_studyroom_b]] [note="..."]

1. :func:`atlas.model.checkpoint.export_weights` (no optimizer state; the file is loaded back before it replaces
   ``dst``); with ``src`` = ``dst`` the shipped file is only scored again (after a change of the reconstruction's
   defaults), its bytes unchanged;
2. ``evaluate.py`` on the 4 held-out synthetic rooms (``synth_0056``-``0059`` of ``data/synthetic``) and on 4
   rooms of the unseen seed 90210 (``data/unseen_seed``, generated when missing), protocol ``atlas_fixed``:
   mean and per-room metrics, per-class IoU and confusion matrices when the model has a semantic head;
3. with ``real=true``, ``benchmarks/real_scenes.py`` on the real captures of ``../shared/real/`` (the model
   next to the cue alone, MVS and true-depth fusion); ``held_out_real`` names the real scenes the model
   never trained on.

Writes ``<dst stem>.json`` atomically; every number in it names the command that made it.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from atlas.evaluation.invoke import display_command, run_evaluate, scenes_override  # noqa: E402
from atlas.runtime.cli import tool_args  # noqa: E402
from atlas.runtime.io import write_json_atomic  # noqa: E402

sys.path.insert(0, str(ROOT / "benchmarks"))
from learning_curve import held_out_scenes  # noqa: E402

from atlas.data.synthetic import scene_name  # noqa: E402

HELD_OUT = held_out_scenes()  # the last val_scenes of conf/data/synthetic.yaml: synth_0056 .. synth_0059
UNSEEN_SEED, UNSEEN_ROOMS = 90210, 4
UNSEEN = [scene_name(i) for i in range(UNSEEN_ROOMS)]


def _evaluate(ckpt: Path, data: str, scenes, out: Path) -> dict:
    cmd, metrics = run_evaluate([f"ckpt={ckpt}", f"pred={out}", f"data={data}", scenes_override(scenes),
                                 "depth_metrics=false", "pictures=true"], out, cwd=ROOT)
    return {"data": data, "scenes": list(scenes), "protocol": "atlas_fixed",
            "evaluate_command": display_command(cmd),
            "mean": metrics["mean"]["atlas"], "per_scene": metrics["per_scene"]["atlas"]}


def _scores(r: dict) -> dict:
    return {k: r[k] for k in ("F", "Prec", "Recall", "L1") if k in r}


def main(argv=None) -> dict:
    args = tool_args(argv, {"src": ..., "dst": ..., "command": ..., "real": False, "held_out_real": [],
                           "note": "", "out": "outputs/record_weights"}, __doc__)
    from atlas.model.checkpoint import export_weights, read_checkpoint

    src, dst = Path(args["src"]), ROOT / str(args["dst"])
    if src.resolve() != dst.resolve():  # src = dst: re-score the shipped file as it is (its bytes stay)
        export_weights(src, dst)
    ckpt = read_checkpoint(dst)
    cfg = ckpt["hyper_parameters"]["cfg"] if "cfg" in ckpt["hyper_parameters"] else ckpt["hyper_parameters"]
    out = ROOT / str(args["out"]) / dst.stem
    unseen = ROOT / "data" / "unseen_seed"
    if not all((unseen / s / "scene.json").is_file() for s in UNSEEN):
        subprocess.run([sys.executable, "-m", "atlas.data.synthetic", f"out={unseen}", f"num_scenes={UNSEEN_ROOMS}",
                        f"seed={UNSEEN_SEED}"],
                       cwd=str(ROOT), check=True)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=str(ROOT), capture_output=True,
                            text=True).stdout.strip()
    record = {
        "file": str(dst.relative_to(ROOT)), "command": str(args["command"]), "commit": commit,
        "global_step": int(ckpt.get("global_step", 0)), "heads": sorted(cfg.get("heads", {})),
        "precision": (ckpt.get("atlas_run") or cfg).get("trainer", {}).get("precision"),  # the run's config (older: the model's)
        "experiment": {k: cfg.get(k) for k in ("voxel_size_m", "grid_dims", "num_frames", "image_size")},
        "size_mb": round(dst.stat().st_size / 2**20, 2), "note": str(args["note"]),
        "held_out": _evaluate(dst, "data/synthetic", HELD_OUT, out / "held_out"),
        "unseen_seed": _evaluate(dst, str(unseen.relative_to(ROOT)), UNSEEN, out / "unseen_seed"),
    }
    if args["real"]:
        name = dst.stem
        cmd = [sys.executable, "benchmarks/real_scenes.py", f"ckpt={dst}", f"name={name}"]
        subprocess.run(cmd, cwd=str(ROOT), check=True)
        table = json.loads((ROOT / "benchmarks" / "results" / "real_scenes" / f"{name}.json").read_text())
        record["real_scenes"] = {"command": "python " + " ".join(cmd[1:]), "protocol": table.get("protocol"),
                                 "per_scene": {scene: {m: _scores(r.get(name, r) if m == "model" else r)
                                                       for m, r in rows.items()}
                                               for scene, rows in table["scenes"].items()}}
        record["held_out_real"] = list(args["held_out_real"] or [])
    write_json_atomic(dst.with_suffix(".json"), record)
    print(f"wrote {dst} and {dst.with_suffix('.json')}")
    return record


if __name__ == "__main__":
    main()
