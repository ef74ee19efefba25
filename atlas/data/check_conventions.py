"""The checker's convention tests: which pose convention, which translation scale and which up the scene supports.

Each test adds its findings and estimates to a :class:`~atlas.data.check_report.CheckReport`
(see :mod:`atlas.data.check` for the findings; the geometry is in :mod:`atlas.geometry.poses`).

Multi-view depth consistency: depth pixels of a few frames (groups of nearby
frames spread over the sequence) are back-projected with each candidate
convention (as given, inverted, OpenGL, both) and translation scale (81
log-spaced factors 1e-4..1e4, refined), projected into the other frames of
their group, and counted consistent when they land in the image with a depth
within 5 % + 2 cm of the depth measured there. The best candidate wins when
it explains clearly more points than the poses as given.

Without depth, the camera axes alone hint at inverted poses, the camera
extent at gross scale errors, and up comes from the cameras only.
"""

from __future__ import annotations

import numpy as np

from atlas.geometry.poses import (consistency_scores, convention_poses, depth_points_normals, detect_planes,
                                  estimate_up, refine_scale, up_from_planes)
from atlas.data.check_report import CheckReport, Finding
from atlas.data.scene import SceneFolder

#: named units a scale estimate snaps to when within 5 %
_UNITS = {1.0: "metres", 0.001: "millimetres", 0.01: "centimetres", 0.1: "decimetres", 0.0254: "inches",
          0.3048: "feet", 1000.0: "kilometres"}
_SCALES = 10.0 ** np.linspace(-4, 4, 81)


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


def load_probe_depths(scene: SceneFolder, vids: list[int], rep: CheckReport) -> dict[int, np.ndarray] | None:
    """The depth frames the consistency test compares (groups of nearby frames spread over the sequence), by frame
    id; None when fewer than two frames have depth. Frames without depth are a ``depth`` warning."""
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


def convention_from_depth(P: np.ndarray, vids: list[int], depths: dict[int, np.ndarray], scene: SceneFolder,
                          rep: CheckReport) -> tuple[bool, bool, float | None]:
    """``(inverted, opengl, scale)`` that the depth frames of :func:`load_probe_depths` support best (see the
    module docstring); scale None when no convention explains the depth."""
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


def convention_without_depth(P: np.ndarray, rep: CheckReport) -> None:
    """Without depth: an ``inverted`` warning when the camera x axes are level only once the poses are inverted."""
    if len(P) < 3:
        return
    lam_given = np.linalg.eigvalsh(P[:, :3, 0].T @ P[:, :3, 0] / len(P))[0]
    lam_inv = np.linalg.eigvalsh(P[:, 0, :3].T @ P[:, 0, :3] / len(P))[0]
    rep.estimates["roll_spread"] = {"given": float(lam_given), "inverted": float(lam_inv)}
    if lam_given > 0.05 and lam_inv < 0.3 * lam_given:
        rep.findings.append(Finding("inverted", "warning", "the camera x axes are far from level as given but level when the "
                                    "poses are inverted: the poses may be world-to-camera (no depth to confirm)", "invert"))


def scale_without_depth(C: np.ndarray, rep: CheckReport) -> None:
    """Without depth: cameras spanning kilometres (error) or millimetres (warning) are a ``scale`` finding."""
    centres = C[:, :3, 3]
    extent = float((centres.max(0) - centres.min(0)).max())
    rep.estimates["camera_extent"] = extent
    if extent > 1000.0:
        rep.findings.append(Finding("scale", "error", f"the cameras span {extent / 1000:.1f} km: the poses are not metric "
                                    "(no depth to estimate the factor; pass scale=F to multiply translations by F)", "scale"))
    elif len(C) > 10 and extent < 0.01:
        rep.findings.append(Finding("scale", "warning", f"the cameras span only {extent * 1000:.1f} mm: a rotation-only "
                                    "capture (no depth for the geometry), or poses not in metres (pass scale=F)", "scale"))


def check_gravity(C: np.ndarray, rep: CheckReport, err_deg: float, warn_deg: float,
                  depth: tuple[list[int], SceneFolder, dict[int, np.ndarray]] | None = None) -> None:
    """World up from the cameras, or from the depth planes when ``depth`` (vids, scene, depth frames) is given; a
    ``gravity`` finding when it is tilted from +Z by more than ``warn_deg`` / ``err_deg``."""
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
