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
  (:func:`gravity_planes`, :func:`up_from_planes`): floors / tables / ceilings
  have up as normal, walls a normal perpendicular to it; the camera estimate
  tells them apart and gives the sign. ``fix=gravity`` rotates the world
  (smallest rotation) so up becomes +Z.
* ``intrinsics``: a principal point outside the image (intrinsics of another
  image size) -- not fixable here. ``depth``: depth frames missing (warning).
* ``depth_size``: depth frames of different sizes, or depth intrinsics whose
  principal point lies outside the depth frames (error; the depth tests are then skipped).
* ``grid``: the observed region does not fit the reconstruction grid
  (``max_extent_m``), so it will be clipped.

Multi-view depth consistency: depth pixels of a few frames (groups of nearby
frames spread over the sequence) are back-projected with each candidate
convention (as given, inverted, OpenGL, both) and translation scale (81
log-spaced factors 1e-4..1e4, refined), projected into the other frames of
their group, and counted consistent when they land in the image with a depth
within 5 % + 2 cm of the depth measured there. The best candidate wins when
it explains clearly more points than the poses as given.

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
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from atlas.runtime.cli import tool_args, print_error
from atlas.geometry.fitting import frustum_bounds
from atlas.geometry.poses import (apply_pose_fixes, consistency_scores, convention_poses, depth_points_normals,  # noqa: F401
                                  depth_samples, detect_planes, estimate_up, nearest_rotation, refine_scale,
                                  rotation_between, up_from_planes)
from atlas.runtime.io import DataError, PathLike, write_json_atomic, write_text_atomic
from atlas.data.scene import SceneFolder, read_matrix_file, wrong_folder_hint

FIXES = ("invert", "opengl", "rotation", "gravity", "scale")
#: named units a scale estimate snaps to when within 5 %
_UNITS = {1.0: "metres", 0.001: "millimetres", 0.01: "centimetres", 0.1: "decimetres", 0.0254: "inches",
          0.3048: "feet", 1000.0: "kilometres"}
_SCALES = 10.0 ** np.linspace(-4, 4, 81)


@dataclass
class Finding:
    """One problem: ``code``, ``severity`` ("error" | "warning"), a readable ``message``, and the ``fix`` name (or None)."""

    code: str
    severity: str
    message: str
    fix: str | None = None


@dataclass
class CheckReport:
    """The checker's result for one scene; ``estimates`` holds the numbers behind the findings."""

    scene: str
    num_poses: int = 0
    num_valid: int = 0
    findings: list[Finding] = field(default_factory=list)
    estimates: dict[str, Any] = field(default_factory=dict)
    applied: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    @property
    def errors(self) -> list[Finding]:
        return [f for f in self.findings if f.severity == "error"]

    @property
    def ok(self) -> bool:
        """No error (warnings allowed)."""
        return not self.errors

    def codes(self) -> list[str]:
        return [f.code for f in self.findings]

    def fixable(self) -> list[str]:
        """The ``fix=`` names of the findings that have one (in the order fixes are applied)."""
        names = {f.fix for f in self.findings if f.fix}
        return [n for n in FIXES if n in names]

    def text(self) -> str:
        """The report as readable lines."""
        lines = [f"pose check of {self.scene}: {self.num_valid} of {self.num_poses} poses valid"]
        if self.applied:
            lines.append(f"  applied fixes: {', '.join(self.applied)}")
        lines += [f"  note: {n}" for n in self.notes]
        if not self.findings:
            lines.append("  ok: metric, Z-up, camera-to-world, OpenCV camera axes as far as can be told")
        for f in self.findings:
            how = f" [fixable: fix={f.fix}]" if f.fix else ""
            lines.append(f"  {f.severity}: {f.code}: {f.message}{how}")
        if self.fixable() and any(f.fix for f in self.errors):
            lines.append(f"  to repair: python -m atlas.data.check scene={self.scene} fix={','.join(self.fixable())}")
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        return {"scene": self.scene, "num_poses": self.num_poses, "num_valid": self.num_valid, "ok": self.ok,
                "applied": self.applied, "notes": self.notes, "findings": [asdict(f) for f in self.findings], "estimates": self.estimates}


# ---------------------------------------------------------------------------
# estimates
# ---------------------------------------------------------------------------
def _probe_frames(n: int, groups: int = 4, per_group: int = 3) -> list[list[int]]:
    gap = max(1, n // 60)
    span = gap * (per_group - 1)
    if n <= span:
        return [list(range(n))] if n > 1 else []
    starts = np.unique(np.linspace(0, n - 1 - span, groups).round().astype(int))
    return [[int(s + gap * k) for k in range(per_group)] for s in starts]


def gravity_planes(C: np.ndarray, vids: list[int], scene: SceneFolder, depths: dict[int, np.ndarray],
                   frames: int = 24, per_frame: int = 1500) -> list[tuple[np.ndarray, int]]:
    """Planes seen by the depth of up to ``frames`` frames spread over the sequence: ``[(normal in world
    orientation (3,), inlier count)]``, from :func:`detect_planes` on each frame's points (the camera rotations of
    ``C`` only, so neither the translations' scale nor their drift matter). ``depths``: frames already read."""
    K = scene.intrinsics_depth
    pick = np.unique(np.linspace(0, len(vids) - 1, min(frames, len(vids))).round().astype(int))
    out: list[tuple[np.ndarray, int]] = []
    for n in pick:
        i = vids[int(n)]
        if i in depths:
            d = depths[i]
        elif scene.depth_path(i).is_file():
            d = scene.read_depth(i)
        else:
            continue
        p, q = depth_points_normals(d, K, per_frame)
        R = C[n, :3, :3]
        out += [(R @ nrm, c) for nrm, c in detect_planes(p, q, max_planes=5, min_fraction=0.05, seed=int(i))]
    return out


def _unit_name(s: float) -> tuple[float, str | None]:
    """Snap a metres-per-unit factor to a named unit when within 3 %."""
    for v, name in _UNITS.items():
        if abs(s / v - 1) < 0.05:
            return v, name
    return s, None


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
    depths = _load_probe_depths(scene, vids, rep) if use_depth and depth_ok else None
    invert = opengl = False
    scale = None
    if depths is not None:
        invert, opengl, scale = _convention_from_depth(P, vids, depths, scene, rep)
    else:
        _convention_without_depth(P, rep)
    C = convention_poses(P, invert, opengl)
    if scale is None:
        _scale_without_depth(C, rep)
    else:
        C = C.copy()
        C[:, :3, 3] *= scale
    _check_gravity(C, rep, gravity_error_deg, gravity_warn_deg,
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


def _load_probe_depths(scene: SceneFolder, vids: list[int], rep: CheckReport) -> dict[int, np.ndarray] | None:
    ddir = scene.path / "depth"
    if not ddir.is_dir():
        return None
    have = [i for i in vids if (ddir / f"{i}.png").is_file()]
    if len(have) < len(vids):
        miss = [i for i in vids if i not in set(have)]
        rep.findings.append(Finding("depth", "warning", f"{len(miss)} frame(s) have no depth, e.g. {ddir / f'{miss[0]}.png'}"))
    if len(have) < 2:
        return None
    groups = _probe_frames(len(have))
    out = {}
    for g in groups:
        for n in g:
            out[have[n]] = scene.read_depth(have[n])
    rep.estimates["_groups"] = [[have[n] for n in g] for g in groups]
    return out


def _convention_from_depth(P: np.ndarray, vids: list[int], depths: dict[int, np.ndarray], scene: SceneFolder,
                           rep: CheckReport) -> tuple[bool, bool, float | None]:
    K = scene.intrinsics_depth
    pos = {i: n for n, i in enumerate(vids)}
    groups = [[pos[i] for i in g] for g in rep.estimates.pop("_groups")]
    dmap = {pos[i]: d for i, d in depths.items()}
    results = {}
    for invert in (False, True):
        for opengl in (False, True):
            C = convention_poses(P, invert, opengl)
            sc = consistency_scores(C, dmap, K, groups, _SCALES)
            k = int(np.argmax(sc))
            at_one = float(consistency_scores(C, dmap, K, groups, np.array([1.0]))[0])
            results[(invert, opengl)] = (float(sc[k]), refine_scale(C, dmap, K, groups, float(_SCALES[k])), at_one)
    rep.estimates["consistency"] = {f"{'inverted' if i else 'given'}{'+opengl' if o else ''}": {"best": r[0], "scale": r[1], "at_scale_1": r[2]}
                                    for (i, o), r in results.items()}
    (inv, gl), (best, s, _) = max(results.items(), key=lambda kv: kv[1][0])
    given = results[(False, False)][0]
    if best < 0.15:
        rep.findings.append(Finding("depth", "warning", f"the depth frames agree with the poses under no convention tried "
                                    f"(best {best:.0%} of samples consistent): depth and poses may not belong together, or the "
                                    "views do not overlap; conventions and scale not checked"))
        return False, False, None
    if (inv or gl) and best > 1.5 * given + 0.05:
        if inv:
            rep.findings.append(Finding("inverted", "error", f"the poses are world-to-camera, not camera-to-world: inverted "
                                        f"they explain {best:.0%} of depth samples, as given {given:.0%}", "invert"))
        if gl:
            rep.findings.append(Finding("opengl", "error", f"the poses use OpenGL camera axes (y up, z backward): converted "
                                        f"they explain {best:.0%} of depth samples, as given {given:.0%}", "opengl"))
    else:
        inv, gl = False, False
        best, s, _ = results[(False, False)]
    snapped, unit = _unit_name(s)
    rep.estimates["scale"] = snapped
    # decided on the tight tolerance (1 % + 5 mm), which separates scales much better than the loose one
    C = convention_poses(P, inv, gl)
    tight_one, tight_best = consistency_scores(C, dmap, K, groups, np.array([1.0, snapped]), rel_tol=0.01, abs_tol_m=0.005)
    rep.estimates["scale_tight_consistency"] = {"at_scale_1": float(tight_one), "at_estimate": float(tight_best)}
    if abs(np.log10(snapped)) > np.log10(1.3) and tight_best > 1.5 * tight_one + 0.02:
        what = f"the poses look like {unit}" if unit and unit != "metres" else f"translations need a factor {snapped:.4g} to be metres"
        rep.findings.append(Finding("scale", "error", f"{what} (depth agrees within 1 % for {tight_best:.0%} of samples at "
                                    f"scale {snapped:.4g}, {tight_one:.0%} as given)", "scale"))
        return inv, gl, snapped
    rep.estimates["scale"] = 1.0
    return inv, gl, 1.0


def _convention_without_depth(P: np.ndarray, rep: CheckReport) -> None:
    if len(P) < 3:
        return
    lam_given = np.linalg.eigvalsh(P[:, :3, 0].T @ P[:, :3, 0] / len(P))[0]
    lam_inv = np.linalg.eigvalsh(P[:, 0, :3].T @ P[:, 0, :3] / len(P))[0]
    rep.estimates["roll_spread"] = {"given": float(lam_given), "inverted": float(lam_inv)}
    if lam_given > 0.05 and lam_inv < 0.3 * lam_given:
        rep.findings.append(Finding("inverted", "warning", "the camera x axes are far from level as given but level when the "
                                    "poses are inverted: the poses may be world-to-camera (no depth to confirm)", "invert"))


def _scale_without_depth(C: np.ndarray, rep: CheckReport) -> None:
    centres = C[:, :3, 3]
    extent = float((centres.max(0) - centres.min(0)).max())
    rep.estimates["camera_extent"] = extent
    if extent > 1000.0:
        rep.findings.append(Finding("scale", "error", f"the cameras span {extent / 1000:.1f} km: the poses are not metric "
                                    "(no depth to estimate the factor; pass scale=F to multiply translations by F)", "scale"))
    elif len(C) > 10 and extent < 0.01:
        rep.findings.append(Finding("scale", "warning", f"the cameras span only {extent * 1000:.1f} mm: a rotation-only "
                                    "capture (no depth for the geometry), or poses not in metres (pass scale=F)", "scale"))


def _check_gravity(C: np.ndarray, rep: CheckReport, err_deg: float, warn_deg: float,
                   depth: tuple[list[int], SceneFolder, dict[int, np.ndarray]] | None = None) -> None:
    g, upright, determined = estimate_up(C)
    if g is None:
        return
    rep.estimates["up_method"] = "cameras"
    if depth is not None and upright >= 0.2:
        vids, scene, depths = depth
        rep.estimates["up_cameras"] = g.tolist()
        g_planes, info = up_from_planes(gravity_planes(C, vids, scene, depths), g)
        rep.estimates["up_planes"] = info
        if g_planes is not None:
            g, determined = g_planes, True
            rep.estimates["up_method"] = "depth planes"
            upright = float(np.mean(-C[:, :3, 1] @ g))
    if not determined:  # the cameras never turn: their pitch is in the estimate, so only gross errors count
        warn_deg, err_deg = 180.0, max(err_deg, 60.0)
    rep.estimates["up_from_yaw"] = determined
    rep.estimates["up"] = g.tolist()
    rep.estimates["cameras_upright_cos"] = upright
    tilt = float(np.degrees(np.arccos(np.clip(g[2], -1, 1))))
    rep.estimates["up_tilt_deg"] = tilt
    if upright < 0.2:
        rep.findings.append(Finding("gravity", "warning", f"cannot tell up from the cameras (on average they are not upright: "
                                    f"cos {upright:.2f}); assuming +Z"))
        return
    axis = "xyz"[int(np.argmax(np.abs(g)))]
    sign = "+" if g[int(np.argmax(np.abs(g)))] > 0 else "-"
    if tilt > err_deg:
        rep.findings.append(Finding("gravity", "error", f"world up is {sign}{axis.upper()} ({np.round(g, 3).tolist()}, "
                                    f"{tilt:.0f} degrees from +Z), not +Z", "gravity"))
    elif tilt > warn_deg:
        rep.findings.append(Finding("gravity", "warning", f"world up is tilted {tilt:.0f} degrees from +Z "
                                    f"({np.round(g, 3).tolist()})", "gravity"))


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
