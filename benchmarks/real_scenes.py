"""The real scenes: a checkpoint next to the cue alone, plane-sweep MVS and true-depth fusion, one table.

Every scene under ``../shared/real/`` (``sun3d_studyroom_a``, ``sun3d_studyroom_b``, ``tum_fr1_xyz``; see its
README.md) is copied into a scratch folder (the shared folder is only read), checked
(``python -m atlas.data.check``) and prepared (``python -m atlas.data.prepare COPY voxel_sizes_m=0.04,0.08,0.16``),
then reconstructed by each method and scored by ``evaluate.py protocol=atlas_fixed threshold_m=0.12`` (8 cm voxels,
every frame):

* ``model``: ``reconstruct.py ckpt=CKPT precision=PRECISION`` (the model's own grid and image size);
* ``cue``: the ray cue alone, no weights (:func:`ray_cost_probe.cue_prediction`: colour variance over the frames,
  argmin along every ray, fused and meshed where observed) at the model's image size, on the GT grid;
* ``cue_census``: the same with the variance of the ``census`` backbone's bits (``conf/backbone/census.yaml``)
  instead of the colour's;
* ``cue_ncc``: the same with the variance of the ``ncc`` backbone's normalised patches (``conf/backbone/ncc.yaml``:
  the multi-view NCC cost);
* ``mvs``: the plane-sweep baseline with ``evaluate.py``'s options (``conf/tools/evaluate.yaml``), on the GT grid;
* ``gt_fusion``: TSDF fusion of the true depth (the upper bound), on the GT grid.

    python benchmarks/real_scenes.py                                   # weights/synthetic.ckpt, all scenes
    python benchmarks/real_scenes.py ckpt=[a.ckpt,b.ckpt,c.ckpt] name=seeds   # one table, model F as mean ± std
        [scenes=[tum_fr1_xyz]] [baselines=[cue,mvs,gt_fusion]] [precision=auto] [num_frames=all]
        [real_root=../shared/real] [scratch=/tmp/atlas_real] [torch_threads=auto] [pictures=true] [force=false]
        [mesh_near_prior_vox=default]   # reconstruct.py's option (conf/reconstruct.yaml unless given; null = off)
        [mask_colourless=default]       # reconstruct.py's option: leave out the pixels dark in every frame
        [mesh_prior_min_frames=default] # reconstruct.py's option: mesh near the voxels this many frames' ray depths reached

Writes ``benchmarks/results/real_scenes/<name>.json`` (per scene and method: F, Prec, Recall, L1, Acc, Comp and the
times; the checkpoints, git commit, CPU, precision), ``<name>.md`` (F: scenes as rows, methods as columns, a mean
row) and ``<name>_<scene>.png`` (ground truth | model | cue | MVS, and below: true-depth fusion and each
method's error, all from ``evaluate.py``'s pictures, one camera per scene).

Caching, in ``scratch``: a prepared copy is keyed by the content of its source folder (a rerun skips it); every
score is kept with the parameters that made it, so the baselines (which do not depend on the checkpoint) and a
checkpoint already scored (keyed by its SHA-256, precision and frames) are not run again (``force=true`` redoes
all). ``precision`` (default ``auto``) is decided here once (:func:`atlas.runtime.precision.resolve_precision`) and
handed to ``reconstruct.py`` as the concrete value, which is also what the cache key and the table record.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence

ROOT = Path(__file__).resolve().parents[1]
for p in (str(ROOT), str(ROOT / "benchmarks")):
    if p not in sys.path:
        sys.path.insert(0, p)

from atlas.runtime.cli import tool_args  # noqa: E402
from atlas.runtime.io import write_json_atomic, write_text_atomic  # noqa: E402

OUT = ROOT / "benchmarks" / "results" / "real_scenes"
#: the methods in table order; ``model`` is the checkpoint(s)
METHODS = ("model", "cue", "cue_census", "cue_ncc", "mvs", "gt_fusion")
BASELINES = ("cue", "cue_census", "cue_ncc", "mvs", "gt_fusion")
TITLES = {"model": "model", "cue": "cue alone", "cue_census": "census cue alone", "cue_ncc": "NCC cue alone", "mvs": "plane-sweep MVS",
          "gt_fusion": "true-depth fusion"}
#: the features of each cue (None: colour)
CUE_BACKBONES = {"cue": None, "cue_census": "census", "cue_ncc": "ncc"}
#: the metrics kept from evaluate.py's per-scene scores (json key -> evaluate.py key)
METRICS = {"F": "fscore", "Prec": "prec", "Recall": "recall", "L1": "l1", "Acc": "acc", "Comp": "comp"}
#: the evaluation protocol of every number
PROTOCOL = {"protocol": "atlas_fixed", "threshold_m": 0.12, "voxel_size_m": 0.08}
PREPARE_VOXEL_SIZES_M = (0.04, 0.08, 0.16)
#: the cue's settings (accumulator=ray_cue's: ray_width 40 of 160 = depth_scale 4, ray_min_views 3)
CUE = {"depth_scale": 4, "min_views": 3, "step_vox": 0.5, "mask_colourless": True}
GENERIC_STEMS = ("last", "best", "model", "checkpoint", "weights")


# -- small pure helpers (tested) ------------------------------------------------------------------------------------

def as_list(value: Any) -> List[str]:
    """``"a"``, ``"a,b"``, ``["a", "b"]`` or ``None`` -> a list of strings."""
    if value is None:
        return []
    if isinstance(value, str):
        v = value.strip()
        if v.startswith("[") and v.endswith("]"):
            v = v[1:-1]
        return [s.strip().strip("'\"") for s in v.split(",") if s.strip()]
    return [str(v) for v in value]


def ckpt_label(path: "str | Path") -> str:
    """A short name of a checkpoint: its stem, or its run folder's name for ``.../run/checkpoints/last.ckpt``."""
    p = Path(path)
    stem = p.stem
    if stem.lower() in GENERIC_STEMS or stem.lower().startswith(("epoch=", "step=")):
        parent = p.parent.parent if p.parent.name == "checkpoints" else p.parent
        stem = parent.name or stem
    return stem


def unique_labels(ckpts: Sequence[str]) -> List[str]:
    """One label per checkpoint (:func:`ckpt_label`), numbered where two would be the same."""
    labels = [ckpt_label(c) for c in ckpts]
    if len(set(labels)) == len(labels):
        return labels
    return [f"{lab}_{i}" for i, lab in enumerate(labels)]


def derive_name(ckpts: Sequence[str]) -> str:
    """The result stem: the checkpoint's label, or ``<first>_x<n>`` for several."""
    labels = unique_labels(ckpts)
    return labels[0] if len(labels) == 1 else f"{labels[0]}_x{len(labels)}"


def key_of(params: Mapping[str, Any], n: int = 12) -> str:
    return hashlib.sha256(json.dumps(params, sort_keys=True, default=str).encode()).hexdigest()[:n]


def source_key(folder: "str | Path", extra: Optional[Mapping[str, Any]] = None) -> str:
    """SHA-256 (12 hex digits) of a folder's files (relative paths and contents) and ``extra``."""
    h = hashlib.sha256(json.dumps(extra or {}, sort_keys=True).encode())
    root = Path(folder)
    for f in sorted(p for p in root.rglob("*") if p.is_file()):
        h.update(str(f.relative_to(root)).encode() + b"\0")
        with open(f, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
        h.update(b"\0")
    return h.hexdigest()[:12]


def file_sha256(path: "str | Path") -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def mean_std(values: Sequence[float]) -> Dict[str, float]:
    """Mean and sample standard deviation (ddof 1; 0 for one value), as ``learning_curve.py``."""
    vals = [float(v) for v in values]
    return {"mean": statistics.fmean(vals), "std": statistics.stdev(vals) if len(vals) > 1 else 0.0, "n": len(vals)}


def summarise(scenes: Mapping[str, Mapping[str, Any]], metric: str = "F") -> Dict[str, Any]:
    """The table's numbers from ``{scene: {method: scores, "model": {ckpt: scores}}}``.

    Per scene: each baseline's value and the model's mean ± std over the checkpoints. The mean row (over the
    scenes that every method present has scored): each baseline's mean; for the model, each checkpoint's mean
    over the scenes, then their mean ± std over the checkpoints (the spread between runs, not between scenes).
    """
    methods = [m for m in METHODS if any(s.get(m) for s in scenes.values())]
    ckpts = sorted({c for s in scenes.values() for c in s.get("model", {})})
    rows: Dict[str, Dict[str, Any]] = {}
    for scene, rec in scenes.items():
        row: Dict[str, Any] = {}
        for m in methods:
            if m == "model":
                vals = [rec["model"][c][metric] for c in ckpts if c in rec.get("model", {})]
                if vals:
                    row[m] = mean_std(vals)
            elif m in rec:
                row[m] = {"mean": float(rec[m][metric]), "std": 0.0, "n": 1}
        rows[scene] = row
    complete = [s for s in scenes if all(m in rows[s] for m in methods)
                and all(c in scenes[s].get("model", {}) for c in ckpts)]
    mean: Dict[str, Any] = {}
    for m in methods:
        if not complete:
            break
        if m == "model":
            per_ckpt = [statistics.fmean(scenes[s]["model"][c][metric] for s in complete) for c in ckpts]
            mean[m] = dict(mean_std(per_ckpt), per_ckpt=dict(zip(ckpts, per_ckpt)))
        else:
            mean[m] = {"mean": statistics.fmean(scenes[s][m][metric] for s in complete), "std": 0.0, "n": 1}
    return {"metric": metric, "methods": methods, "ckpts": ckpts, "rows": rows, "mean": mean,
            "mean_over": complete}


def _cell(v: Optional[Mapping[str, float]], spread: bool) -> str:
    if v is None:
        return "—"
    return f"{v['mean']:.3f} ± {v['std']:.3f}" if spread else f"{v['mean']:.3f}"


def markdown_table(summary: Mapping[str, Any]) -> List[str]:
    """The rows of the markdown table of :func:`summarise` (scenes as rows, methods as columns)."""
    methods, n_ckpt = summary["methods"], len(summary["ckpts"])
    head = [TITLES[m] + (f" (mean ± std, {n_ckpt} ckpts)" if m == "model" and n_ckpt > 1 else "") for m in methods]
    lines = ["| scene | " + " | ".join(head) + " |", "|---" * (len(methods) + 1) + "|"]
    for scene, row in summary["rows"].items():
        lines.append(f"| `{scene}` | " + " | ".join(_cell(row.get(m), m == "model" and n_ckpt > 1)
                                                      for m in methods) + " |")
    if summary["mean"]:
        n = len(summary["mean_over"])
        lines.append(f"| **mean** ({n} scenes) | " + " | ".join(
            _cell(summary["mean"].get(m), m == "model" and n_ckpt > 1) for m in methods) + " |")
    return lines


def per_ckpt_table(scenes: Mapping[str, Mapping[str, Any]], summary: Mapping[str, Any], metric: str = "F") -> List[str]:
    ckpts = summary["ckpts"]
    lines = ["| scene | " + " | ".join(f"`{c}`" for c in ckpts) + " |", "|---" * (len(ckpts) + 1) + "|"]
    for scene, rec in scenes.items():
        lines.append(f"| `{scene}` | " + " | ".join(
            f"{rec['model'][c][metric]:.3f}" if c in rec.get("model", {}) else "—" for c in ckpts) + " |")
    if "model" in summary["mean"]:
        per = summary["mean"]["model"]["per_ckpt"]
        lines.append("| **mean** | " + " | ".join(f"{per[c]:.3f}" for c in ckpts) + " |")
    return lines


def timing_table(report: Mapping[str, Any]) -> List[str]:
    """Seconds per scene: preparation, then each method's build + score (the first checkpoint's for the model)."""
    methods = [m for m in BASELINES if any(m in r for r in report["scenes"].values())]
    lines = ["| scene | prepare | " + " | ".join(TITLES[m] for m in ["model"] + methods) + " |",
             "|---" * (len(methods) + 3) + "|"]
    for scene, rec in report["scenes"].items():
        prep = report["prepare"][scene]["times_s"]["total"]
        model = next(iter(rec["model"].values()), None)
        cells = [model] + [rec.get(m) for m in methods]
        lines.append(f"| `{scene}` | {prep:.1f} | " + " | ".join(
            "—" if c is None else f"{c['build_s']:.1f} + {c['score_s']:.1f}" for c in cells) + " |")
    return lines


# -- the steps -------------------------------------------------------------------------------------------------------

def _run(cmd: List[str], log: Path) -> float:
    """Run ``cmd`` in the repository root, its output appended to ``log``; returns the wall seconds."""
    t0 = time.perf_counter()
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a") as fh:
        fh.write("$ " + " ".join(cmd) + "\n")
        fh.flush()
        r = subprocess.run(cmd, cwd=str(ROOT), stdout=fh, stderr=subprocess.STDOUT, check=False)
    if r.returncode != 0:
        tail = "".join(log.read_text().splitlines(keepends=True)[-30:])
        raise RuntimeError(f"failed ({r.returncode}): {' '.join(cmd)}\n--- {log} (tail) ---\n{tail}")
    return time.perf_counter() - t0


def _check_summary(path: Path) -> Dict[str, Any]:
    """The checker's verdict and findings (``check.json``, written by ``python -m atlas.data.check``)."""
    try:
        rep = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return {"ok": rep.get("ok"), "findings": rep.get("findings"), "num_valid": rep.get("num_valid")}


def prepare(src: Path, scratch: Path, force: bool = False, log=print) -> Dict[str, Any]:
    """A checked, prepared copy of the scene folder ``src`` under ``scratch/prepared/`` (cached by its content)."""
    t0 = time.perf_counter()
    key = source_key(src, {"voxel_sizes_m": list(PREPARE_VOXEL_SIZES_M)})
    hash_s = time.perf_counter() - t0
    root = scratch / "prepared" / f"{src.name}-{key}"
    marker = root / "prepared.json"
    if marker.is_file() and not force:
        info = json.loads(marker.read_text())
        info.update(cached=True, hash_s=hash_s)
        return info
    if root.exists():
        shutil.rmtree(root)
    tmp = scratch / "prepared" / f".{src.name}-{key}.tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    t1 = time.perf_counter()
    shutil.copytree(src, tmp / src.name)
    for dirpath, _, files in os.walk(tmp):  # the shared copy may be read-only; the checker and prepare write here
        os.chmod(dirpath, 0o755)
        for f in files:
            os.chmod(os.path.join(dirpath, f), 0o644)
    copy_s = time.perf_counter() - t1
    scene = tmp / src.name
    logf = tmp / "prepare.log"
    check_s = _run([sys.executable, "-m", "atlas.data.check", f"scene={scene}"], logf)
    prep_s = _run([sys.executable, "-m", "atlas.data.prepare", str(scene),
                   "voxel_sizes_m=" + ",".join(f"{v:g}" for v in PREPARE_VOXEL_SIZES_M)], logf)
    tmp.rename(root)
    info = {"source": str(src), "key": key, "data": str(root), "scene_dir": str(root / src.name),
            "times_s": {"hash": hash_s, "copy": copy_s, "check": check_s, "prepare": prep_s,
                        "total": time.perf_counter() - t0},
            "check": _check_summary(root / src.name / "check.json")}
    write_json_atomic(marker, info)
    log(f"real_scenes: prepared {src.name} in {info['times_s']['total']:.1f} s -> {root}")
    info["cached"] = False
    return info


def score(pred_dir: Path, data: str, scene: str, method: str, threads: str, pictures: bool) -> Dict[str, Any]:
    """``evaluate.py pred=<pred_dir> ... protocol=atlas_fixed threshold_m=0.12``: the scene's scores and the time."""
    cmd = [sys.executable, str(ROOT / "evaluate.py"), f"pred={pred_dir}", f"data={data}", f"scenes=[{scene}]",
           f"protocol={PROTOCOL['protocol']}", f"threshold_m={PROTOCOL['threshold_m']}", f"method={method}",
           f"pictures={str(bool(pictures)).lower()}", f"torch_threads={threads}"]
    wall = _run(cmd, pred_dir / "run.log")
    rec = json.loads((pred_dir / f"metrics_{PROTOCOL['protocol']}.json").read_text())
    s = rec["per_scene"][method][scene]
    out = {k: float(s[v]) for k, v in METRICS.items() if v in s}
    params = rec.get("params", {})
    if abs(float(params.get("voxel_size_m", PROTOCOL["voxel_size_m"])) - PROTOCOL["voxel_size_m"]) > 1e-9:
        raise RuntimeError(f"{pred_dir}: scored at {params.get('voxel_size_m')} m voxels, not 8 cm")
    return {"scores": out, "score_s": wall, "evaluate_command": " ".join(["python"] + cmd[1:])}


def method_result(method: str, params: Mapping[str, Any], scene: str, prep: Mapping[str, Any], scratch: Path,
                  build, threads: str, pictures: bool, force: bool, log=print) -> Dict[str, Any]:
    """One method's result on one scene: cached under ``scratch/results/<scene>-<key>/<method>-<params>/``."""
    folder = scratch / "results" / f"{scene}-{prep['key']}" / f"{method}-{key_of(dict(params, **PROTOCOL))}"
    cache = folder / "result.json"
    if cache.is_file() and not force and (not pictures or (folder / "pictures").is_dir()):
        rec = json.loads(cache.read_text())
        rec["cached"] = True
        return rec
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    t0 = time.perf_counter()
    info = build(folder) or {}
    build_s = time.perf_counter() - t0
    rec = {"method": method, "params": dict(params), "protocol": PROTOCOL, "folder": str(folder),
           "commit": git_commit(), "build_s": build_s, **info}
    rec.update(score(folder, prep["data"], scene, method, threads, pictures))
    write_json_atomic(cache, rec)
    log(f"real_scenes: {scene} {method}: F {rec['scores']['F']:.3f} (build {build_s:.1f} s, "
        f"score {rec['score_s']:.1f} s)")
    rec["cached"] = False
    return rec


def cue_backbone(name: Optional[str]) -> Optional[Dict[str, Any]]:
    """The backbone config of a cue's features (its YAML in ``conf/backbone/``), or None for colour."""
    if name is None:
        return None
    from omegaconf import OmegaConf

    return dict(OmegaConf.to_container(OmegaConf.load(ROOT / "conf" / "backbone" / f"{name}.yaml")))


def build_cue(scene_dir: str, num_frames: Optional[int], image_size: Sequence[int],
              backbone: Optional[Mapping[str, Any]] = None):
    def build(folder: Path) -> Dict[str, Any]:
        from atlas.baselines.gt_fusion import save_prediction
        from ray_cost_probe import cue_prediction

        pred, n = cue_prediction(scene_dir, num_frames, list(image_size), CUE["depth_scale"], CUE["min_views"],
                                 CUE["step_vox"], PROTOCOL["voxel_size_m"], backbone, CUE["mask_colourless"])
        save_prediction(pred, folder, Path(scene_dir).name)
        return {"frames": n}
    return build


def build_baseline(name: str, scene_dir: str, eval_cfg: Mapping[str, Any]):
    def build(folder: Path) -> Dict[str, Any]:
        from atlas.baselines.gt_fusion import fuse_true_depth, save_prediction
        from atlas.baselines.mvs import mvs_reconstruct
        from atlas.data.prepare import load_scene_gt
        from atlas.evaluation.scene_eval import SceneEvaluator

        grid, _, _ = load_scene_gt(scene_dir, PROTOCOL["voxel_size_m"])
        if name == "mvs":
            pred = mvs_reconstruct(scene_dir, grid, trunc_vox=float(eval_cfg["trunc_vox"]),
                                   max_depth_m=float(eval_cfg["max_depth_m"]), **dict(eval_cfg["mvs"]))
        else:
            ev = SceneEvaluator(scene_dir, PROTOCOL["voxel_size_m"], max_depth_m=float(eval_cfg["max_depth_m"]),
                                trunc_vox=float(eval_cfg["trunc_vox"]), gt_surface="auto", depth_metrics=False)
            pred = fuse_true_depth(ev, grid)
        save_prediction(pred, folder, Path(scene_dir).name)
        return {}
    return build


def build_model(ckpt: str, scene_dir: str, precision: str, num_frames: Optional[int], threads: str,
                near_prior: Optional[int], mask_colourless: bool = True, min_frames: int = 2):
    def build(folder: Path) -> Dict[str, Any]:
        cmd = [sys.executable, str(ROOT / "reconstruct.py"), f"ckpt={ckpt}", f"scene={scene_dir}", f"out={folder}",
               f"precision={precision}", f"num_frames={'null' if num_frames is None else num_frames}",
               f"torch_threads={threads}", f"mesh_near_prior_vox={'null' if near_prior is None else near_prior}",
               f"mask_colourless={str(bool(mask_colourless)).lower()}", f"mesh_prior_min_frames={int(min_frames)}"]
        wall = _run(cmd, folder / "run.log")
        info = json.loads((folder / f"{Path(scene_dir).name}.json").read_text())
        return {"frames": info.get("num_frames"), "reconstruct_wall_s": wall,
                "reconstruct_timings_s": info.get("timings_s"),
                "grid_dims": info.get("grid", {}).get("dims"), "reconstruct_command": " ".join(["python"] + cmd[1:])}
    return build


def git_commit() -> str:
    try:
        sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=str(ROOT), capture_output=True, text=True,
                             check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=str(ROOT),
                               capture_output=True, text=True, check=True).stdout.strip()
        return sha + ("+dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def compose_picture(path: Path, scene: str, panels: Sequence[tuple], title: str) -> None:
    """A 2 x 4 grid of the PNGs ``panels`` = [(png path or None, caption), ...] (row-major), written atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from PIL import Image

    from atlas.runtime.io import atomic_path

    fig, axes = plt.subplots(2, 4, figsize=(16, 6.9))
    for ax, (png, caption) in zip(axes.ravel(), panels):
        ax.axis("off")
        if png is not None and Path(png).is_file():
            ax.imshow(Image.open(png).convert("RGB"))
        else:
            ax.text(0.5, 0.5, "not run", ha="center", va="center", transform=ax.transAxes, color="grey")
        ax.set_title(caption, fontsize=10)
    fig.suptitle(title, fontsize=12)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=80)
    plt.close(fig)


def _picture(folder: Optional[str], scene: str, what: str) -> Optional[Path]:
    return None if folder is None else Path(folder) / "pictures" / f"{scene}_{what}.png"


def scene_picture(out: Path, name: str, scene: str, rec: Mapping[str, Any], first_ckpt: Optional[str]) -> Path:
    model = rec.get("model", {}).get(first_ckpt) if first_ckpt else None
    folders = {m: (rec[m]["folder"] if m in rec else None) for m in BASELINES}
    folders["model"] = model["folder"] if model else None
    gt_from = next((f for f in folders.values() if f), None)

    def cap(m: str, error: bool = False) -> str:
        r = model if m == "model" else rec.get(m)
        label = TITLES[m] + (f" `{first_ckpt}`" if m == "model" and first_ckpt else "")
        f = f", F {r['scores']['F']:.3f}" if r else ""
        return (f"{label}: error (0-{2 * PROTOCOL['threshold_m']:.2f} m)" if error else label) + f
    panels = [(_picture(gt_from, scene, "gt"), "ground truth (depth-fused GT TSDF)"),
              (_picture(folders["model"], scene, "model"), cap("model")),
              (_picture(folders["cue"], scene, "cue"), cap("cue")),
              (_picture(folders["mvs"], scene, "mvs"), cap("mvs")),
              (_picture(folders["gt_fusion"], scene, "gt_fusion"), cap("gt_fusion")),
              (_picture(folders["model"], scene, "model_error"), cap("model", True)),
              (_picture(folders["cue"], scene, "cue_error"), cap("cue", True)),
              (_picture(folders["mvs"], scene, "mvs_error"), cap("mvs", True))]
    path = out / f"{name}_{scene}.png"
    compose_picture(path, scene, panels, f"{scene}: 8 cm voxels, atlas_fixed, threshold 12 cm")
    return path


# -- the command -----------------------------------------------------------------------------------------------------

def main(argv=None) -> Dict[str, Any]:
    args = tool_args(argv, {"ckpt": "weights/synthetic.ckpt", "name": None, "scenes": None, "real_root": None,
                            "scratch": None, "baselines": list(BASELINES), "precision": "auto", "num_frames": "all",
                            "cue_image_size": None, "torch_threads": "auto", "pictures": True, "force": False,
                            "out": str(OUT), "mesh_near_prior_vox": "default", "mask_colourless": "default",
                            "mesh_prior_min_frames": "default"},
                     __doc__, types={"ckpt": Any, "scenes": Any, "num_frames": Any, "precision": Any,
                                     "torch_threads": Any, "cue_image_size": Any, "mesh_near_prior_vox": Any, "mask_colourless": Any,
                                     "mesh_prior_min_frames": Any})
    from omegaconf import OmegaConf

    from common import machine_info
    from atlas.model.checkpoint import read_checkpoint
    from atlas.runtime.threads import apply_torch_threads

    ckpts = [str((ROOT / c).resolve()) if not Path(c).is_absolute() else c for c in as_list(args["ckpt"])]
    labels = unique_labels(ckpts)
    name = str(args["name"] or derive_name(ckpts))
    real_root = Path(args["real_root"] or ROOT.parent / "shared" / "real").resolve()
    scratch = Path(args["scratch"] or Path(tempfile.gettempdir()) / "atlas_real").resolve()
    if scratch == real_root or real_root in scratch.parents or ROOT in scratch.parents:
        raise SystemExit(f"error: scratch={scratch} must lie outside the real root and the repository")
    scenes = as_list(args["scenes"]) or sorted(p.name for p in real_root.iterdir() if (p / "pose").is_dir())
    baselines = as_list(args["baselines"])
    unknown = sorted(set(baselines) - set(BASELINES))
    if unknown:
        raise SystemExit(f"error: unknown baseline(s) {unknown}; known: {', '.join(BASELINES)}")
    nf = None if str(args["num_frames"]).lower() in ("all", "none", "null") else int(args["num_frames"])
    near_prior = args["mesh_near_prior_vox"]  # reconstruct.py's (conf/reconstruct.yaml) unless given; part of the cache key
    if str(near_prior) == "default":
        near_prior = OmegaConf.load(ROOT / "conf" / "reconstruct.yaml").mesh_near_prior_vox
    near_prior = None if near_prior is None else int(near_prior)
    mask = args["mask_colourless"]  # reconstruct.py's unless given; part of the cache key
    if str(mask) == "default":
        mask = OmegaConf.load(ROOT / "conf" / "reconstruct.yaml").mask_colourless
    mask = str(mask).lower() in ("true", "1", "yes")
    min_frames = args["mesh_prior_min_frames"]  # reconstruct.py's unless given; part of the cache key
    if str(min_frames) == "default":
        min_frames = OmegaConf.load(ROOT / "conf" / "reconstruct.yaml").mesh_prior_min_frames
    min_frames = int(min_frames)
    from atlas.runtime.precision import resolve_precision

    precision = resolve_precision(args["precision"])
    threads = str(args["torch_threads"])
    out = Path(args["out"])
    out = out if out.is_absolute() else ROOT / out
    eval_cfg = OmegaConf.to_container(OmegaConf.load(ROOT / "conf" / "tools" / "evaluate.yaml"), resolve=False)
    model_cfgs = {c: read_checkpoint(c)["hyper_parameters"]["cfg"] for c in ckpts}
    ckpt_sha = {c: file_sha256(c) for c in ckpts}
    cue_size = list(args["cue_image_size"] or (model_cfgs[ckpts[0]].get("image_size") if ckpts else None)
                    or [160, 120])
    load_start = os.getloadavg()[0]
    apply_torch_threads(threads, log=print)
    t_all = time.perf_counter()
    per_scene: Dict[str, Dict[str, Any]] = {}
    prepared: Dict[str, Any] = {}
    for scene in scenes:
        src = real_root / scene
        if not src.is_dir():
            raise SystemExit(f"error: {src}: no such scene folder")
        prep = prepare(src, scratch, force=bool(args["force"]))
        prepared[scene] = prep
        sdir = prep["scene_dir"]
        rec: Dict[str, Any] = {}
        for b in baselines:
            if b in CUE_BACKBONES:
                backbone = cue_backbone(CUE_BACKBONES[b])
                params = {"num_frames": "all" if nf is None else nf, "image_size": cue_size, **CUE,
                          **({"backbone": backbone} if backbone else {})}
                build = build_cue(sdir, nf, cue_size, backbone)
            else:
                params = {"trunc_vox": eval_cfg["trunc_vox"], "max_depth_m": eval_cfg["max_depth_m"],
                          **({"mvs": eval_cfg["mvs"]} if b == "mvs" else {})}
                build = build_baseline(b, sdir, eval_cfg)
            rec[b] = method_result(b, params, scene, prep, scratch, build, threads, bool(args["pictures"]),
                                   bool(args["force"]))
        rec["model"] = {}
        for c, lab in zip(ckpts, labels):
            params = {"ckpt_sha256": ckpt_sha[c], "precision": precision, "num_frames": "all" if nf is None else nf,
                      "mesh_near_prior_vox": near_prior, "mask_colourless": mask, "mesh_prior_min_frames": min_frames}
            r = method_result("model", params, scene, prep, scratch,
                              build_model(c, sdir, precision, nf, threads, near_prior, mask, min_frames),
                              threads, bool(args["pictures"]), bool(args["force"]))
            r["ckpt"] = c
            rec["model"][lab] = r
        per_scene[scene] = rec

    flat = {s: {**{m: r["scores"] for m, r in rec.items() if m != "model"},
                "model": {c: r["scores"] for c, r in rec["model"].items()}} for s, rec in per_scene.items()}
    summary = summarise(flat, "F")
    pics = {}
    if args["pictures"]:
        for scene, rec in per_scene.items():
            pics[scene] = str(scene_picture(out, name, scene, rec, labels[0] if labels else None))
    machine = machine_info()
    commit = git_commit()
    report = {
        "name": name, "commit": commit, "cpu": machine["cpu"], "machine": machine, "precision": precision,
        "num_frames": "all" if nf is None else nf, "protocol": PROTOCOL, "real_root": str(real_root),
        "scratch": str(scratch), "ckpts": dict(zip(labels, ckpts)), "mesh_near_prior_vox": near_prior,
        "mask_colourless": mask, "mesh_prior_min_frames": min_frames,
        "ckpt_sha256": {lab: ckpt_sha[c] for lab, c in zip(labels, ckpts)},
        "cue": {"image_size": cue_size, **CUE}, "mvs": eval_cfg["mvs"], "baselines": baselines,
        "prepare": {s: {"key": p["key"], "cached": p["cached"], "times_s": p["times_s"], "check": p.get("check")}
                    for s, p in prepared.items()},
        "scenes": {s: {**{m: {**r["scores"], "build_s": r["build_s"], "score_s": r["score_s"], "cached": r["cached"],
                              "computed_at": r.get("commit"),
                              **{k: r[k] for k in ("frames", "reconstruct_timings_s", "grid_dims")
                                 if r.get(k) is not None}}
                          for m, r in rec.items() if m != "model"},
                       "model": {c: {**r["scores"], "build_s": r["build_s"], "score_s": r["score_s"],
                                     "cached": r["cached"], "computed_at": r.get("commit"), "ckpt": r["ckpt"],
                                     **{k: r[k] for k in ("frames", "reconstruct_timings_s", "grid_dims")
                                        if r.get(k) is not None}}
                                 for c, r in rec["model"].items()}}
                   for s, rec in per_scene.items()},
        "summary_F": summary, "pictures": pics, "wall_s": time.perf_counter() - t_all,
        "load_avg_1min_start": load_start, "torch_threads": threads,
    }
    md = [f"# Real scenes: `{name}`", "",
          f"F-score, 8 cm voxels, `evaluate.py protocol=atlas_fixed threshold_m=0.12`, "
          f"{'every frame' if nf is None else f'{nf} frames'}; model precision `{precision}`; model meshed with "
          f"`mesh_near_prior_vox={'null' if near_prior is None else near_prior} mesh_prior_min_frames={min_frames} "
          f"mask_colourless={str(mask).lower()}`; "
          f"commit `{commit}`, {machine['cpu']}. Checkpoint(s): " + ", ".join(f"`{l}` = `{c}`" for l, c in
                                                                           zip(labels, ckpts)) + ".", "",
          *markdown_table(summary), ""]
    if len(ckpts) > 1:
        md += ["Model F per checkpoint:", "", *per_ckpt_table(flat, summary), ""]
    md += ["Seconds on this machine (build the reconstruction + score it with `evaluate.py`; cached steps show "
           "the time they took when they ran; `model` = the first checkpoint):", "", *timing_table(report), "",
           "Cue alone: the ray cue without weights (`benchmarks/ray_cost_probe.py`'s; census / NCC cue: the variance of "
           "`backbone=census`'s bits / `backbone=ncc`'s normalised patches instead of the colour's), "
           f"{cue_size[0]}x{cue_size[1]} images, {'every frame' if nf is None else f'{nf} frames'}, on the GT grid; "
           "MVS (`evaluate.py`'s options) and true-depth fusion on the GT grid too (so the latter's L1 is 0 by "
           "construction). Made by `python benchmarks/real_scenes.py"
           + "".join(f" {a}" for a in (argv if argv is not None else sys.argv[1:])) + "`.", ""]
    write_json_atomic(out / f"{name}.json", json.loads(json.dumps(report, default=str)))
    write_text_atomic(out / f"{name}.md", "\n".join(md).rstrip() + "\n")
    print("\n".join(md))
    return report


if __name__ == "__main__":
    main()
