"""``reconstruct.py`` alone and beside a busy neighbour process, in one run, as a ratio.

    python benchmarks/reconstruct_neighbour.py [ckpt=weights/synthetic.ckpt] [pairs=3] [out=benchmarks/results]

One synthetic room (seed 0, all of its frames) is reconstructed by the command a user types,
``python reconstruct.py ckpt=... scene=... out=...``, each run in its own process with the default
``torch_threads=auto``: alone, then beside a plain Python loop that keeps one core busy (a sibling
process, so the thread policy counts it as another process), ``pairs`` times in turn, so that a slow
spell of the host hits both. Reported per run: the command's wall time (start-up, imports and writing
the mesh included) and its compute (the frames, the 3D CNN and meshing, from the timings the command
prints), the thread count it chose, and each pair's slowdown. Writes ``reconstruct_neighbour.json`` and
``.md``.
"""

from __future__ import annotations

import json
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Dict, List

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import ROOT, write_result  # noqa: E402
from trees import Neighbour  # noqa: E402

from atlas.runtime.cli import tool_args  # noqa: E402


def _run(ckpt: Path, scene: Path, out: Path) -> Dict:
    t = time.perf_counter()
    proc = subprocess.run([sys.executable, "reconstruct.py", f"ckpt={ckpt}", f"scene={scene}", f"out={out}"],
                          cwd=str(ROOT), capture_output=True, text=True)
    wall = time.perf_counter() - t
    if proc.returncode != 0:
        raise RuntimeError(f"reconstruct.py failed (exit {proc.returncode}):\n{proc.stdout[-2000:]}{proc.stderr[-2000:]}")
    timings = json.loads(proc.stdout.strip().splitlines()[-1])
    threads = re.search(r"torch_threads=\S*:? (\d+)", proc.stdout)
    return {"wall_s": wall, "compute_s": float(sum(timings.values())), "timings_s": timings,
            "threads": int(threads.group(1)) if threads else None}


def main(argv=None) -> Dict:
    args = tool_args(argv, {"ckpt": "weights/synthetic.ckpt", "pairs": 3, "out": "benchmarks/results"}, __doc__)
    from atlas.data.synthetic import generate_scenes

    ckpt = (ROOT / str(args["ckpt"])).resolve()
    tmp = Path(tempfile.mkdtemp(prefix="atlas_recon_nb_"))
    try:
        generate_scenes(tmp / "rooms", 1, seed=0)
        scene = tmp / "rooms" / "synth_0000"
        runs: Dict[str, List[Dict]] = {"alone": [], "neighbour": []}
        _run(ckpt, scene, tmp / "warm")  # the first run fills the file cache for both sides
        for _ in range(max(1, int(args["pairs"]))):
            runs["alone"].append(_run(ckpt, scene, tmp / "out"))
            with Neighbour():
                runs["neighbour"].append(_run(ckpt, scene, tmp / "out"))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    report: Dict = {"ckpt": str(args["ckpt"]), "runs": runs}
    for key in ("wall_s", "compute_s"):
        a = statistics.median(r[key] for r in runs["alone"])
        b = statistics.median(r[key] for r in runs["neighbour"])
        report[key] = {"alone": a, "neighbour": b, "slowdown": b / a,
                       "pair_slowdowns": [n[key] / m[key] for m, n in zip(runs["alone"], runs["neighbour"])]}
    md = [f"`reconstruct.py ckpt={args['ckpt']}` on one synthetic room (all its frames), alone and beside a busy "
          f"neighbour process, {len(runs['alone'])} pairs in turn, medians (threads chosen: alone "
          f"{sorted({r['threads'] for r in runs['alone']})}, beside the neighbour "
          f"{sorted({r['threads'] for r in runs['neighbour']})}):", "",
          "| time | alone s | with neighbour s | slowdown (each pair) |", "|---|---|---|---|"]
    for key, label in (("wall_s", "the whole command"), ("compute_s", "the reconstruction (pose check, frames, 3D CNN, meshing)")):
        r = report[key]
        md.append(f"| {label} | {r['alone']:.2f} | {r['neighbour']:.2f} | {r['slowdown']:.2f}x ("
                  + ", ".join(f"{x:.2f}x" for x in r["pair_slowdowns"]) + ") |")
    write_result(ROOT / str(args["out"]), "reconstruct_neighbour", report, "\n".join(md))
    return report


if __name__ == "__main__":
    main()
