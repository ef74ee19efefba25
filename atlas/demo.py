"""The README's first command (``make demo``): the whole method on the built-in synthetic rooms.

    python -m atlas.demo [out=outputs/demo] [max_steps=...] [eval_scenes=1]

1. generates the synthetic rooms (first use only) and trains ``experiment=synthetic_cpu``
   (``python train.py``, Lightning's progress bar shows the steps),
2. reconstructs held-out rooms with the trained model, the same model untrained and
   TSDF fusion of the true depth, and scores all three (``atlas.evaluation.compare``),
3. leaves the mesh (``<scene>.ply``), volumes (``<scene>.npz``), ``metrics.{json,csv,md}``
   and ``preview.png`` in ``out``.
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

from .cli import parse_kv


def main(argv=None) -> None:
    args = parse_kv(argv, {"out": "outputs/demo", "max_steps": None, "eval_scenes": 1, "data_dir": "data",
                           "extra": None}, __doc__)
    out = Path(args["out"])
    root = Path(__file__).resolve().parent.parent
    t0 = time.time()
    cmd = [sys.executable, str(root / "train.py"), "experiment=synthetic_cpu", f"hydra.run.dir={out / 'train'}",
           f"paths.data_dir={args['data_dir']}"]
    if args["max_steps"]:
        cmd.append(f"trainer.max_steps={int(args['max_steps'])}")
    if args["extra"]:
        cmd += str(args["extra"]).split()
    print("atlas demo: " + " ".join(cmd[1:]), flush=True)
    subprocess.run(cmd, check=True)
    ckpt = out / "train" / "checkpoints" / "last.ckpt"

    from omegaconf import OmegaConf

    data_cfg = OmegaConf.load(root / "conf" / "data" / "synthetic.yaml").dataset
    n, held_out = int(data_cfg.num_scenes), int(data_cfg.val_scenes)
    from .data.synthetic import scene_name

    scenes = [scene_name(i) for i in range(n - held_out, n)][: int(args["eval_scenes"])]
    t1 = time.time()
    from .evaluation.compare import compare

    compare(ckpt=str(ckpt), data=str(Path(args["data_dir"]) / "synthetic"), scenes=scenes, out=str(out))
    print(f"atlas demo: trained in {t1 - t0:.0f} s, evaluated in {time.time() - t1:.0f} s")
    print(f"atlas demo: results in {out.resolve()} (mesh {scenes[0]}.ply, metrics.md, preview.png)")


if __name__ == "__main__":
    main()
