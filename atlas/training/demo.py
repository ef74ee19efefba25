"""The README's first command (``make demo``): the whole method on the built-in synthetic rooms.

    python -m atlas.training.demo [out=outputs/demo] [max_steps=...] [eval_scenes=1] [shipped=weights/synthetic.ckpt]
                         [baselines=[gt_fusion,mvs]] [extra="key=value ..."]

1. generates the synthetic rooms (first use only);
2. reconstructs the first held-out room with the shipped model (``weights/synthetic.ckpt``) and
   scores it under ``atlas_fixed``: ``<out>/shipped/`` (mesh, metrics, pictures), within minutes;
3. trains the short recipe ``experiment=synthetic_cpu`` (``<out>/train/``);
4. reconstructs the same room with the trained model and scores it next to TSDF fusion of the true
   depth and plane-sweep MVS (``<out>/trained/``);
5. writes ``<out>/preview.png`` (GT, shipped, the GT's and the shipped model's labels, trained, the baselines
   side by side, F in each title)
   and ``<out>/metrics.md`` (every method, one table).
"""

from __future__ import annotations

import math
import subprocess
import sys
import time
from pathlib import Path
from typing import Dict, List, Optional

from atlas.evaluation.invoke import display_command, run_evaluate, scenes_override
from atlas.runtime.cli import tool_args

ROOT = Path(__file__).resolve().parents[2]
SHIPPED = ROOT / "weights" / "synthetic.ckpt"


def _evaluate(ckpt: Path, pred: Path, data: Path, scenes: List[str], method: str, baselines: List[str],
              threads: Optional[int]) -> Dict[str, Dict[str, float]]:
    overrides = [f"ckpt={ckpt}", f"pred={pred}", f"data={data}", scenes_override(scenes), f"method={method}",
                 "depth_metrics=false"]
    if baselines:
        overrides.append("baselines=[" + ",".join(baselines) + "]")
    if threads:
        overrides.append(f"torch_threads={int(threads)}")
    print("atlas demo: " + display_command(overrides + ["protocol=atlas_fixed"]), flush=True)
    return run_evaluate(overrides, pred)[1]["mean"]


def _preview(out: Path, scene: str, panels: List[tuple]) -> Path:
    """``preview.png``: one picture per ``(title, png path)``, side by side (matplotlib)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.image as mpimg
    import matplotlib.pyplot as plt

    panels = [(t, p) for t, p in panels if p.is_file()]
    fig, axes = plt.subplots(1, len(panels), figsize=(3.2 * len(panels), 2.9))
    for ax, (title, path) in zip(axes if len(panels) > 1 else [axes], panels):
        ax.imshow(mpimg.imread(str(path)))
        ax.set_title(title, fontsize=9)
        ax.axis("off")
    fig.suptitle(f"held-out room {scene} (ceiling cut away), protocol atlas_fixed", fontsize=10)
    fig.tight_layout()
    tmp = out / ".preview.png.tmp"
    fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)
    tmp.replace(out / "preview.png")
    return out / "preview.png"


def main(argv=None) -> None:
    args = tool_args(argv, {"out": "outputs/demo", "max_steps": None, "eval_scenes": 1, "data_dir": "data",
                           "extra": None, "shipped": str(SHIPPED), "baselines": ["gt_fusion", "mvs"],
                           "torch_threads": None}, __doc__)
    out = Path(args["out"])
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    from omegaconf import OmegaConf

    from atlas.data.synthetic import DEFAULT_GT_VOXEL_SIZES_M, generate_scenes
    from atlas.data.synthetic_dataset import synthetic_split

    data_cfg = OmegaConf.load(ROOT / "conf" / "data" / "synthetic.yaml").dataset
    n = int(data_cfg.num_scenes)
    data = Path(args["data_dir"]) / "synthetic"
    generate_scenes(data, n, int(data_cfg.seed), gt_voxel_sizes_m=list(DEFAULT_GT_VOXEL_SIZES_M), verbose=True)
    scenes = synthetic_split(n, int(data_cfg.val_scenes))[1][: int(args["eval_scenes"])]
    scores: Dict[str, Dict[str, float]] = {}
    shipped = Path(args["shipped"]) if args["shipped"] else None
    if shipped is not None and shipped.is_file():
        scores.update(_evaluate(shipped, out / "shipped", data, scenes, "shipped", [], args["torch_threads"]))
        print(f"atlas demo: shipped model on {scenes[0]}: F {scores['shipped']['fscore']:.3f}, "
              f"L1 {scores['shipped']['l1']:.3f}; pictures in {out / 'shipped' / 'pictures'} "
              f"({time.time() - t0:.0f} s)", flush=True)
    elif shipped is not None:
        print(f"atlas demo: no shipped model at {shipped}; skipping that step", flush=True)
    t1 = time.time()
    cmd = [sys.executable, str(ROOT / "train.py"), "experiment=synthetic_cpu", f"hydra.run.dir={out / 'train'}",
           f"paths.data_dir={args['data_dir']}"]
    if args["max_steps"]:
        cmd.append(f"trainer.max_steps={int(args['max_steps'])}")
    if args["extra"]:
        cmd += str(args["extra"]).split()
    print("atlas demo: " + " ".join(cmd[1:]), flush=True)
    subprocess.run(cmd, check=True)
    t2 = time.time()
    ckpt = out / "train" / "checkpoints" / "last.ckpt"
    baselines = list(args["baselines"] or [])
    scores.update(_evaluate(ckpt, out / "trained", data, scenes, "trained", baselines, args["torch_threads"]))
    pics = out / "trained" / "pictures"
    names = {"tsdf fusion of true depth": "TSDF fusion of true depth", "plane-sweep MVS + fusion": "plane-sweep MVS"}
    panels = [("ground truth", pics / f"{scenes[0]}_gt.png")]
    if "shipped" in scores:
        panels.append((f"shipped model, F {scores['shipped']['fscore']:.2f}",
                       out / "shipped" / "pictures" / f"{scenes[0]}_shipped.png"))
        miou = scores["shipped"].get("miou_scannet20")
        # its labelled mesh beside the GT's labels (written when the model has a semantic head)
        panels.append(("ground truth: labels", out / "shipped" / "pictures" / f"{scenes[0]}_gt_labels.png"))
        panels.append(("shipped model: labels" + (f", mIoU {miou:.2f}" if miou is not None and not math.isnan(miou) else ""),
                       out / "shipped" / "pictures" / f"{scenes[0]}_shipped_labels.png"))
    panels.append((f"trained here, F {scores['trained']['fscore']:.2f}", pics / f"{scenes[0]}_trained.png"))
    from atlas.evaluation.pictures import _slug

    for method, title in names.items():
        if method in scores:
            panels.append((f"{title}, F {scores[method]['fscore']:.2f}", pics / f"{scenes[0]}_{_slug(method)}.png"))
    preview = _preview(out, scenes[0], panels)
    lines = [f"# atlas demo: held-out {', '.join(scenes)}, protocol atlas_fixed", "",
             "| method | L1 | Acc | Comp | Prec | Recall | F |", "|---|---|---|---|---|---|---|"]
    for method, m in scores.items():
        lines.append(f"| {method} | {m['l1']:.3f} | {m['acc']:.3f} | {m['comp']:.3f} | {m['prec']:.3f} | "
                     f"{m['recall']:.3f} | {m['fscore']:.3f} |")
    (out / "metrics.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    print(f"atlas demo: set-up and shipped model {t1 - t0:.0f} s, training {t2 - t1:.0f} s, "
          f"evaluation {time.time() - t2:.0f} s")
    print(f"atlas demo: results in {out.resolve()} (preview {preview.name}, metrics.md, trained/, shipped/)")


if __name__ == "__main__":
    main()
