"""Throughput of ScanNet preparation (``prepare_data.py dataset=scannet``) on this machine.

    python experiments/prepare_throughput.py [num_scenes=2] [num_frames=120] [workers=[1,2]] [out=experiments/results]
                                            [raw=DIR]   (keep the raw scenes there and reuse them next time)

Makes ``num_scenes`` ScanNet-like raw scenes from synthetic rooms: a
``.sens`` each, with 1296x968 JPEG colour and 640x480 zlib depth as ScanNet
records them, plus a labelled GT mesh. Then prepares them exactly as a real
run does (decode, resize the colour to 640x480, write the frames, fuse the GT
TSDF at 4 / 8 / 16 cm, label the voxels) with each worker count, and reports
frames per wall-clock second (frames written / time of the whole run,
process start-up of the pool included). Writes ``prepare_throughput.json``
and ``.md``.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np

from atlas.runtime.cli import tool_args

SCANNET_COLOR = (1296, 968)


def make_raw_scene(src: Path, raw_dir: Path) -> int:
    """A ScanNet-like .sens from a synthetic 640x480 scene (colour upsampled to 1296x968). Returns frames."""
    from PIL import Image

    from atlas.data.scene import SceneFolder
    from atlas.data.sens import (
        COLOR_COMPRESSION,
        DEPTH_COMPRESSION,
        SensFrame,
        SensHeader,
        encode_depth,
        intrinsic_4x4,
        write_sens,
    )

    scene = SceneFolder(src)
    Kd = scene.intrinsics_depth
    W, H = scene.color_size
    Kc = scene.intrinsics_color.copy()
    Kc[0] *= SCANNET_COLOR[0] / W
    Kc[1] *= SCANNET_COLOR[1] / H
    frames = []
    for i in scene.frame_ids:
        buf = io.BytesIO()
        Image.fromarray(scene.read_color(i)).resize(SCANNET_COLOR, Image.BILINEAR).save(buf, format="JPEG", quality=90)
        depth = np.asarray(Image.open(scene.path / "depth" / f"{i}.png"))
        frames.append(SensFrame(scene.read_pose(i), i, i, buf.getvalue(), encode_depth(depth.astype(np.uint16))))
    dw, dh = scene.depth_size
    header = SensHeader("benchmark", intrinsic_4x4(Kc), np.eye(4), intrinsic_4x4(Kd), np.eye(4), COLOR_COMPRESSION["jpeg"],
                        DEPTH_COMPRESSION["zlib"], SCANNET_COLOR[0], SCANNET_COLOR[1], dw, dh, 1000.0, len(frames))
    name = raw_dir.name
    write_sens(raw_dir / f"{name}.sens", header, frames)
    mesh = next(src.glob("*_vh_clean_2.labels.ply"))
    shutil.copyfile(mesh, raw_dir / f"{name}_vh_clean_2.labels.ply")
    return len(frames)


def main(argv=None) -> None:
    args = tool_args(argv, {"num_scenes": 2, "num_frames": 120, "workers": [1, 2], "out": str(ROOT / "experiments" / "results"),
                           "seed": 0, "raw": None}, __doc__ or "")
    from atlas.data.scannet import prepare_scannet
    from atlas.data.synthetic import generate_scenes
    from atlas.runtime.io import write_json_atomic, write_text_atomic

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        raw = Path(args["raw"]) if args["raw"] else tmp / "raw"
        t0 = time.perf_counter()
        total = 0
        for k in range(int(args["num_scenes"])):
            scene_dir = raw / "scans" / f"scene{k:04d}_00"
            if (scene_dir / f"{scene_dir.name}.sens").is_file():
                from atlas.data.sens import SensFile

                total += len(SensFile(scene_dir / f"{scene_dir.name}.sens"))
                continue
            src = generate_scenes(tmp / "synth", 1, seed=int(args["seed"]), first_index=k, gt_voxel_sizes_m=None,
                                  width=640, height=480, num_frames=int(args["num_frames"]))[0]
            total += make_raw_scene(src, scene_dir)
        print(f"{int(args['num_scenes'])} raw scenes ({total} frames) ready in {time.perf_counter() - t0:.1f} s", flush=True)
        rows = []
        for w in args["workers"]:
            out = tmp / f"out_{w}"
            s = prepare_scannet(raw, out, num_workers=int(w), progress=False)
            if s["errors"]:
                raise SystemExit(f"preparation failed: {s['errors']}")
            rows.append({"workers": int(w), "scenes": s["prepared"], "frames": s["frames"], "seconds": round(s["seconds"], 2),
                         "frames_per_s": round(s["frames_per_s"], 2)})
            print(json.dumps(rows[-1]), flush=True)
            shutil.rmtree(out)
    result = {"machine_cpus": os.cpu_count(), "load_average_1_5_15": list(os.getloadavg()), "colour": list(SCANNET_COLOR), "depth": [640, 480], "voxel_sizes_m": [0.04, 0.08, 0.16],
              "frames_per_scene": int(args["num_frames"]), "rows": rows}
    out = Path(args["out"])
    write_json_atomic(out / "prepare_throughput.json", result)
    md = ["| workers | scenes | frames | seconds | frames/s |", "|---|---|---|---|---|"]
    md += [f"| {r['workers']} | {r['scenes']} | {r['frames']} | {r['seconds']} | {r['frames_per_s']} |" for r in rows]
    write_text_atomic(out / "prepare_throughput.md", "\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    main()
