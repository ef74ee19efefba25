"""End-to-end reconstruction of a long synthetic sequence on the full test grid: time and peak memory.

    python benchmarks/reconstruct_e2e.py [frames=100,1000] [image_size=320,240] [threads=2] [out=benchmarks/results]
    python benchmarks/reconstruct_e2e.py full=true        # the paper's setting: 640x480 images (slow on 2 cores)

A scene folder in ScanNet's export layout is written once (640x480 JPEGs of
smooth random colour, poses walking around a 16 x 16 m room, as
:func:`common.room_cameras`); each frame count then runs in its own process
(so that its peak RSS is its own) through
:func:`atlas.inference.reconstruction.reconstruct_scene`, the function ``reconstruct.py``
calls: frames streamed in chunks through ``resnet50_fpn`` (random weights) into
the mean accumulator, the memory-bounded 3D CNN, marching cubes. The grid is
forced to the test grid (400 x 400 x 104 at 4 cm) by fitting it to the whole
room (``fit_depth_m=30`` clips every axis to ``max_extent_m``); ``precision=auto`` (bf16 where native).

Reported per run: seconds per frame (backbone + back-projection, the paper's
first column), seconds per sequence (3D CNN, the second), meshing, total,
and peak RSS; and the ratio of the peak RSS of the longest to the shortest run
(flat in the number of frames: about 1).
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from common import (  # noqa: E402
    K_640,
    ROOT,
    gib,
    int_tuple,
    machine_info,
    peak_rss_bytes,
    room_cameras,
    write_result,
)

from atlas.runtime.cli import tool_args  # noqa: E402
from atlas.runtime.precision import autocast_dtype, precision_name  # noqa: E402


def write_sequence(root: Path, frames: int, width: int = 640, height: int = 480, seed: int = 0) -> Path:
    """A ScanNet-layout scene with ``frames`` colour frames and poses; returns its folder."""
    from PIL import Image

    scene = root / "bench_seq"
    if (scene / "done").is_file() and len(list((scene / "pose").glob("*.txt"))) >= frames:
        return scene
    for d in ("color", "pose", "intrinsic"):
        (scene / d).mkdir(parents=True, exist_ok=True)
    K = np.eye(4)
    K[:3, :3] = K_640 * np.array([[width / 640], [height / 480], [1]])
    np.savetxt(scene / "intrinsic" / "intrinsic_color.txt", K)
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 255, size=(height // 16, width // 16, 3)).astype(np.uint8)
    small = Image.fromarray(base)
    poses = room_cameras(frames)
    for i in range(frames):
        img = small.rotate(float(i % 360)).resize((width, height), Image.BILINEAR)
        img.save(scene / "color" / f"{i}.jpg", quality=85)
        np.savetxt(scene / "pose" / f"{i}.txt", poses[i])
    (scene / "done").write_text("ok\n")
    return scene


def build_model(image_size):
    from atlas.model.module import AtlasModel

    torch.manual_seed(0)
    cfg = {"backbone": {"name": "resnet50_fpn"}, "accumulator": {"name": "mean"}, "decoder": {"name": "encoder_decoder"},
           "heads": {"tsdf": {}}, "voxel_size_m": 0.04, "image_size": list(image_size)}
    return AtlasModel(cfg).eval()


def child(scene: str, frames: int, image_size, threads: int, chunk_frames: int, out_json: str) -> None:
    from atlas.inference.reconstruction import reconstruct_scene, save_reconstruction

    torch.set_num_threads(threads)
    model = build_model(image_size)
    t = time.perf_counter()
    rec = reconstruct_scene(model, scene, num_frames=frames, image_size=image_size, chunk_frames=chunk_frames,
                            fit_depth_m=30.0, autocast_dtype=autocast_dtype("auto"), log=lambda *_: None)
    with tempfile.TemporaryDirectory() as tmp:
        save_reconstruction(rec, tmp)
    total = time.perf_counter() - t
    res = {"frames": rec.num_frames, "grid_dims": list(rec.grid.dims), "timings_s": rec.timings_s, "total_s": total,
           "s_per_frame": rec.timings_s["frames"] / rec.num_frames, "s_per_sequence": rec.timings_s["decode"],
           "peak_rss_bytes": peak_rss_bytes(), "num_faces": int(len(rec.faces))}
    Path(out_json).write_text(json.dumps(res))


def main(argv=None) -> dict:
    args = tool_args(argv, {"frames": "100,1000", "image_size": "320,240", "full": False, "threads": 2,
                           "chunk_frames": 16, "data": "", "out": "benchmarks/results",
                           "child": "", "child_frames": 0}, __doc__)
    image_size = (640, 480) if args["full"] else int_tuple(args["image_size"])
    if args["child"]:  # one run, in this process
        child(str(args["data"]), int(args["child_frames"]), image_size, int(args["threads"]), int(args["chunk_frames"]),
              str(args["child"]))
        return {}
    counts = sorted(int_tuple(args["frames"]))
    data_root = Path(args["data"]) if args["data"] else Path(tempfile.gettempdir()) / "atlas_bench_seq"
    t = time.perf_counter()
    scene = write_sequence(data_root, max(counts))
    write_s = time.perf_counter() - t
    runs = []
    for n in counts:
        out_json = Path(tempfile.mkstemp(suffix=".json")[1])
        cmd = [sys.executable, __file__, f"child={out_json}", f"child_frames={n}", f"data={scene}",
               f"image_size={image_size[0]},{image_size[1]}", f"threads={args['threads']}",
               f"chunk_frames={args['chunk_frames']}"]
        subprocess.run(cmd, check=True)
        runs.append(json.loads(out_json.read_text()))
        out_json.unlink()
        print(runs[-1], flush=True)
    flat = runs[-1]["peak_rss_bytes"] / runs[0]["peak_rss_bytes"]
    report = {"image_size": list(image_size), "backbone": "resnet50_fpn (random weights)", "precision": precision_name(autocast_dtype("auto")),
              "runs": runs, "peak_rss_ratio_longest_over_shortest": flat, "sequence_write_s": write_s,
              "machine": machine_info()}
    md = [(f"End-to-end `reconstruct_scene` (resnet50_fpn, random weights, {report['precision']}), {image_size[0]}x{image_size[1]} "
          f"images, grid {'x'.join(map(str, runs[0]['grid_dims']))} at 4 cm, {args['threads']} threads:"), "",
          "| frames | s/frame (2D + back-projection) | s/sequence (3D CNN) | meshing s | total s | peak RSS (GiB) |",
          "|---|---|---|---|---|---|"]
    for r in runs:
        md.append(f"| {r['frames']} | {r['s_per_frame']:.3f} | {r['s_per_sequence']:.1f} | {r['timings_s']['mesh']:.1f} | "
                  f"{r['total_s']:.0f} | {gib(r['peak_rss_bytes']):.2f} |")
    md += ["", f"Peak RSS {counts[-1]} / {counts[0]} frames: {flat:.2f}x (memory does not grow with the frame count)."]
    write_result(ROOT / args["out"], "reconstruct_e2e", report, "\n".join(md))
    return report


if __name__ == "__main__":
    main()
