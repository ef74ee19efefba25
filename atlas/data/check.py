"""Pose-convention checker: are a scene's poses metric, Z-up, camera-to-world with OpenCV camera axes?

``python -m atlas.data.check scene=DIR [fix=gravity,scale,...] [scale=F]`` and
:func:`check_scene` (run before every reconstruction). Findings, each with a
severity (``error`` stops a reconstruction, ``warning`` does not) and the
``fix=`` name that repairs it, if any:

* ``empty`` / ``nonfinite``: no pose files; poses holding inf / NaN (skipped by every reader).
* ``nonrigid``: a rotation part that is not orthonormal with determinant +1
  (fixable with ``fix=rotation`` -- the nearest rotation, polar decomposition --
  when it is a rotation times a uniform scale or close to one).
* ``inverted`` / ``opengl``: world-to-camera poses given as camera-to-world,
  OpenGL camera axes (y up, z backward). With depth, decided by multi-view
  depth consistency (below); without depth only hinted at (warning).
* ``scale``: poses not in metres. With depth, the scale factor is estimated
  from multi-view consistency (``fix=scale``); without, cameras moving
  kilometres (error) or a few millimetres (warning) are reported and
  ``scale=F`` multiplies translations by F.
* ``gravity``: world up not +Z. The cameras give a first estimate: the axis
  most perpendicular to all camera x (right) axes, signed by the average
  camera up (-y) vector, or that average alone when the cameras never turn
  (then, without depth planes, only a tilt above 60 degrees is reported, as
  their pitch is part of the estimate). A hand-held camera's roll biases it by
  a few degrees, so with depth up comes from the scene's planes
  (:func:`atlas.data.check_conventions.gravity_planes`,
  :func:`atlas.geometry.poses.up_from_planes`): floors / tables / ceilings
  have up as normal, walls a normal perpendicular to it; the camera estimate
  tells them apart and gives the sign. ``fix=gravity`` rotates the world
  (smallest rotation) so up becomes +Z.
* ``intrinsics``: a principal point outside the image (intrinsics of another
  image size) -- not fixable here. ``depth``: depth frames missing (warning).
* ``depth_size``: depth frames of different sizes, or depth intrinsics whose
  principal point lies outside the depth frames (error; the depth tests are then skipped).
* ``grid``: the observed region does not fit the reconstruction grid
  (``max_extent_m``), so it will be clipped.

Multi-view depth consistency decides the convention and the scale when there is
depth (:mod:`atlas.data.check_conventions` says how).

Fixes rewrite ``pose/<i>.txt`` atomically; the original poses are first
copied to ``pose_original/`` (once). Ground truth fused from the old poses
(``gt/tsdf_*.npz``, the GT entries of ``scene.json``) is removed first, and
the report says how to rebuild it (``python -m atlas.data.prepare SCENE
overwrite=true``). A report is written to ``check.json``.
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from atlas.runtime.cli import tool_args, print_error
from atlas.geometry.fitting import frustum_bounds
from atlas.geometry.poses import apply_pose_fixes, convention_poses, nearest_rotation, rotation_between
from atlas.runtime.io import DataError, PathLike, write_json_atomic, write_text_atomic
from atlas.data.check_conventions import (check_gravity, convention_from_depth, convention_without_depth,
                                          load_probe_depths, scale_without_depth)
from atlas.data.check_report import FIXES, CheckReport, Finding
from atlas.data.scene import SceneFolder, read_matrix_file, wrong_folder_hint

__all__ = ["FIXES", "CheckReport", "Finding", "check_scene", "fix_scene", "main"]


# ---------------------------------------------------------------------------
# the check
# ---------------------------------------------------------------------------
def _read_poses(scene_dir: Path) -> tuple[list[int], np.ndarray]:
    pose_dir = scene_dir / "pose"
    if not pose_dir.is_dir():
        hint = wrong_folder_hint(scene_dir)
        if hint:
            raise DataError(f"{scene_dir}: {hint}")
        raise DataError(f"{pose_dir}: pose folder does not exist (expected pose/<i>.txt files)")
    ids = sorted(int(p.stem) for p in pose_dir.iterdir() if p.suffix == ".txt" and p.stem.isdigit())
    poses = np.stack([read_matrix_file(pose_dir / f"{i}.txt") for i in ids]) if ids else np.zeros((0, 4, 4))
    return ids, poses


def check_scene(scene_dir: PathLike, max_extent_m: tuple[float, float, float] = (16.0, 16.0, 4.16), fit_depth_m: float = 3.0,
                use_depth: bool = True, gravity_error_deg: float = 30.0, gravity_warn_deg: float = 10.0) -> CheckReport:
    """Check one scene folder (custom / ScanNet export layout); see the module docstring.

    Args:
        scene_dir: the scene folder.
        max_extent_m: the reconstruction grid's largest extent (x, y, z), metres.
        fit_depth_m: how far the cameras see, for the region the grid must cover.
        use_depth: use the depth frames (when present) for the convention and scale tests.
        gravity_error_deg / gravity_warn_deg: tilt of the estimated up from +Z that is an error / a warning.
    """
    scene_dir = Path(scene_dir)
    rep = CheckReport(scene=str(scene_dir))
    if not scene_dir.is_dir():
        raise DataError(f"{scene_dir}: scene folder does not exist")
    ids, raw = _read_poses(scene_dir)
    rep.num_poses = len(ids)
    if not ids:
        rep.findings.append(Finding("empty", "error", f"{scene_dir / 'pose'}: empty scene, no pose/<i>.txt files"))
        return rep
    finite = np.isfinite(raw).all(axis=(1, 2))
    rep.num_valid = int(finite.sum())
    if not finite.all():
        bad = [ids[k] for k in np.nonzero(~finite)[0]]
        sev = "error" if rep.num_valid == 0 else "warning"
        rep.findings.append(Finding("nonfinite", sev, f"{len(bad)} pose(s) hold inf/NaN and are skipped "
                                    f"(frames {bad[:8]}{' ...' if len(bad) > 8 else ''})"))
        if rep.num_valid == 0:
            return rep
    vids = [i for i, ok in zip(ids, finite) if ok]
    P = raw[finite]
    # homogeneous row and rigidity
    if not np.allclose(P[:, 3], [0, 0, 0, 1], atol=1e-6):
        k = int(np.nonzero(~np.isclose(P[:, 3], [0, 0, 0, 1], atol=1e-6).all(1))[0][0])
        rep.findings.append(Finding("nonrigid", "error", f"{scene_dir / 'pose' / f'{vids[k]}.txt'}: last row is "
                                    f"{P[k, 3].tolist()}, not [0, 0, 0, 1]"))
        return rep
    sv = np.linalg.svd(P[:, :3, :3], compute_uv=False)
    det = np.linalg.det(P[:, :3, :3])
    dev = np.abs(sv - 1).max(1)
    rep.estimates["max_rotation_deviation"] = float(dev.max())
    if (det < 0).any():
        k = int(np.argmin(det))
        rep.findings.append(Finding("nonrigid", "error", f"{scene_dir / 'pose' / f'{vids[k]}.txt'}: rotation has determinant "
                                    f"{det[k]:.3f} (a reflection: a flipped axis or handedness); not fixable automatically"))
        return rep
    if dev.max() > 1e-3:
        k = int(np.argmax(dev))
        uniform = (sv.max(1) - sv.min(1)).max() < 1e-3 * sv.max()
        fixable = uniform or dev.max() < 0.05
        rep.findings.append(Finding("nonrigid", "error", f"{(dev > 1e-3).sum()} pose(s) have a non-orthonormal rotation "
                                    f"(singular values of {vids[k]}.txt: {np.round(sv[k], 4).tolist()})",
                                    "rotation" if fixable else None))
        if not fixable:
            return rep
        P = P.copy()
        for n in range(len(P)):
            P[n, :3, :3] = nearest_rotation(P[n, :3, :3])

    scene = SceneFolder(scene_dir)
    _check_images(scene, rep)
    depth_ok = _check_depth_sizes(scene, vids, rep)
    depths = load_probe_depths(scene, vids, rep) if use_depth and depth_ok else None
    invert = opengl = False
    scale = None
    if depths is not None:
        invert, opengl, scale = convention_from_depth(P, vids, depths, scene, rep)
    else:
        convention_without_depth(P, rep)
    C = convention_poses(P, invert, opengl)
    if scale is None:
        scale_without_depth(C, rep)
    else:
        C = C.copy()
        C[:, :3, 3] *= scale
    check_gravity(C, rep, gravity_error_deg, gravity_warn_deg,
                  (vids, scene, depths) if depths is not None else None)
    _check_grid(scene, C, rep, max_extent_m, fit_depth_m)
    return rep


def _check_images(scene: SceneFolder, rep: CheckReport) -> None:
    missing = [i for i in scene.frame_ids if not scene.color_path(i).is_file()]
    if missing:
        rep.findings.append(Finding("images", "error", f"{len(missing)} frame(s) have a pose but no image, e.g. "
                                    f"{scene.color_path(missing[0])}"))
        return
    W, H = scene.color_size
    K = scene.color_intrinsics(scene.frame_ids[0])
    cx, cy = K[0, 2], K[1, 2]
    if not (0 < cx < W and 0 < cy < H):
        rep.findings.append(Finding("intrinsics", "error", f"{scene.color_path(scene.frame_ids[0])}: image is {W}x{H} but "
                                    f"the principal point of its intrinsics is ({cx:.1f}, {cy:.1f}): the intrinsics belong "
                                    "to an image of another size"))
    elif abs(cx - W / 2) > 0.25 * W or abs(cy - H / 2) > 0.25 * H:
        rep.findings.append(Finding("intrinsics", "warning", f"principal point ({cx:.1f}, {cy:.1f}) is far from the centre "
                                    f"of the {W}x{H} images"))


def _check_depth_sizes(scene: SceneFolder, vids: list[int], rep: CheckReport) -> bool:
    """All depth frames of one size, which the depth intrinsics belong to; False after an error finding."""
    sizes: dict[tuple[int, int], list[Path]] = {}
    for i in vids:
        p = scene.path / "depth" / f"{i}.png"
        if not p.is_file():
            continue
        try:
            with Image.open(p) as img:
                wh = (int(img.size[0]), int(img.size[1]))
        except (OSError, ValueError) as err:
            rep.findings.append(Finding("depth_size", "error", f"{p}: unreadable or corrupt depth image "
                                        f"({type(err).__name__}: {err})"))
            return False
        sizes.setdefault(wh, []).append(p)
    if not sizes:
        return True
    rep.estimates["depth_sizes"] = {f"{w}x{h}": len(ps) for (w, h), ps in sizes.items()}
    (W, H), _ = max(sizes.items(), key=lambda kv: len(kv[1]))  # the size most frames have
    if len(sizes) > 1:
        odd = [(wh, ps) for wh, ps in sizes.items() if wh != (W, H)]
        n_odd = sum(len(ps) for _, ps in odd)
        examples = ", ".join(f"{ps[0]} is {wh[0]}x{wh[1]}" for wh, ps in odd[:3])
        rep.findings.append(Finding("depth_size", "error", f"{n_odd} depth frame(s) differ in size from the scene's other "
                                    f"depth frames ({W}x{H}): {examples}; all depth frames must have one size"))
        return False
    try:
        K = scene.intrinsics_depth
    except DataError as err:
        rep.findings.append(Finding("depth_size", "error", str(err)))
        return False
    if not (0 < K[0, 2] < W and 0 < K[1, 2] < H):
        rep.findings.append(Finding("depth_size", "error", f"{scene.path / 'intrinsic' / 'intrinsic_depth.txt'}: the "
                                    f"depth frames are {W}x{H} but the principal point of the depth intrinsics is "
                                    f"({K[0, 2]:.1f}, {K[1, 2]:.1f}): they belong to an image of another size"))
        return False
    return True



def _check_grid(scene: SceneFolder, C: np.ndarray, rep: CheckReport, max_extent_m, fit_depth_m: float) -> None:
    W, H = scene.color_size
    K = scene.color_intrinsics(scene.frame_ids[0])
    step = max(1, len(C) // 200)
    lo, hi = frustum_bounds(np.repeat(K[None], len(C[::step]), 0), C[::step], W, H, [0.1, fit_depth_m])
    ext = hi - lo
    rep.estimates["observed_extent_m"] = ext.tolist()
    over = [f"{'xyz'[a]} {ext[a]:.1f} m > {max_extent_m[a]:.2f} m" for a in range(3) if ext[a] > max_extent_m[a]]
    if over:
        rep.findings.append(Finding("grid", "warning", f"the region the cameras see does not fit the grid ({', '.join(over)}): "
                                    "reconstruction keeps the part around the median camera"))


# ---------------------------------------------------------------------------
# fixing
# ---------------------------------------------------------------------------
def fix_scene(scene_dir: PathLike, fixes: list[str], scale: float | None = None, **check_kwargs: Any) -> CheckReport:
    """Check, apply the requested fixes that the check found needed, rewrite the poses, check again.

    ``fixes`` names from :data:`FIXES` (or ``"all"``); a fix is applied only
    when the first check reports a finding with that ``fix`` (``scale`` with an
    explicit factor is always applied). The originals are kept in
    ``pose_original/``. Returns the report of the second check, with
    ``applied`` listing what was done.
    """
    scene_dir = Path(scene_dir)
    unknown = [f for f in fixes if f not in FIXES and f != "all"]
    if unknown:
        raise ValueError(f"unknown fix(es) {unknown}; known: {', '.join(FIXES)} (or all)")
    first = check_scene(scene_dir, **check_kwargs)
    wanted = first.fixable() if "all" in fixes else [f for f in FIXES if f in fixes and f in first.fixable()]
    if scale is not None and "scale" not in wanted:
        wanted.append("scale")
    if not wanted:
        first.applied = []
        return first
    ids, raw = _read_poses(scene_dir)
    finite = np.isfinite(raw).all(axis=(1, 2))
    fixed = raw.copy()
    fixed[finite] = apply_pose_fixes(raw[finite], wanted, first.estimates, scale)
    world = np.eye(4)  # new world = world @ old world, for what lives in the world frame (a GT mesh)
    if "gravity" in wanted and first.estimates.get("up") is not None:
        world[:3, :3] = rotation_between(np.asarray(first.estimates["up"]), [0.0, 0.0, 1.0])
    s = scale if scale is not None else (first.estimates.get("scale") if "scale" in wanted else None)
    if s is not None:
        world[:3] *= float(s)
    notes = _retire_ground_truth(scene_dir)  # before the poses change: stale GT never sits beside new poses
    backup = scene_dir / "pose_original"
    if not backup.exists():
        tmp = scene_dir / ".pose_original.partial"
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.copytree(scene_dir / "pose", tmp)
        tmp.rename(backup)
    for i, ok, M in zip(ids, finite, fixed):
        if ok:
            write_text_atomic(scene_dir / "pose" / f"{i}.txt", "".join(" ".join(repr(float(v)) for v in row) + "\n" for row in M))
    second = check_scene(scene_dir, **check_kwargs)
    second.applied = wanted + ([f"scale factor {scale:g}"] if scale is not None else [])
    second.estimates["before"] = first.to_dict()
    second.estimates["world_transform"] = world.tolist()
    mesh = SceneFolder(scene_dir).gt_mesh_path
    if mesh is not None and not np.allclose(world, np.eye(4)):
        notes.append(f"{mesh} is still in the frame of the original poses (the fixed world is world_transform of "
                     "check.json times the old one); transform it before rebuilding the ground truth, or its labels "
                     "and the mesh evaluation will not line up")
    second.notes = notes
    return second


def _retire_ground_truth(scene_dir: Path) -> list[str]:
    """Remove a scene's ground truth before its poses change; returns what was done (the report's notes).

    The GT volumes (``gt/tsdf_*.npz``) and the ``gt_grid`` of ``scene.json``
    were fused from the old poses; left in place, evaluation would compare
    against a scene in another frame. They are deleted (derived data: the
    depth frames remain) rather than fused again here, which would take
    minutes on a real capture and label voxels from a GT mesh still in the
    old frame; ``scene.json`` then lists no GT sizes. Nothing is done when
    there is no ground truth.
    """
    files = sorted((scene_dir / "gt").glob("tsdf_*.npz")) if (scene_dir / "gt").is_dir() else []
    index_path = scene_dir / "scene.json"
    index = None
    if index_path.is_file():
        try:
            index = json.loads(index_path.read_text())
        except (OSError, ValueError):
            index = None
    gt_keys = ("gt_grid", "gt_source_hash")
    stale_index = isinstance(index, dict) and (any(k in index for k in gt_keys) or index.get("gt_voxel_sizes_m"))
    if not files and not stale_index:
        return []
    if stale_index:  # first the index, so that no reader takes the scene for one with ground truth
        for k in gt_keys:
            index.pop(k, None)
        index["gt_voxel_sizes_m"] = []
        write_json_atomic(index_path, index)
    for f in files:
        f.unlink()
    if not files:
        return []
    sizes = ", ".join(f.name for f in files)
    return [f"removed the ground truth ({sizes}): it was fused from the poses before the fix and would no longer "
            f"line up; rebuild it with: python -m atlas.data.prepare {scene_dir} overwrite=true"]


def main(argv: list[str] | None = None) -> int:
    """``python -m atlas.data.check scene=DIR [fix=gravity,scale,...|all] [scale=F] [use_depth=true]``"""
    args = tool_args(argv, {"scene": ..., "fix": None, "scale": None, "use_depth": True,
                           "max_extent_m": [16.0, 16.0, 4.16], "fit_depth_m": 3.0}, main.__doc__ or "")
    fixes = args["fix"]
    if isinstance(fixes, str):
        fixes = [f.strip() for f in fixes.split(",") if f.strip()]
    kw = {"max_extent_m": tuple(float(v) for v in args["max_extent_m"]), "fit_depth_m": float(args["fit_depth_m"]),
          "use_depth": bool(args["use_depth"])}
    try:
        if fixes or args["scale"] is not None:
            rep = fix_scene(args["scene"], list(fixes or []), scale=None if args["scale"] is None else float(args["scale"]), **kw)
        else:
            rep = check_scene(args["scene"], **kw)
        write_json_atomic(Path(args["scene"]) / "check.json", rep.to_dict())
    except (DataError, ValueError) as err:
        print_error(err)
        return 2
    print(rep.text())
    return 0 if rep.ok else 1


if __name__ == "__main__":
    sys.exit(main())
