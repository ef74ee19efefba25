"""Does the class-balanced semantic head over-predict rare classes? Its logits shifted by the classes' log frequency.

    python benchmarks/semantic_prior.py ckpt=[a.ckpt,b.ckpt] [taus=[0,0.5,1]] [name=NAME] [torch_threads=2]

A head trained with every class weighing alike (``heads.semseg.class_balance=1``) learns ``p(c | x) / pi_c`` up to a
constant, ``pi_c`` the share of class ``c`` among the labelled surface voxels it trained on: it calls a voxel "books"
wherever books are merely possible. Adding ``tau * log(pi_c)`` to every logit takes that back (``tau = 1``: the
classifier of the rooms' own class frequencies; ``tau = 0``: the checkpoint as it is). The frequencies are counted
over the training rooms' ground truth at the finest scale (``data/synthetic``'s ``synth_0000`` .. ``synth_0055``,
``gt/tsdf_08.npz``: labelled voxels, which all lie in the surface band); a class never seen gets the smallest seen
share. The shift is written into the bias of each scale's 1x1x1 semantic convolution of a copy of the checkpoint,
and ``evaluate.py`` scores that copy on the 4 held-out rooms (``atlas_fixed``, the default meshing; mIoU over the
classes present, labels moved from the predicted to the GT mesh by nearest neighbour, as everywhere).

Writes ``benchmarks/results/semantic_prior/<name>.md`` and ``.json``.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from atlas.evaluation.invoke import run_evaluate, scenes_override  # noqa: E402
from atlas.model.checkpoint import read_checkpoint  # noqa: E402
from atlas.data.synthetic import scene_name  # noqa: E402
from atlas.runtime.cli import tool_args  # noqa: E402
from atlas.runtime.io import write_text_atomic  # noqa: E402
from atlas.semantics.labels import NUM_NYU40_LOGITS  # noqa: E402
from benchmarks.common import machine_info  # noqa: E402
from benchmarks.learning_curve import held_out_scenes  # noqa: E402

OUT = ROOT / "benchmarks" / "results" / "semantic_prior"
HELD_OUT = held_out_scenes()  # the last val_scenes of conf/data/synthetic.yaml: synth_0056 .. synth_0059
TRAIN = [scene_name(i) for i in range(int(HELD_OUT[0].rsplit("_", 1)[1]))]  # every room before them


def class_log_prior(root: Path) -> np.ndarray:
    """``(NUM_NYU40_LOGITS,)`` log share of each class among the training rooms' labelled 8 cm voxels (0 unused)."""
    counts = np.zeros(NUM_NYU40_LOGITS, np.float64)
    for scene in TRAIN:
        path = root / scene / "gt" / "tsdf_08.npz"
        if not path.is_file():
            raise SystemExit(f"error: {path}: no ground truth (generate the synthetic rooms first: make demo)")
        with np.load(path) as z:
            counts += np.bincount(z["labels"].reshape(-1).astype(np.int64), minlength=NUM_NYU40_LOGITS)[
                :NUM_NYU40_LOGITS]
    counts[0] = 0  # unlabelled: never a target
    seen = counts[1:][counts[1:] > 0]
    share = np.where(counts > 0, counts, seen.min()) / seen.sum()
    return np.log(share)


def shifted_checkpoint(ckpt: str, shift: np.ndarray, dst: Path) -> None:
    """A copy of ``ckpt`` with ``shift`` added to the bias of every ``heads.semseg.convs.*`` convolution."""
    state = read_checkpoint(ckpt)
    sd = state["state_dict"]
    keys = [k for k in sd if k.startswith("heads.semseg.convs.") and k.endswith(".bias")]
    if not keys:
        raise SystemExit(f"error: {ckpt}: no semantic head (heads.semseg.convs.*.bias)")
    for k in keys:
        sd[k] = sd[k] + torch.as_tensor(shift, dtype=sd[k].dtype)
    torch.save(state, dst)


def evaluate(ckpt: Path, out: Path, threads: str) -> dict:
    _, rec = run_evaluate([f"ckpt={ckpt}", "data=data/synthetic", scenes_override(HELD_OUT), "pictures=false",
                           f"torch_threads={threads}", f"hydra.run.dir={out}"], out, cwd=ROOT,
                          stdout=subprocess.DEVNULL)
    mean = rec["mean"]["atlas"]
    return {k: float(mean[k]) for k in ("fscore", "miou_nyu40", "miou_scannet20")}


def main(argv=None) -> None:
    args = tool_args(argv, {"ckpt": None, "taus": [0.0, 0.5, 1.0], "name": "semantic_prior", "torch_threads": "2"},
                     __doc__)
    ckpts = args["ckpt"] if isinstance(args["ckpt"], (list, tuple)) else [args["ckpt"]]
    if not ckpts or ckpts[0] is None:
        raise SystemExit("error: give ckpt=[...]")
    taus = [float(t) for t in args["taus"]]
    log_prior = class_log_prior(ROOT / "data" / "synthetic")
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        for c in ckpts:
            for tau in taus:
                dst = Path(tmp) / f"{Path(c).parent.parent.name}_{tau}.ckpt"
                shifted_checkpoint(c, tau * log_prior, dst)
                rows[f"{c}|{tau}"] = evaluate(dst, Path(tmp) / f"eval_{dst.stem}", str(args["torch_threads"]))
                print(f"semantic_prior: {c} tau={tau}: {rows[f'{c}|{tau}']}", flush=True)
    lines = [f"# Semantic head: logits shifted by tau x log class share (`{args['name']}`)", "",
             f"`python benchmarks/semantic_prior.py`, held-out rooms {HELD_OUT[0]}..{HELD_OUT[-1]}, `atlas_fixed`; "
             f"{machine_info()['cpu']}.", "",
             "| checkpoint | tau | F | mIoU NYU40 | mIoU ScanNet-20 |", "|---|---|---|---|---|"]
    for key, r in rows.items():
        c, tau = key.split("|")
        lines.append(f"| `{c}` | {tau} | {r['fscore']:.3f} | {r['miou_nyu40']:.3f} | {r['miou_scannet20']:.3f} |")
    for tau in taus:
        sel = [r for k, r in rows.items() if k.endswith(f"|{tau}")]
        if len(sel) > 1:
            m = {k: (np.mean([r[k] for r in sel]), np.std([r[k] for r in sel], ddof=1)) for k in sel[0]}
            lines.append(f"| mean of {len(sel)} | {tau} | {m['fscore'][0]:.3f} ± {m['fscore'][1]:.3f} | "
                         f"{m['miou_nyu40'][0]:.3f} ± {m['miou_nyu40'][1]:.3f} | "
                         f"{m['miou_scannet20'][0]:.3f} ± {m['miou_scannet20'][1]:.3f} |")
    OUT.mkdir(parents=True, exist_ok=True)
    write_text_atomic(OUT / f"{args['name']}.md", "\n".join(lines) + "\n")
    write_text_atomic(OUT / f"{args['name']}.json", json.dumps({"rows": rows, "taus": taus, "ckpts": ckpts,
                                                               "log_prior": log_prior.tolist()}, indent=2))


if __name__ == "__main__":
    main()
