"""Synthetic scenes on disk in ScanNet's export layout: :func:`generate_scene`, :func:`generate_scenes`."""

from __future__ import annotations

import io
import json
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from atlas.runtime.io import PathLike, write_bytes_atomic, write_ply
from atlas.data.synthetic.layout import build_scene
from atlas.data.synthetic.render import Renderer, camera_intrinsics
from atlas.data.synthetic.textures import surface_albedo

GENERATOR_VERSION = 1
DEFAULT_GT_VOXEL_SIZES_M: Tuple[float, ...] = (0.08, 0.16, 0.32)

#: options of :func:`generate_scene` with their defaults (also the CLI keys)
DEFAULT_OPTIONS: Dict[str, Any] = {
    "width": 320,
    "height": 240,
    "num_frames": None,  # None: drawn per scene in [min_frames, max_frames]
    "min_frames": 80,
    "max_frames": 150,
    "max_edge_m": 0.10,
    "l_shape_prob": 0.4,
    "jpeg_quality": 90,
    "occluders": 0,  # extra free-standing dividers / tall furniture per room (occlusion-heavy scenes)
}


def format_matrix(M: np.ndarray) -> str:
    """A 4x4 (or 3x3) matrix as ScanNet writes it: one row per line, space separated."""
    return "".join(" ".join(f"{float(v):.6f}" for v in row) + "\n" for row in np.asarray(M))


def _parse_matrix(text: str) -> np.ndarray:
    return np.array([[float(v) for v in line.split()] for line in text.strip().splitlines()], np.float64)


def _png_bytes(array: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(array).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def _jpeg_bytes(array: np.ndarray, quality: int) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(array).save(buf, format="JPEG", quality=int(quality))
    return buf.getvalue()


def scene_name(index: int) -> str:
    return f"synth_{int(index):04d}"


def scene_seed_for(seed: int, index: int) -> int:
    """The seed of scene ``index`` of a dataset with base ``seed``: depends only on (seed, index)."""
    return int(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, int(index)]).generate_state(1, np.uint64)[0] >> 1)


def _generator_record(scene_seed: int, options: Dict[str, Any]) -> Dict[str, Any]:
    opts = {k: options[k] for k in sorted(DEFAULT_OPTIONS)}
    if not opts.get("occluders"):
        opts.pop("occluders", None)  # datasets made before the option existed keep their record
    return json.loads(json.dumps({"name": "atlas.data.synthetic", "version": GENERATOR_VERSION, "scene_seed": int(scene_seed), "options": opts}))


def _read_index(scene_dir: Path) -> Optional[Dict[str, Any]]:
    try:
        return json.loads((scene_dir / "scene.json").read_text())
    except (OSError, ValueError):
        return None


def _remove_stale_outputs(scene_dir: Path, num_frames: int) -> None:
    """Before regenerating: delete frames with an index >= num_frames and the GT volumes of an earlier generation."""
    for sub, ext in (("color", ".jpg"), ("depth", ".png"), ("label-filt", ".png"), ("pose", ".txt")):
        folder = scene_dir / sub
        if not folder.is_dir():
            continue
        for p in folder.iterdir():
            if p.suffix == ext and p.stem.isdigit() and int(p.stem) >= num_frames:
                p.unlink()
    gt = scene_dir / "gt"
    if gt.is_dir():
        for p in gt.glob("tsdf_*.npz"):
            p.unlink()


def generate_scene(
    out_dir: PathLike,
    scene_seed: int,
    name: Optional[str] = None,
    gt_voxel_sizes_m: Optional[Sequence[float]] = DEFAULT_GT_VOXEL_SIZES_M,
    overwrite: bool = False,
    **options: Any,
) -> Path:
    """Render one synthetic scene into ``out_dir / name`` (default name ``synth_<scene_seed>``).

    Args:
        out_dir: dataset folder; the scene goes into a sub-folder.
        scene_seed: the only source of randomness of the scene.
        name: scene folder name.
        gt_voxel_sizes_m: voxel sizes (metres) of the ground truth TSDF to prepare
            (:func:`atlas.data.prepare.prepare_scene_gt`), or None / [] for none.
        overwrite: regenerate even when a complete scene with the same parameters exists.
        **options: see :data:`DEFAULT_OPTIONS` (width, height, num_frames, min_frames,
            max_frames, max_edge_m, l_shape_prob, jpeg_quality).

    Returns:
        The scene folder. A complete scene (``scene.json`` present, written last,
        with the same generator parameters and the requested GT sizes) is skipped.
    """
    unknown = set(options) - set(DEFAULT_OPTIONS)
    if unknown:
        raise TypeError(f"unknown synthetic scene options: {sorted(unknown)}")
    opts = {**DEFAULT_OPTIONS, **options}
    name = name or f"synth_{int(scene_seed)}"
    scene_dir = Path(out_dir) / name
    record = _generator_record(scene_seed, opts)
    gt_sizes = [float(v) for v in (gt_voxel_sizes_m or [])]

    index = None if overwrite else _read_index(scene_dir)
    if index is not None and index.get("generator") == record:
        have = [float(v) for v in index.get("gt_voxel_sizes_m", [])]
        if all(any(abs(h - v) < 1e-9 for h in have) for v in gt_sizes):
            return scene_dir
        _prepare(scene_dir, gt_sizes, record)
        return scene_dir

    # (re)generate: first make sure the scene no longer looks complete
    (scene_dir / "scene.json").unlink(missing_ok=True)
    width, height = int(opts["width"]), int(opts["height"])
    model = build_scene(
        scene_seed,
        num_frames=opts["num_frames"],
        min_frames=int(opts["min_frames"]),
        max_frames=int(opts["max_frames"]),
        max_edge_m=float(opts["max_edge_m"]),
        l_shape_prob=float(opts["l_shape_prob"]),
        occluders=int(opts["occluders"]),
    )
    _remove_stale_outputs(scene_dir, len(model.poses))
    K = camera_intrinsics(width, height)
    K4 = np.eye(4)
    K4[:3, :3] = K
    k_text = format_matrix(K4)
    K = _parse_matrix(k_text)[:3, :3]  # render with exactly what the files say
    for sub in ("color", "depth", "label-filt", "pose", "intrinsic"):
        (scene_dir / sub).mkdir(parents=True, exist_ok=True)
    write_bytes_atomic(scene_dir / "intrinsic" / "intrinsic_color.txt", k_text.encode())
    write_bytes_atomic(scene_dir / "intrinsic" / "intrinsic_depth.txt", k_text.encode())
    eye = format_matrix(np.eye(4)).encode()
    write_bytes_atomic(scene_dir / "intrinsic" / "extrinsic_color.txt", eye)
    write_bytes_atomic(scene_dir / "intrinsic" / "extrinsic_depth.txt", eye)

    mesh = model.mesh
    renderer = Renderer(model, K, height, width)
    quality = int(opts["jpeg_quality"])

    def write_frame(i: int, frame: Dict[str, np.ndarray], pose_text: str) -> None:
        depth_mm = np.clip(np.round(frame["depth"].astype(np.float64) * 1000.0), 0, 65535).astype(np.uint16)
        write_bytes_atomic(scene_dir / "color" / f"{i}.jpg", _jpeg_bytes(frame["color"], quality))
        write_bytes_atomic(scene_dir / "depth" / f"{i}.png", _png_bytes(depth_mm))
        write_bytes_atomic(scene_dir / "label-filt" / f"{i}.png", _png_bytes(frame["label"]))
        write_bytes_atomic(scene_dir / "pose" / f"{i}.txt", pose_text.encode())

    with ThreadPoolExecutor(max_workers=2) as pool:
        futures = []
        for i, pose in enumerate(model.poses):
            pose_text = format_matrix(pose)
            pose = _parse_matrix(pose_text)
            frame = renderer.render(pose)
            futures.append(pool.submit(write_frame, i, frame, pose_text))
            if len(futures) > 8:
                futures.pop(0).result()
        # GT mesh: colours = albedo under a uniform light
        albedo = surface_albedo(mesh["vertices"], mesh["vertex_axis"].astype(np.int64), mesh["vertex_material"], model.materials)
        colors = np.clip(albedo * 255.0 + 0.5, 0, 255).astype(np.uint8)
        mesh_future = pool.submit(
            write_ply,
            scene_dir / f"{name}_vh_clean_2.labels.ply",
            mesh["vertices"],
            mesh["faces"],
            colors,
            {"label": mesh["vertex_label"].astype(np.uint16)},
        )
        for f in futures:
            f.result()
        mesh_future.result()
    # exactly what the PLY holds (float32 positions), so re-preparing from the file gives the same labels
    gt_mesh = {"vertices": mesh["vertices"].astype(np.float32).astype(np.float64), "faces": mesh["faces"], "label": mesh["vertex_label"]}
    _prepare(scene_dir, gt_sizes, record, gt_mesh)
    return scene_dir


def _prepare(scene_dir: Path, gt_sizes: List[float], record: Dict[str, Any], gt_mesh: Optional[Dict[str, np.ndarray]] = None) -> None:
    """Prepare the GT volumes (if asked) and write ``scene.json`` last."""
    from atlas.data.prepare import prepare_scene_gt, write_scene_index

    if gt_sizes:
        prepare_scene_gt(scene_dir, gt_sizes, extra_index={"generator": record}, gt_mesh=gt_mesh)
    else:
        write_scene_index(scene_dir, extra={"generator": record})


def generate_scenes(
    out_dir: PathLike,
    num_scenes: int,
    seed: int = 0,
    first_index: int = 0,
    gt_voxel_sizes_m: Optional[Sequence[float]] = DEFAULT_GT_VOXEL_SIZES_M,
    overwrite: bool = False,
    verbose: bool = False,
    **options: Any,
) -> List[Path]:
    """Generate scenes ``synth_XXXX`` for indices ``first_index .. first_index + num_scenes - 1``.

    Scene ``i`` depends only on ``(seed, i)`` (:func:`scene_seed_for`), so a
    re-run with the same seed gives byte-identical files, and complete scenes
    are skipped. Returns the scene folders.
    """
    out = Path(out_dir)
    paths = []
    for i in range(int(first_index), int(first_index) + int(num_scenes)):
        t0 = time.perf_counter()
        p = generate_scene(out, scene_seed_for(seed, i), name=scene_name(i), gt_voxel_sizes_m=gt_voxel_sizes_m, overwrite=overwrite, **options)
        if verbose:
            print(f"{p}  ({time.perf_counter() - t0:.2f} s)", flush=True)
        paths.append(p)
    return paths
