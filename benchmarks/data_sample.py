"""One cold training sample of the CPU recipe, by stage, and each data speed-up against the path it replaced.

    python benchmarks/data_sample.py [samples=40] [threads=2] [data=DIR] [out=benchmarks/results]

"Cold" is the first epoch of ``train_speed.py``'s window: every sample draws a room read for the first
time (a fresh dataset, the synthetic rooms of ``data``, generated under a temporary folder when not
given). Two tables:

* the stages of ``SceneDataset.__getitem__`` (the room's folder and poses, its GT volumes, the
  frames, the GT resampling), median ms per sample;
* the speed-ups, each timed against the path it replaced, the two alternating sample by sample in
  this process on the same inputs, with a check that both give the same bytes:
  colour frames (torchvision's JPEG decoder + one batched torch resize, against PIL's decoder and
  resize frame by frame), GT files (the arrays used and one source hash per room, against every
  array and the hash per file), GT resampling (the compiled gather against the PyTorch path), and
  the ray cue's march (``ray_argmin_depth``, timed alone: its previous kernel is not kept).

Writes ``data_sample.json`` and ``data_sample.md``.
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path
from typing import Dict, List

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from atlas.runtime.cli import tool_args  # noqa: E402
from benchmarks.common import scratch_dir  # noqa: E402
from atlas.runtime.io import write_json_atomic, write_text_atomic  # noqa: E402


def _timed(fn, *a, **k):
    t = time.perf_counter()
    r = fn(*a, **k)
    return r, time.perf_counter() - t


def main(argv=None) -> None:
    args = tool_args(argv, {"samples": 40, "threads": 2, "data": None, "out": "benchmarks/results"}, __doc__)
    torch.set_num_threads(int(args["threads"]))
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    import atlas.data.scenes as S
    from atlas.data import prepare
    from atlas.data.placement import sample_placement
    from atlas.data.scene import read_image
    from atlas.geometry import resample as R
    from atlas.geometry.ray_cost import ray_argmin_depth
    from atlas.model.module import AtlasModel
    from atlas.training.run import build_datamodule
    from benchmarks.common import machine_info

    data = Path(args["data"]) if args["data"] else scratch_dir("atlas_data_sample_")
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("train", overrides=["experiment=synthetic_cpu", f"paths.data_dir={data}",
                                          f"out_dir={scratch_dir('atlas_data_sample_out_')}"])
    model = AtlasModel(OmegaConf.to_container(cfg, resolve=True))
    n = int(args["samples"])

    # 1. the stages of a cold sample
    dm = build_datamodule(cfg, model)
    dm.setup()
    ds = dm.train_set
    stages: Dict[str, List[float]] = {k: [] for k in ("scene", "gt", "frames", "resample", "total")}
    clock: Dict[str, float] = {}

    def wrap(name, fn):
        def inner(*a, **k):
            r, dt = _timed(fn, *a, **k)
            clock[name] = clock.get(name, 0.0) + dt
            return r
        return inner

    ds._scene = wrap("scene", ds._scene)
    ds._gt = wrap("gt", ds._gt)
    ds._frames = wrap("frames", ds._frames)
    real_resample = S.resample_gt
    S.resample_gt = wrap("resample", real_resample)
    torch.manual_seed(0)
    samples = []
    try:
        for i in range(n):
            clock.clear()
            s, dt = _timed(ds.__getitem__, i)
            samples.append(s)
            stages["total"].append(dt)
            for k in ("scene", "gt", "frames", "resample"):
                stages[k].append(clock.get(k, 0.0))
    finally:
        S.resample_gt = real_resample
    stage_ms = {k: 1e3 * statistics.median(v) for k, v in stages.items()}

    # 2. each speed-up against the path it replaced, alternating, same inputs
    scenes = [ds._scene(name) for name in ds.scene_names[:n]]
    size = ds.image_size
    ab: Dict[str, Dict[str, List[float]]] = {k: {"now": [], "before": []} for k in ("frames", "gt", "resample")}
    same = {k: True for k in ab}

    def frames_before(scene, ids):  # PIL's decoder and resize, frame by frame
        images, Ks = [], []
        for fid in ids:
            img = read_image(scene.color_path(fid), None)  # PIL's decoder (the JPEG fast path is for mode "RGB")
            img, K = S.resize_image(img, scene.color_intrinsics(fid), size)
            images.append(torch.from_numpy(np.array(img, copy=True)).permute(2, 0, 1))
            Ks.append(K)
        return torch.stack(images), torch.as_tensor(np.stack(Ks), dtype=torch.float32)

    def gt_before(scene, voxel_size):  # every array of each file, the poses hashed per file
        path = prepare._gt_path(scene.path, voxel_size)
        with np.load(path, allow_pickle=False) as f:
            arrays = {k: f[k] for k in f.files}
        assert str(arrays["source_hash"].item()) == prepare.gt_source_hash(scene, int(arrays["frame_stride"].item()))
        return arrays["tsdf"].astype(np.float32)

    rng = np.random.default_rng(0)
    scales = [g.voxel_size_m for g in ds.pyramid.grids]
    for k, scene in enumerate(scenes):
        ids = sorted(rng.choice(scene.frame_ids, size=min(ds.num_frames, len(scene.frame_ids)), replace=False))
        order = (0, 1) if k % 2 == 0 else (1, 0)
        for which in order:
            if which == 0:
                got, dt = _timed(S.load_frames, scene, ids, size, True)
                ab["frames"]["now"].append(dt)
                now_frames = got
            else:
                got, dt = _timed(frames_before, scene, ids)
                ab["frames"]["before"].append(dt)
                before_frames = got
        same["frames"] &= torch.equal(now_frames["images"], before_frames[0]) and torch.equal(
            now_frames["intrinsics"], before_frames[1])
        fresh = type(scene)(scene.path)  # a folder object whose hash is not kept yet
        for which in order:
            if which == 0:
                got, dt = _timed(lambda: [prepare.load_scene_gt(fresh, v)[1] for v in scales])
                ab["gt"]["now"].append(dt)
                now_gt = got
            else:
                got, dt = _timed(lambda: [gt_before(scene, v) for v in scales])
                ab["gt"]["before"].append(dt)
                before_gt = got
        same["gt"] &= all(np.array_equal(a, b) for a, b in zip(now_gt, before_gt))
        name = ds.scene_names[k]
        grid, tsdf, labels = ds._gt(name, scales[0])
        lo, hi = ds._bounds(name)
        world_to_sample, origin = sample_placement(lo, hi, ds.grid.extent_m, rng, rotate=True)  # as training places
        T, target = np.linalg.inv(world_to_sample), ds.pyramid.with_origin(origin).finest
        for which in order:
            use_native = None if which == 0 else False
            got, dt = _timed(R.resample_gt, grid, tsdf, labels, target, T, use_native)
            ab["resample"]["now" if which == 0 else "before"].append(dt)
            if which == 0:
                now_rs = got
            else:
                before_rs = got
        same["resample"] &= torch.equal(now_rs[0], before_rs[0]) and torch.equal(now_rs[1], before_rs[1])
    ab_ms = {k: {side: 1e3 * statistics.median(v) for side, v in d.items()} for k, d in ab.items()}

    # the ray cue's march on the samples' own volumes
    march = []
    for s in samples[: min(n, 20)]:
        acc = model.accumulator
        feats, Kf = model.extract_features(s["images"], s["intrinsics"])
        acc.reset(s["grid"])
        acc.add(feats, Kf, s["cam_to_world"])
        vol, _ = acc.result()
        c = feats.shape[1]
        cost, count = vol[c:2 * c].sum(0), acc._count[0]
        K, P = torch.cat(acc._ray_K), torch.cat(acc._ray_P)
        _, dt = _timed(ray_argmin_depth, cost, count, acc.grid, K, P, acc._ray_hw, min_views=acc.ray_min_views)
        march.append(dt)
    march_ms = 1e3 * statistics.median(march)

    report = {"machine": machine_info(), "samples": n, "threads": int(args["threads"]), "stages_ms": stage_ms,
              "speedups_ms": ab_ms, "same_bytes": same, "ray_march_ms": march_ms}
    out = ROOT / args["out"]
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "data_sample.json", report)
    md = [f"One cold sample of `experiment=synthetic_cpu` (a room read for the first time), median over {n} samples, "
          f"{args['threads']} threads:", "", "| stage | ms |", "|---|---|"]
    md += [f"| {k} | {v:.1f} |" for k, v in stage_ms.items()]
    md += ["", "Each speed-up against the path it replaced (alternating sample by sample, same inputs):", "",
           "| part | before ms | now ms | ratio | same bytes |", "|---|---|---|---|---|"]
    for k, d in ab_ms.items():
        md.append(f"| {k} | {d['before']:.2f} | {d['now']:.2f} | {d['before'] / d['now']:.2f}x | "
                  f"{'yes' if same[k] else 'NO'} |")
    md += ["", f"The ray cue's march (`ray_argmin_depth`, {len(march)} samples): {march_ms:.1f} ms per sample."]
    write_text_atomic(out / "data_sample.md", "\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    main()
