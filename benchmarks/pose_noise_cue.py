"""How much do the photo-consistency cue and the learned model lose to pose errors of the size real captures have?

The ray cue alone (``benchmarks/ray_cost_probe.py``'s, census features by default) on the held-out
rooms, with every frame's pose perturbed by :func:`atlas.geometry.pose_noise.perturb_poses` (each frame
turned about its centre by ``N(0, rotation_deg^2)`` degrees about a random axis, its centre shifted by
``N(0, translation_m^2)`` metres per axis), and with ``ckpts=[...]`` each checkpoint's reconstruction
from the very same perturbed poses (``reconstruct.py``'s defaults), scored with ``evaluate.py``
(``atlas_fixed``, 8 cm, threshold 12 cm). The ground truth and the evaluation's trimming keep the exact
poses (``evaluate.py`` runs in a process of its own; only the reconstruction reads the perturbed ones).

    python benchmarks/pose_noise_cue.py [name=census] [data=data/synthetic] [scenes=[...]]
        [levels=[[0,0],[0.25,0.005],[0.5,0.01],[1.0,0.02]]] [backbone=census] [seed=0] [num_frames=all]
        [ckpts=[a.ckpt,b.ckpt]]

Writes ``benchmarks/results/pose_noise_cue/<name>.json`` and ``.md`` (F, precision, recall per level and method).
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from atlas.baselines.gt_fusion import save_prediction  # noqa: E402
from atlas.geometry.pose_noise import perturb_poses  # noqa: E402
from atlas.evaluation.invoke import run_evaluate, scenes_override  # noqa: E402
from atlas.runtime.cli import tool_args  # noqa: E402
from atlas.runtime.io import write_json_atomic, write_text_atomic  # noqa: E402

DEFAULT_LEVELS = [[0.0, 0.0], [0.25, 0.005], [0.5, 0.01], [1.0, 0.02]]


class perturbed_scene_poses:
    """Within the block, :class:`~atlas.data.scene.SceneFolder` reads every frame's pose perturbed at exactly
    ``rotation_deg`` / ``translation_m``, frame ``i`` by its own generator ``(seed, i)``: the same noise however
    the frames are read. :meth:`frames` perturbs poses already read the same way (the cue's frames, whose
    ground truth must be read with the files' poses: it records their hash)."""

    def __init__(self, rotation_deg: float, translation_m: float, seed: int) -> None:
        self.rotation_deg, self.translation_m, self.seed = float(rotation_deg), float(translation_m), int(seed)

    @property
    def active(self) -> bool:
        return bool(self.rotation_deg or self.translation_m)

    def pose(self, P, frame_id: int):
        """One camera-to-world ``(4, 4)`` (array or tensor) perturbed by frame ``frame_id``'s own draw."""
        P = torch.as_tensor(np.asarray(P))[None]
        return perturb_poses(P, self.rotation_deg, self.translation_m,
                             np.random.default_rng([self.seed, int(frame_id)]))[0]

    def frames(self, ids, cam_to_world):
        """``cam_to_world (T, 4, 4)`` of frames ``ids``, perturbed as the block reads them."""
        if not self.active:
            return cam_to_world
        return torch.stack([self.pose(p.double(), i).to(cam_to_world.dtype) for i, p in zip(ids, cam_to_world)])

    def __enter__(self):
        from atlas.data.scene import SceneFolder

        self._orig = SceneFolder.read_pose
        if self.active:
            orig, pose = self._orig, self.pose
            SceneFolder.read_pose = lambda folder, i: pose(orig(folder, i), i).numpy()
        return self

    def __exit__(self, *exc) -> None:
        from atlas.data.scene import SceneFolder

        SceneFolder.read_pose = self._orig


def _score(out: Path, data: str, scenes) -> dict:
    _, rec = run_evaluate([f"pred={out}", f"data={data}", scenes_override(scenes), "pictures=false"],
                          out, cwd=ROOT, stdout=subprocess.DEVNULL)
    mean = rec["mean"]["atlas"]
    return {**{k: float(mean[k]) for k in ("fscore", "prec", "recall", "l1")},
            "per_scene_fscore": {k: float(v["fscore"]) for k, v in rec["per_scene"]["atlas"].items()}}


def main(argv=None) -> dict:
    from learning_curve import held_out_scenes
    from ray_cost_probe import cue_prediction
    from real_scenes import cue_backbone

    args = tool_args(argv, {"name": "census", "data": "data/synthetic", "scenes": None, "levels": DEFAULT_LEVELS,
                            "backbone": "census", "seed": 0, "num_frames": "all", "out": None, "ckpts": []}, __doc__)
    scenes = args["scenes"] or held_out_scenes()
    scenes = [scenes] if isinstance(scenes, str) else list(scenes)
    nf = None if str(args["num_frames"]) in ("all", "None") else int(args["num_frames"])
    backbone = cue_backbone(None if str(args["backbone"]) == "colour" else str(args["backbone"]))
    base = Path(args["out"] or ROOT / "outputs" / "pose_noise_cue" / str(args["name"])).resolve()
    ckpts = [args["ckpts"]] if isinstance(args["ckpts"], str) else list(args["ckpts"] or [])
    models = {}
    if ckpts:
        from atlas.inference.reconstruction import reconstruct_scene, save_reconstruction
        from atlas.inference.run import load_model
        from real_scenes import unique_labels

        models = dict(zip(unique_labels(ckpts), (load_model(c) for c in ckpts)))
    rows = []
    for rot, trans in args["levels"]:
        tag = f"rot{float(rot):g}_t{float(trans):g}"
        t0 = time.perf_counter()
        out = base / tag / "cue"
        noise = perturbed_scene_poses(float(rot), float(trans), int(args["seed"]))
        for s in scenes:
            pred, _ = cue_prediction(Path(args["data"]) / s, nf, backbone=backbone, perturb_poses=noise.frames)
            save_prediction(pred, out, s)
        row = {"rotation_deg": float(rot), "translation_m": float(trans), "cue": _score(out, args["data"], scenes)}
        for label, model in models.items():
            out_m = base / tag / label
            with noise:
                for s in scenes:
                    save_reconstruction(reconstruct_scene(model, str(Path(args["data"]) / s), num_frames=nf,
                                                          log=lambda *a: None), str(out_m))
            row[label] = _score(out_m, args["data"], scenes)
        rows.append(row)
        print(f"rotation {rot} deg, translation {trans} m: " + ", ".join(
            f"{k} F {v['fscore']:.3f}" for k, v in row.items() if isinstance(v, dict)) +
            f" ({time.perf_counter() - t0:.0f} s)", flush=True)
    result = {"name": args["name"], "data": str(args["data"]), "scenes": scenes, "backbone": str(args["backbone"]),
              "seed": int(args["seed"]), "num_frames": str(args["num_frames"]), "protocol": "atlas_fixed",
              "ckpts": dict(zip(models, ckpts)), "rows": rows}
    dst = ROOT / "benchmarks" / "results" / "pose_noise_cue"
    write_json_atomic(dst / f"{args['name']}.json", result)
    title = "The cue and the models" if models else "The cue alone"
    lines = [f"# {title} under pose noise: `{args['name']}`", "",
             f"`{args['backbone']}` features, {', '.join(scenes)} of `{args['data']}`, every frame perturbed "
             f"(seed {args['seed']}), `atlas_fixed`, 8 cm, threshold 12 cm.", "",
             "| rotation (deg, per frame) | translation (m, per axis) | method | F | precision | recall |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        for method in ["cue", *models]:
            m = r[method]
            lines.append(f"| {r['rotation_deg']:g} | {r['translation_m']:g} | {method} | {m['fscore']:.3f} | "
                         f"{m['prec']:.3f} | {m['recall']:.3f} |")
    if models:
        lines += ["", "Checkpoints: " + ", ".join(f"`{k}` = `{v}`" for k, v in zip(models, ckpts)) + "."]
    cmd = f"python benchmarks/pose_noise_cue.py name={args['name']}" + (f" ckpts=[{','.join(ckpts)}]" if ckpts else "")
    lines += ["", f"Made by `{cmd}`."]
    write_text_atomic(dst / f"{args['name']}.md", "\n".join(lines) + "\n")
    return result


if __name__ == "__main__":
    main()
