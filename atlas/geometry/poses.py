"""Pose geometry of a capture: conventions, gravity, planes in depth, multi-view depth consistency, scale.

The estimates the scene checker (:mod:`atlas.data.check`) makes from a scene's poses and depth maps, as
functions of arrays: camera-to-world poses ``(T, 4, 4)`` (OpenCV axes unless said), depth maps in metres
with 0 = invalid, pinhole ``K (3, 3)``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from atlas.geometry.projection import GL_TO_CV

__all__ = ["rotation_between", "nearest_rotation", "convention_poses", "apply_pose_fixes", "estimate_up",
           "depth_samples", "depth_points_normals", "detect_planes", "up_from_planes", "consistency_scores",
           "refine_scale"]


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation (3, 3) taking unit vector ``a`` to unit vector ``b``."""
    a = np.asarray(a, np.float64) / np.linalg.norm(a)
    b = np.asarray(b, np.float64) / np.linalg.norm(b)
    v = np.cross(a, b)
    c = float(a @ b)
    if c < -1 + 1e-12:  # opposite: half a turn about any axis perpendicular to a
        axis = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
        axis /= np.linalg.norm(axis)
        return 2 * np.outer(axis, axis) - np.eye(3)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1 + c)


def nearest_rotation(M: np.ndarray) -> np.ndarray:
    """The rotation (3, 3) nearest to ``M`` in the Frobenius norm (polar decomposition, det +1)."""
    U, _, Vt = np.linalg.svd(M)
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    return R


def convention_poses(poses: np.ndarray, invert: bool, opengl: bool) -> np.ndarray:
    """Camera-to-world OpenCV poses (T, 4, 4) from poses stored inverted and / or with OpenGL camera axes."""
    out = np.linalg.inv(poses) if invert else poses.copy()
    return out @ GL_TO_CV if opengl else out


def apply_pose_fixes(poses: np.ndarray, fixes: list[str], estimates: dict[str, Any], scale: float | None = None) -> np.ndarray:
    """Apply fixes in the order convention -> rotation -> gravity -> scale to poses (T, 4, 4)."""
    P = convention_poses(poses, "invert" in fixes, "opengl" in fixes)
    if "rotation" in fixes:
        for k in range(len(P)):
            P[k, :3, :3] = nearest_rotation(P[k, :3, :3])
    if "gravity" in fixes and estimates.get("up") is not None:
        G = np.eye(4)
        G[:3, :3] = rotation_between(np.asarray(estimates["up"]), [0.0, 0.0, 1.0])
        P = G @ P
    s = scale if scale is not None else (estimates.get("scale") if "scale" in fixes else None)
    if s is not None:
        P[:, :3, 3] *= float(s)
    return P


def estimate_up(poses: np.ndarray) -> tuple[np.ndarray | None, float, bool]:
    """World up (3,) from camera-to-world OpenCV poses, how upright the cameras are (mean cosine), and
    whether up was determined independently of the cameras' pitch.

    Up is the axis most perpendicular to every camera's x axis, signed like the
    mean camera up (-y) vector; when that axis is not determined (the cameras
    never turn), the mean up vector itself, which includes their pitch
    (third value False). None when there is no pose.
    """
    if len(poses) == 0:
        return None, 0.0, False
    x = poses[:, :3, 0]
    u = -poses[:, :3, 1]
    mean_up = u.mean(0)
    lam, vec = np.linalg.eigh(x.T @ x / len(x))
    determined = bool(lam[1] - lam[0] > 0.05)
    if determined:
        g = vec[:, 0]
        if g @ mean_up < 0:
            g = -g
    else:
        n = np.linalg.norm(mean_up)
        if n < 1e-6:
            return None, 0.0, False
        g = mean_up / n
    upright = float(np.mean(u @ g))
    return g, upright, determined


def depth_samples(depth: np.ndarray, K: np.ndarray, count: int = 400) -> np.ndarray:
    """Camera points (N, 3) of about ``count`` valid depth pixels on a regular grid."""
    H, W = depth.shape
    step = max(1, int(np.sqrt(H * W / count)))
    v, u = np.mgrid[step // 2:H:step, step // 2:W:step]
    d = depth[v, u].astype(np.float64)
    ok = np.isfinite(d) & (d > 0.05) & (d < 10.0)
    u, v, d = u[ok].astype(np.float64), v[ok].astype(np.float64), d[ok]
    rays = np.stack([u, v, np.ones_like(u)], 1) @ np.linalg.inv(K).T
    return rays * d[:, None]


def depth_points_normals(depth: np.ndarray, K: np.ndarray, count: int = 1500,
                          max_depth_m: float = 4.0) -> tuple[np.ndarray, np.ndarray]:
    """Camera points (N, 3) of about ``count`` valid depth pixels on a regular grid, and a rough normal (N, 3)
    at each from the pixels ``step`` to the left / right / above / below (NaN where one is missing or far off)."""
    H, W = depth.shape
    step = max(1, int(np.sqrt(H * W / count)))
    d = np.where(np.isfinite(depth) & (depth > 0.05) & (depth <= max_depth_m), depth, 0).astype(np.float64)
    Kinv = np.linalg.inv(K)

    def cam(u, v):
        z = d[v, u]
        return (np.stack([u, v, np.ones_like(u)], -1).astype(np.float64) @ Kinv.T) * z[..., None], z

    v, u = np.mgrid[step // 2:H:step, step // 2:W:step]
    p, z = cam(u, v)
    ok = z > 0
    s = max(1, step // 2)
    pts = [cam(np.clip(u + du, 0, W - 1), np.clip(v + dv, 0, H - 1)) for du, dv in ((s, 0), (-s, 0), (0, s), (0, -s))]
    good = ok.copy()
    for _q, zq in pts:
        good &= (zq > 0) & (np.abs(zq - z) < 0.1 * z + 0.05)  # no depth edge between the neighbours
    n = np.cross(pts[0][0] - pts[1][0], pts[2][0] - pts[3][0])
    ln = np.linalg.norm(n, axis=-1)
    good &= ln > 1e-12
    n = np.where(good[..., None], n / np.maximum(ln, 1e-12)[..., None], np.nan)
    return p[ok], n[ok]


def detect_planes(points: np.ndarray, normals: np.ndarray, thr_m: float = 0.03, max_planes: int = 8,
                  min_fraction: float = 0.03, hypotheses: int = 256, seed: int = 0) -> list[tuple[np.ndarray, int]]:
    """Dominant planes of a point cloud (N, 3), metres: ``[(unit normal, inlier count)]``, largest first.

    Sequential RANSAC with one-point hypotheses: the plane through a random
    point with its rough local ``normal`` (N, 3; NaN rows are never drawn)
    holding most points within ``thr_m`` is refitted by least squares to its
    inliers (three rounds), kept, and its points removed, until a plane holds
    fewer than ``min_fraction`` of all points or ``max_planes`` are found.
    Deterministic in ``seed``.
    """
    rng = np.random.default_rng(seed)
    X = np.asarray(points, np.float64)
    Nr = np.asarray(normals, np.float64)
    need = max(30, int(min_fraction * len(X)))
    out: list[tuple[np.ndarray, int]] = []
    for _ in range(max_planes):
        cand = np.nonzero(np.isfinite(Nr).all(1))[0]
        if len(X) < need or len(cand) == 0:
            break
        pick = cand[rng.integers(0, len(cand), min(hypotheses, len(cand)))]
        nrm, off = Nr[pick], np.einsum("ij,ij->i", Nr[pick], X[pick])
        counts = np.zeros(len(pick), np.int64)
        for c0 in range(0, len(pick), 32):  # bounded memory: 32 planes x N points at a time
            counts[c0:c0 + 32] = (np.abs(X @ nrm[c0:c0 + 32].T - off[c0:c0 + 32]) < thr_m).sum(0)
        k = int(np.argmax(counts))
        n, d = nrm[k], off[k]
        for _ in range(3):
            inl = np.abs(X @ n - d) < thr_m
            if inl.sum() < 3:
                break
            P = X[inl]
            c = P.mean(0)
            _, vec = np.linalg.eigh((P - c).T @ (P - c))
            n, d = vec[:, 0], float(vec[:, 0] @ c)
        inl = np.abs(X @ n - d) < thr_m
        if inl.sum() < need:
            break
        out.append((n, int(inl.sum())))
        X, Nr = X[~inl], Nr[~inl]
    return out


def up_from_planes(planes: list[tuple[np.ndarray, int]], prior: np.ndarray,
                   angles_deg: tuple[float, ...] = (25.0, 10.0, 5.0)) -> tuple[np.ndarray | None, dict[str, Any]]:
    """World up from plane normals: horizontal planes (floor, tables, ceiling) have up as their normal, vertical
    ones (walls) a normal perpendicular to it; ``prior`` (3,) (the cameras' estimate) tells which is which and the sign.

    For each tolerance of ``angles_deg`` (narrowing) the planes within it of
    horizontal / vertical about the current estimate are kept and up becomes
    the unit u maximising ``sum_h w (n.u)^2 - sum_v w (n.u)^2`` (w = share of
    inliers): the top eigenvector. None when the kept planes do not determine
    up (no horizontal plane and no two walls at an angle).
    """
    g = np.asarray(prior, np.float64) / np.linalg.norm(prior)
    info: dict[str, Any] = {"horizontal": 0, "vertical": 0}
    if not planes:
        return None, info
    N = np.stack([n for n, _ in planes])
    w = np.array([c for _, c in planes], np.float64)
    w = w / w.sum()
    for tol in angles_deg:
        cos = np.abs(N @ g)
        hor = cos > np.cos(np.radians(tol))
        ver = cos < np.sin(np.radians(tol))
        if not hor.any():  # walls only: they must face at least two directions
            if ver.sum() < 2:
                return None, info
            lam = np.linalg.eigvalsh((N[ver] * w[ver, None]).T @ N[ver] / w[ver].sum())
            if lam[1] < 0.05:
                return None, info
        A = (N[hor] * w[hor, None]).T @ N[hor] - (N[ver] * w[ver, None]).T @ N[ver]
        lam, vec = np.linalg.eigh(A)
        if lam[2] - lam[1] < 1e-3:
            return None, info
        u = vec[:, 2]
        g = u if u @ g > 0 else -u
        info = {"horizontal": int(hor.sum()), "vertical": int(ver.sum())}
    return g, info


def consistency_scores(poses: np.ndarray, depths: dict[int, np.ndarray], K: np.ndarray, groups: list[list[int]],
                       scales: np.ndarray, rel_tol: float = 0.05, abs_tol_m: float = 0.02) -> np.ndarray:
    """Fraction (S,) of depth samples that agree with the depth of the other frames of their group, per scale.

    ``poses`` (T, 4, 4) camera-to-world OpenCV (translations multiplied by each
    of ``scales``); ``depths`` metres per frame index in ``groups``. A sample
    agrees when it projects inside frame j with a depth within
    ``rel_tol * d + abs_tol_m`` of the depth d measured there.
    """
    scales = np.asarray(scales, np.float64)
    hits = np.zeros(len(scales))
    total = 0
    samples = {i: depth_samples(depths[i], K) for g in groups for i in g}
    for g in groups:
        for i in g:
            p = samples[i]
            if len(p) == 0:
                continue
            for j in g:
                if j == i:
                    continue
                Rj, Ri = poses[j, :3, :3], poses[i, :3, :3]
                A = p @ (Rj.T @ Ri).T                                  # (N, 3)
                b = Rj.T @ (poses[i, :3, 3] - poses[j, :3, 3])        # (3,)
                X = A[None] + scales[:, None, None] * b[None, None]  # (S, N, 3)
                z = X[..., 2]
                with np.errstate(divide="ignore", invalid="ignore"):
                    uu = np.round(K[0, 0] * X[..., 0] / z + K[0, 2])
                    vv = np.round(K[1, 1] * X[..., 1] / z + K[1, 2])
                dj = depths[j]
                H, W = dj.shape
                inside = (z > 0.05) & (uu >= 0) & (uu < W) & (vv >= 0) & (vv < H)
                ui = np.where(inside, uu, 0).astype(np.int64)
                vi = np.where(inside, vv, 0).astype(np.int64)
                dm = dj[vi, ui]
                good = inside & (dm > 0) & (np.abs(z - dm) < rel_tol * dm + abs_tol_m)
                hits += good.sum(1)
                total += len(p)
    return hits / max(total, 1)


def refine_scale(C: np.ndarray, dmap: dict[int, np.ndarray], K: np.ndarray, groups: list[list[int]], s0: float) -> float:
    """The scale at the centre of the plateau of tight-tolerance consistency around ``s0``.

    The loose score of the coarse search is flat over a range of scales when
    the cameras of a group move little compared with the depth; a 1 % + 5 mm
    tolerance narrows it, and the geometric centre of the scales scoring at
    least 97 % of the best is taken.
    """
    fine = s0 * 10.0 ** np.linspace(-0.4, 0.4, 81)
    sf = consistency_scores(C, dmap, K, groups, fine, rel_tol=0.01, abs_tol_m=0.005)
    if sf.max() <= 0:
        return s0
    top = np.nonzero(sf >= 0.97 * sf.max())[0]
    return float(np.sqrt(fine[top[0]] * fine[top[-1]]))
