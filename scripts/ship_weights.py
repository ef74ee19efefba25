"""Ship a trained model: ``weights/<name>.ckpt`` (weights + resolved config) and ``weights/<name>.json`` (its record).

    python scripts/ship_weights.py ckpt=outputs/long/checkpoints/last.ckpt [name=synthetic] [data=data/synthetic]
        [scenes=[synth_0056,...]] [command="python train.py experiment=synthetic_long"] [train_wall_s=...]

1. :func:`atlas.model.checkpoint.export_weights`: no optimizer state, loads with ``weights_only``;
2. ``python evaluate.py ckpt=weights/<name>.ckpt ... protocol=atlas_fixed`` on the held-out rooms
   (semantic mIoU too when the model has a ``semseg`` head);
3. ``weights/<name>.json``: commit, command, steps, wall time, file size and the held-out metrics.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from atlas.model.checkpoint import export_weights, read_checkpoint  # noqa: E402
from atlas.evaluation.invoke import display_command, run_evaluate, scenes_override  # noqa: E402
from atlas.runtime.cli import tool_args  # noqa: E402
from atlas.runtime.io import write_json_atomic  # noqa: E402


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], cwd=str(ROOT), capture_output=True, text=True,
                              check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def main(argv=None) -> None:
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from learning_curve import held_out_scenes

    args = tool_args(argv, {"ckpt": ..., "name": "synthetic", "data": "data/synthetic", "scenes": None,
                           "command": None, "train_wall_s": None, "out": "weights", "threads": 2,
                           "eval_dir": "outputs/ship_eval", "note": None}, __doc__)
    out = ROOT / str(args["out"])
    dst = out / f"{args['name']}.ckpt"
    src = read_checkpoint(args["ckpt"])
    cfg = src["hyper_parameters"]["cfg"]
    export_weights(args["ckpt"], dst)
    scenes = list(args["scenes"] or held_out_scenes())
    eval_dir = Path(args["eval_dir"])
    cmd, metrics = run_evaluate([f"ckpt={dst.relative_to(ROOT)}", f"pred={eval_dir}", f"data={args['data']}",
                                 scenes_override(scenes), f"torch_threads={args['threads']}"],
                                eval_dir if eval_dir.is_absolute() else ROOT / eval_dir, cwd=ROOT)
    record = {
        "file": str(dst.relative_to(ROOT)),
        "size_mb": round(dst.stat().st_size / 2**20, 2),
        "commit": _commit(),
        "command": args["command"] or " ".join((src.get("atlas_run") or cfg).get("command", [])) or None,
        "global_step": int(src.get("global_step", 0)),
        "train_wall_s": args["train_wall_s"],
        "experiment": {k: cfg.get(k) for k in ("voxel_size_m", "grid_dims", "num_frames", "image_size")},
        "heads": sorted(cfg["heads"]),
        "note": args["note"],
        "held_out": {"data": str(args["data"]), "scenes": scenes, "protocol": "atlas_fixed",
                     "mean": metrics["mean"]["atlas"], "per_scene": metrics["per_scene"]["atlas"],
                     "evaluate_command": display_command(cmd)},
    }
    write_json_atomic(out / f"{args['name']}.json", record)
    m = record["held_out"]["mean"]
    print(f"ship_weights: {dst} ({record['size_mb']} MB), held-out F {m['fscore']:.3f}, L1 {m['l1']:.3f}"
          + (f", mIoU {m['miou_nyu40']:.3f}" if "miou_nyu40" in m else ""))


if __name__ == "__main__":
    main()
