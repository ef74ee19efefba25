"""How long evaluating one large scene takes: a 400x400x104 grid (4 cm) with 1000 frames.

    python experiments/eval_speed.py [frames=1000] [width=320] [height=240] [threads=1] [protocols=together|each]
                                    [out=/tmp/atlas_eval_speed]

Builds a 16 x 16 x 4.16 m room (walls, an inner wall, 40 boxes) as a scene
folder in ScanNet's layout: ``frames`` camera poses along a path through the
room, depth rendered by ray casting, the GT TSDF fused at 4 cm on the
400x400x104 test grid (SPEC §3). The "prediction" is the GT mesh with 1 cm
of vertex noise and the GT TSDF with noise. Then it times
:class:`~atlas.evaluation.scene_eval.SceneEvaluator` (loading the ground
truth) and ``evaluate_all`` under all three protocols at once (shared
rendering), with 2D depth metrics, ``points=dense``; ``protocols=each`` also
times each protocol alone (about twice as long). Setting up the scene is
timed separately (it is the data preparation, not the evaluation). Each
phase reports wall-clock seconds and the CPU seconds of this process (on a
shared machine the wall clock includes waiting for a core; Open3D's ray
casting may use more than one thread, so CPU can exceed wall).
``width=640 height=480`` is the full ScanNet depth size.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch


def room_mesh(seed: int = 0):
    """Vertices ``(V, 3)`` and faces of a 16 x 16 x 4.16 m room with an inner wall and 40 boxes (metres, Z up)."""
    import trimesh

    rng = np.random.default_rng(seed)
    parts = []
    for extents, centre in [((16.0, 16.0, 0.1), (8.0, 8.0, -0.05)), ((16.0, 16.0, 0.1), (8.0, 8.0, 4.05)),
                            ((0.1, 16.0, 4.0), (-0.05, 8.0, 2.0)), ((0.1, 16.0, 4.0), (16.05, 8.0, 2.0)),
                            ((16.0, 0.1, 4.0), (8.0, -0.05, 2.0)), ((16.0, 0.1, 4.0), (8.0, 16.05, 2.0)),
                            ((0.15, 9.0, 3.0), (8.0, 4.5, 1.5))]:
        b = trimesh.creation.box(extents=extents)
        b.apply_translation(centre)
        parts.append(b)
    for _ in range(40):
        e = rng.uniform([0.3, 0.3, 0.3], [1.5, 1.5, 1.8])
        c = rng.uniform([1.0, 1.0, 0.0], [15.0, 15.0, 0.0])
        b = trimesh.creation.box(extents=e)
        b.apply_translation((c[0], c[1], e[2] / 2))
        parts.append(b)
    m = trimesh.util.concatenate(parts)
    m = m.subdivide_to_size(0.25)  # ScanNet-like face sizes, so that the vertex noise means something
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)


def camera_path(n: int) -> np.ndarray:
    """``(n, 4, 4)`` camera-to-world poses (OpenCV axes): a loop through the room at 1.5 m, looking ahead and down."""
    poses = np.zeros((n, 4, 4))
    for i in range(n):
        t = 2 * np.pi * i / n
        eye = np.array([8 + 5.5 * np.cos(t), 8 + 5.5 * np.sin(2 * t) * 0.9, 1.5])
        yaw = t * 3.0
        fwd = np.array([np.cos(yaw), np.sin(yaw), -0.35])
        fwd /= np.linalg.norm(fwd)
        right = np.cross(fwd, [0, 0, 1.0])
        right /= np.linalg.norm(right)
        down = np.cross(fwd, right)
        poses[i, :3, :3] = np.stack([right, down, fwd], 1)
        poses[i, :3, 3] = eye
        poses[i, 3, 3] = 1
    return poses


def make_scene(root: Path, frames: int, width: int, height: int) -> Path:
    """Write the benchmark scene folder (depth, poses, intrinsics, GT mesh, gt/tsdf_04.npz)."""
    from PIL import Image

    from atlas.geometry.fusion import fuse_depth_tsdf
    from atlas.geometry.grid import VoxelGrid
    from atlas.geometry.raycast import MeshRaycaster
    from atlas.runtime.io import save_npz_atomic, write_ply

    scene = root / "bench_0000"
    for d in ("depth", "pose", "intrinsic", "gt", "color"):
        (scene / d).mkdir(parents=True, exist_ok=True)
    v, f = room_mesh()
    write_ply(scene / "bench_0000_vh_clean_2.ply", v, f)
    K = np.array([[0.9 * width, 0, width / 2 - 0.5], [0, 0.9 * width, height / 2 - 0.5], [0, 0, 1]])
    K4 = np.eye(4)
    K4[:3, :3] = K
    for name in ("intrinsic_color", "intrinsic_depth"):
        np.savetxt(scene / "intrinsic" / f"{name}.txt", K4)
    poses = camera_path(frames)
    caster = MeshRaycaster(v, f)
    depths = np.zeros((frames, height, width), np.float32)
    grey = np.full((height, width, 3), 128, np.uint8)
    for i, P in enumerate(poses):
        depths[i] = caster.cast(K, P, height, width)["depth"]
        mm = np.clip(np.round(depths[i] * 1000), 0, 65535).astype(np.uint16)
        Image.fromarray(mm).save(scene / "depth" / f"{i}.png")
        np.savetxt(scene / "pose" / f"{i}.txt", P)
        if i == 0:
            Image.fromarray(grey).save(scene / "color" / "0.jpg")
    grid = VoxelGrid((0.02, 0.02, -0.06), 0.04, (400, 400, 104))
    tsdf, _ = fuse_depth_tsdf(torch.from_numpy(np.round(depths * 1000) / 1000), torch.from_numpy(K), torch.from_numpy(poses),
                              grid, 3.0, 3.0)
    save_npz_atomic(scene / "gt" / "tsdf_04.npz", {"tsdf": tsdf.numpy(), "origin_m": np.asarray(grid.origin_m),
                                                   "voxel_size_m": np.asarray(grid.voxel_size_m),
                                                   "dims": np.asarray(grid.dims)})
    return scene


def main(argv=None) -> None:
    from atlas.runtime.cli import tool_args

    args = tool_args(argv, {"frames": 1000, "width": 320, "height": 240, "threads": 1, "out": "/tmp/atlas_eval_speed",
                           "protocols": "together"}, __doc__)
    if args["protocols"] not in ("each", "together"):
        raise SystemExit("protocols must be 'each' (time each protocol, then all three) or 'together'")
    torch.set_num_threads(int(args["threads"]))
    from atlas.data.prepare import load_scene_gt
    from atlas.evaluation.protocols import PROTOCOLS
    from atlas.evaluation.scene_eval import Prediction, SceneEvaluator

    timings = {}

    class _Timer:
        def __init__(self, name):
            self.name = name

        def __enter__(self):
            self.t, self.c = time.perf_counter(), time.process_time()

        def __exit__(self, *exc):
            timings[self.name] = {"wall_s": round(time.perf_counter() - self.t, 1),
                                  "cpu_s": round(time.process_time() - self.c, 1)}

    with _Timer("setup_scene"):
        scene = make_scene(Path(args["out"]), int(args["frames"]), int(args["width"]), int(args["height"]))
    with _Timer("load_ground_truth"):
        ev = SceneEvaluator(str(scene), 0.04, threshold_m=0.05, gt_surface="mesh")
    grid, tsdf, _ = load_scene_gt(scene, 0.04)
    rng = np.random.default_rng(0)
    v = ev.gt_mesh["vertices"] + rng.normal(0, 0.01, ev.gt_mesh["vertices"].shape)
    noisy = np.clip(tsdf + rng.normal(0, 0.05, tsdf.shape).astype(np.float32), -1, 1)
    pred = Prediction(v, ev.gt_mesh["faces"], tsdf=noisy, grid=grid)
    scores = {}
    names = list(PROTOCOLS) if args["protocols"] == "each" else []
    for name in names:
        fresh = SceneEvaluator(str(scene), 0.04, threshold_m=0.05, gt_surface="mesh")  # nothing cached
        with _Timer(f"evaluate_{name}"):
            scores[name] = fresh.evaluate_all(pred, [name])[name]
    with _Timer("evaluate_all_three"):
        ev.evaluate_all(pred, list(PROTOCOLS))
    report = {"grid": list(grid.dims), "voxel_size_m": 0.04, "frames": int(args["frames"]),
              "depth_size": [int(args["width"]), int(args["height"])], "torch_threads": int(args["threads"]),
              "gt_mesh_faces": int(len(ev.gt_mesh["faces"])), "timings": timings,
              "fscore": {k: round(float(s["fscore"]), 3) for k, s in scores.items()}}
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
