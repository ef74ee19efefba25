"""Pinhole projection helpers shared by fusion, back-projection and evaluation.

Conventions (see SPEC §2):

* World frame: metric (metres), Z up.
* ``cam_to_world`` is a 4x4 rigid transform from an OpenCV camera (x right,
  y down, z forward) to the world.
* ``intrinsics`` is the 3x3 K *of the image it is used with*. Pixel ``(u, v)``
  with integer coordinates is the *centre* of column ``u`` / row ``v``, and
  ``u = fx * x / z + cx`` (plus ``skew * y / z`` if K has one). The nearest
  pixel of a continuous ``(u, v)`` is ``floor(u + 0.5), floor(v + 0.5)``
  (:func:`nearest_pixel`), so a point is inside a ``height x width`` image when
  ``-0.5 <= u < width - 0.5`` and ``-0.5 <= v < height - 0.5``.
"""

from __future__ import annotations

from typing import Iterator, List, Tuple

import numpy as np
import torch
from torch import Tensor

from atlas.geometry.grid import VoxelGrid

#: OpenGL camera (x right, y up, z backward) <-> OpenCV camera (x right, y down, z forward): flip y and z.
#: ``cam_to_world_cv = cam_to_world_gl @ GL_TO_CV`` (its own inverse)
GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])

__all__ = [
    "invert_pose",
    "project_points",
    "scale_intrinsics",
    "resize_intrinsics",
    "nearest_pixel",
    "pixel_index",
    "pixel_index_",
    "voxel_to_camera_affine",
    "frustum_voxel_bounds",
    "iter_frustum_voxels",
    "look_at",
]


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """4x4 float64 camera-to-world of an OpenCV camera (x right, y down, z forward) at ``eye`` looking at ``target``.

    ``up`` is the world direction that appears up in the image (default +Z);
    it must not be parallel to the viewing direction.
    """
    eye = np.asarray(eye, float)
    f = np.asarray(target, float) - eye
    f /= np.linalg.norm(f)
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    P = np.eye(4)
    P[:3, :3] = np.stack([r, d, f], 1)
    P[:3, 3] = eye
    return P


def invert_pose(pose: Tensor) -> Tensor:
    """Inverse of rigid 4x4 transform(s) ``(..., 4, 4)`` (e.g. cam_to_world -> world_to_cam).

    Uses ``R^T`` and ``-R^T t`` (exact for rotations, no general matrix inverse).
    """
    pose = torch.as_tensor(pose)
    R = pose[..., :3, :3]
    t = pose[..., :3, 3:]
    Rt = R.transpose(-1, -2)
    out = torch.zeros_like(pose)
    out[..., :3, :3] = Rt
    out[..., :3, 3:] = -Rt @ t
    out[..., 3, 3] = 1
    return out


def scale_intrinsics(K: Tensor, sx: float, sy: float) -> Tensor:
    """K for an image resized by ``sx`` horizontally and ``sy`` vertically.

    Rows 0 (fx, skew, cx) are multiplied by ``sx`` and row 1 (fy, cy) by
    ``sy``; row 2 is unchanged. ``K`` is ``(..., 3, 3)``. Features at stride
    ``s`` use ``scale_intrinsics(K, 1 / s, 1 / s)``.

    Note: this is the usual convention ``K' = diag(sx, sy, 1) K``; it is exact
    for continuous coordinates whose origin is the image corner-of-pixel-0
    scaled consistently, which is how the release (and atlas) treats strides.
    Image resizes use the same rule, through :func:`resize_intrinsics` (see
    there for what it means under the integer-pixel-centre convention).
    """
    K = torch.as_tensor(K)
    out = K.clone()
    out[..., 0, :] = out[..., 0, :] * sx
    out[..., 1, :] = out[..., 1, :] * sy
    return out


def resize_intrinsics(K, from_wh, to_wh) -> np.ndarray:
    """K (``(..., 3, 3)`` float64 numpy) of an image resized from ``from_wh`` to ``to_wh`` (width, height) pixels.

    The one place that rescales intrinsics for an image resize (ScanNet preparation, the
    importers, the MVS baseline; ``atlas.data.scenes.resize_image`` applies the same rule).
    The rule is the one of :func:`scale_intrinsics`, which feature maps at stride ``s`` use
    (``scale_intrinsics(K, 1/s, 1/s)``) and which the back-projection of trained models
    depends on: ``K' = diag(sx, sy, 1) K`` with ``sx = w'/w``, ``sy = h'/h``, i.e.
    ``fx' = sx fx``, ``cx' = sx cx`` (skew too), ``fy' = sy fy``, ``cy' = sy cy``.

    Pixel convention, precisely: atlas projects with integer pixel coordinates at
    pixel *centres* (``u = fx x / z + cx``, nearest pixel ``floor(u + 0.5)``). An
    edge-to-edge resize (PIL's, or the DCT-scaled JPEG decode) maps such coordinates
    by ``u' = sx (u + 0.5) - 0.5``, so the exact principal point would be
    ``sx (cx + 0.5) - 0.5``. The rule used here instead keeps ``cx' = sx cx`` -- exact
    when coordinates are measured from the corner of pixel 0 -- and so places the image
    ``(1 - sx) / 2`` pixels (of the resized image) away from the exact position:
    0.253 px for ScanNet's 1296 -> 640 (``cx = 648`` gives 320.0, the exact value would
    be 319.747), 0.375 feature pixels at stride 4. Image resizes and feature strides
    use the same rule, so they compose (``resize`` then ``stride`` equals one scaling);
    changing it would change the numerics of the back-projection of trained models.
    """
    K = np.array(K, dtype=np.float64)  # a copy
    (w0, h0), (w1, h1) = (float(v) for v in from_wh), (float(v) for v in to_wh)
    if min(w0, h0, w1, h1) <= 0:
        raise ValueError(f"resize_intrinsics: image sizes must be positive, got {tuple(from_wh)} -> {tuple(to_wh)}")
    K[..., 0, :] *= w1 / w0
    K[..., 1, :] *= h1 / h0
    return K


def project_points(points_world: Tensor, intrinsics: Tensor, cam_to_world: Tensor) -> Tuple[Tensor, Tensor]:
    """Project world points into one or several cameras.

    Args:
        points_world: ``(N, 3)`` world coordinates, metres.
        intrinsics: ``(3, 3)`` or ``(T, 3, 3)`` pinhole K of the image.
        cam_to_world: ``(4, 4)`` or ``(T, 4, 4)`` OpenCV camera to world.

    Returns:
        ``uv``: ``(N, 2)`` or ``(T, N, 2)`` continuous pixel coordinates
        (integer = pixel centre); meaningless where ``z <= 0``.
        ``z``: ``(N,)`` or ``(T, N)`` depth along the camera z axis, metres
        (positive in front of the camera).
    """
    points_world = torch.as_tensor(points_world)
    dtype = points_world.dtype if points_world.is_floating_point() else torch.float32
    pts = points_world.to(dtype)
    K = torch.as_tensor(intrinsics, device=pts.device).to(dtype)
    T = torch.as_tensor(cam_to_world, device=pts.device).to(dtype)
    single = T.dim() == 2 and K.dim() == 2
    if T.dim() == 2:
        T = T[None]
    if K.dim() == 2:
        K = K[None]
    w2c = invert_pose(T)  # (T, 4, 4)
    cam = pts[None] @ w2c[:, :3, :3].transpose(-1, -2) + w2c[:, None, :3, 3]  # (T, N, 3)
    pix = cam @ K.transpose(-1, -2)  # (T, N, 3), third component == z (K row 2 = 0 0 1)
    z = cam[..., 2]
    denom = torch.where(z.abs() > 1e-12, pix[..., 2], torch.full_like(z, 1e-12))
    uv = pix[..., :2] / denom[..., None]
    if single:
        return uv[0], z[0]
    return uv, z


def nearest_pixel(uv: Tensor) -> Tensor:
    """Integer pixel (column, row) nearest to continuous ``uv`` (``floor(uv + 0.5)``), int64."""
    return torch.floor(uv + 0.5).long()


def pixel_index(u: Tensor, v: Tensor, height: int, width: int, frame=None) -> Tensor:
    """Flat index ``frame * height * width + row * width + column`` (int64) of the nearest pixel.

    Column and row are :func:`nearest_pixel` of ``u`` and ``v``, clamped to the
    ``height x width`` image; ``frame`` (an int or an int64 tensor like ``u``)
    indexes a stack of images (None: one image).
    """
    pu = nearest_pixel(u).clamp_(0, width - 1)
    pv = nearest_pixel(v).clamp_(0, height - 1)
    pix = pv * width + pu
    return pix if frame is None else pix + frame * (height * width)


def pixel_index_(u: Tensor, v: Tensor, height: int, width: int, frame=None) -> Tensor:
    """:func:`pixel_index` computed in place in the float tensors ``u`` and ``v`` (both are overwritten).

    The same rule and, for every coordinate inside the image, the same index; the
    clamping is done on the floats before the cast, so that infinite coordinates
    stay in range (candidates outside the view, inf or NaN, are the caller's to
    mask) and no float temporaries are made (the hot CPU path of back-projection).
    """
    pu = u.add_(0.5).floor_().clamp_(0, width - 1).long()
    pv = v.add_(0.5).floor_().clamp_(0, height - 1).long()
    pix = pv.mul_(width).add_(pu)
    return pix if frame is None else pix.add_(frame * (height * width))


def voxel_to_camera_affine(intrinsics: Tensor, cam_to_world: Tensor, grid: VoxelGrid) -> Tensor:
    """The ``(T, 3, 4)`` matrices ``M`` with ``(u z, v z, z) = M @ (i, j, k, 1)``.

    ``(i, j, k)`` are voxel indices of ``grid`` (voxel centre = origin + size *
    ijk), ``z`` is the camera-z depth in metres and ``(u, v)`` the continuous
    pixel coordinates of the voxel centre. Computed in float64 for accuracy.
    """
    K = torch.as_tensor(intrinsics).double().reshape(-1, 3, 3)
    T = torch.as_tensor(cam_to_world).double().reshape(-1, 4, 4)
    w2c = invert_pose(T)[:, :3, :]  # (T, 3, 4)
    v2w = torch.zeros(4, 4, dtype=torch.float64, device=T.device)
    v2w[:3, :3] = torch.eye(3, dtype=torch.float64) * grid.voxel_size_m
    v2w[:3, 3] = torch.tensor(grid.origin_m, dtype=torch.float64)
    v2w[3, 3] = 1
    return K.to(T.device) @ w2c @ v2w


# --- frustum / grid intersection ------------------------------------------------
_BOX_CORNERS = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], dtype=np.float64)
_BOX_EDGES = np.array(
    [[a, b] for a in range(8) for b in range(a + 1, 8) if np.abs(_BOX_CORNERS[a] - _BOX_CORNERS[b]).sum() == 1]
)  # (12, 2)
# frustum vertices: 0 = apex, 1..4 = far-plane corners (in cyclic order)
_FR_EDGES = np.array([[0, 1], [0, 2], [0, 3], [0, 4], [1, 2], [2, 3], [3, 4], [4, 1]])


def frustum_voxel_bounds(
    intrinsics: Tensor,
    cam_to_world: Tensor,
    height: int,
    width: int,
    grid: VoxelGrid,
    z_far_m=None,
) -> np.ndarray:
    """Voxel index box of each frame's view frustum clipped to the grid.

    The frustum is the set of points with ``0 < z <= z_far_m`` whose projection
    lies inside the ``height x width`` image (``-0.5 <= u <= width - 0.5``,
    likewise ``v``). Its intersection with the box spanned by the grid's voxel
    centres is a convex polytope; its exact axis-aligned bounding box is
    computed from the candidate vertices (vertices of one solid inside the
    other, edges of one crossing the faces of the other), so every voxel whose
    centre is in the frustum lies in the returned box (a small tolerance errs
    on the inclusive side).

    Args:
        intrinsics: ``(T, 3, 3)`` K of the image / feature map.
        cam_to_world: ``(T, 4, 4)``.
        height, width: image size in pixels.
        grid: the voxel grid.
        z_far_m: ``None`` (unbounded ray: far plane put beyond the grid),
            a float, or a ``(T,)`` array of per-frame far distances, metres.

    Returns:
        ``(T, 2, 3)`` int64 array: ``[t, 0]`` = lowest and ``[t, 1]`` = highest
        voxel index (inclusive) per axis; a frame whose frustum misses the grid
        has ``lo > hi`` on some axis.
    """
    K = np.asarray(torch.as_tensor(intrinsics).detach().cpu().double().numpy()).reshape(-1, 3, 3)
    P = np.asarray(torch.as_tensor(cam_to_world).detach().cpu().double().numpy()).reshape(-1, 4, 4)
    nT = P.shape[0]
    R = P[:, :3, :3]
    t = P[:, :3, 3]
    s = grid.voxel_size_m
    bmin = np.asarray(grid.origin_m, dtype=np.float64)
    bmax = bmin + s * (np.asarray(grid.dims, dtype=np.float64) - 1)
    box_corners = bmin + _BOX_CORNERS * (bmax - bmin)  # (8, 3)
    scale = max(float(np.max(bmax - bmin)), s)
    eps = 1e-6 * scale + 1e-9

    if z_far_m is None:
        # beyond the farthest box corner along each camera's z axis
        zc = np.einsum("tij,tcj->tci", R.transpose(0, 2, 1), box_corners[None] - t[:, None])[..., 2]
        z_far = np.maximum(zc.max(axis=1), 0.0) + s + 1.0
    else:
        z_far = np.broadcast_to(np.asarray(z_far_m, dtype=np.float64), (nT,)).copy()

    # frustum planes in camera coords: n . p + off >= 0
    e3 = np.array([0.0, 0.0, 1.0])
    n_cam = np.stack(
        [
            K[:, 0] + 0.5 * e3,
            (width - 0.5) * e3 - K[:, 0],
            K[:, 1] + 0.5 * e3,
            (height - 0.5) * e3 - K[:, 1],
            np.broadcast_to(-e3, (nT, 3)),
        ],
        axis=1,
    )  # (T, 5, 3)
    off_cam = np.zeros((nT, 5))
    off_cam[:, 4] = z_far
    n_cam /= np.linalg.norm(n_cam, axis=-1, keepdims=True)
    off_cam /= 1.0  # far plane normal already unit
    n_w = np.einsum("tij,tpj->tpi", R, n_cam)  # (T, 5, 3)
    off_w = off_cam - np.einsum("tpi,ti->tp", n_w, t)

    def in_frustum(pts: np.ndarray) -> np.ndarray:  # pts (T, M, 3) -> (T, M)
        d = np.einsum("tpi,tmi->tmp", n_w, pts) + off_w[:, None, :]
        return np.all(d >= -eps, axis=-1)

    def in_box(pts: np.ndarray) -> np.ndarray:
        return np.all((pts >= bmin - eps) & (pts <= bmax + eps), axis=-1)

    # frustum vertices in world
    Kinv = np.linalg.inv(K)
    pix_corners = np.array([[-0.5, -0.5, 1], [width - 0.5, -0.5, 1], [width - 0.5, height - 0.5, 1], [-0.5, height - 0.5, 1]])
    far_cam = np.einsum("tij,cj->tci", Kinv, pix_corners)  # z == 1
    far_cam = far_cam / far_cam[..., 2:3] * z_far[:, None, None]
    far_w = np.einsum("tij,tcj->tci", R, far_cam) + t[:, None]
    fr_verts = np.concatenate([t[:, None], far_w], axis=1)  # (T, 5, 3)

    cands = []
    masks = []
    # (a) box corners inside the frustum
    bc = np.broadcast_to(box_corners, (nT, 8, 3))
    cands.append(bc)
    masks.append(in_frustum(bc))
    # (b) frustum vertices inside the box
    cands.append(fr_verts)
    masks.append(in_box(fr_verts))
    # (c) frustum edges crossing the box faces
    p0 = fr_verts[:, _FR_EDGES[:, 0]]  # (T, 8, 3)
    d = fr_verts[:, _FR_EDGES[:, 1]] - p0
    for axis in range(3):
        for c in (bmin[axis], bmax[axis]):
            with np.errstate(divide="ignore", invalid="ignore"):
                lam = (c - p0[..., axis]) / d[..., axis]
            ok = np.isfinite(lam) & (lam >= 0) & (lam <= 1)
            lam = np.where(ok, lam, 0.0)
            pts = p0 + lam[..., None] * d
            cands.append(pts)
            masks.append(ok & in_box(pts))
    # (d) box edges crossing the frustum planes
    q0 = box_corners[_BOX_EDGES[:, 0]]  # (12, 3)
    qd = box_corners[_BOX_EDGES[:, 1]] - q0
    num = -(np.einsum("tpi,ei->tpe", n_w, q0) + off_w[..., None])  # (T, 5, 12)
    den = np.einsum("tpi,ei->tpe", n_w, qd)
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = num / den
    ok = np.isfinite(lam) & (lam >= 0) & (lam <= 1)
    lam = np.where(ok, lam, 0.0)
    pts = q0[None, None] + lam[..., None] * qd[None, None]  # (T, 5, 12, 3)
    pts = pts.reshape(nT, -1, 3)
    cands.append(pts)
    masks.append(ok.reshape(nT, -1) & in_frustum(pts))

    allp = np.concatenate(cands, axis=1)
    allm = np.concatenate(masks, axis=1)
    lo_w = np.where(allm[..., None], allp, np.inf).min(axis=1)
    hi_w = np.where(allm[..., None], allp, -np.inf).max(axis=1)
    dims = np.asarray(grid.dims)
    out = np.empty((nT, 2, 3), dtype=np.int64)
    anyp = allm.any(axis=1)
    lo_i = np.ceil((np.where(anyp[:, None], lo_w, bmin) - bmin) / s - 1e-4)
    hi_i = np.floor((np.where(anyp[:, None], hi_w, bmin) - bmin) / s + 1e-4)
    out[:, 0] = np.clip(lo_i, 0, dims - 1)
    out[:, 1] = np.clip(hi_i, 0, dims - 1)
    out[~anyp, 0] = 1
    out[~anyp, 1] = 0
    return out


def iter_frustum_voxels(
    intrinsics: Tensor,
    cam_to_world: Tensor,
    height: int,
    width: int,
    grid: VoxelGrid,
    z_far_m=None,
    device=None,
    max_elements: int = 1 << 22,
    max_frames: int = 1,
) -> Iterator[Tuple[Tensor, Tensor, Tensor, Tensor, Tensor]]:
    """All (frame, voxel) pairs where the voxel centre is inside the frame's view, in batches.

    A voxel is inside frame t when its camera depth ``z > 0`` and its nearest
    pixel is inside the ``height x width`` image, i.e. ``-0.5 <= u < width -
    0.5`` and ``-0.5 <= v < height - 0.5``. Only the voxels of each frame's
    frustum box (:func:`frustum_voxel_bounds`, with ``z_far_m``) are evaluated;
    a box is evaluated in vectorised slabs of at most ``max_elements`` voxels.
    With ``max_frames > 1`` the boxes of up to that many consecutive frames are
    padded to a common shape and evaluated as one batch when that wastes at
    most a third of the work (fewer, larger tensor ops: useful where per-op
    overhead dominates, e.g. GPU launches; on 2 CPU cores it was measured no
    faster than 1, hence the default).

    Args:
        intrinsics: ``(T, 3, 3)`` K of the image / feature map.
        cam_to_world: ``(T, 4, 4)`` OpenCV camera to world, metres.
        height, width: image size in pixels.
        grid: voxel grid.
        z_far_m: None (whole rays), float or ``(T,)`` per-frame far distance in
            metres (a negative value skips the frame). Voxels beyond it may still
            be returned (the far plane only prunes the boxes).
        device: device of the returned tensors (default: that of ``cam_to_world``).
        max_elements: padded voxels evaluated per batch (bounds temporary memory).
        max_frames: frames per batch at most.

    Yields:
        ``(frame (m,) int64, vox (m,) int64 linear index i*Y*Z + j*Z + k,
        u (m,) float32, v (m,) float32, z (m,) float32 metres)``, sorted by frame,
        then voxel index.
    """
    K = torch.as_tensor(intrinsics)
    P = torch.as_tensor(cam_to_world)
    if device is None:
        device = P.device
    K = K.detach().cpu().double().reshape(-1, 3, 3)
    P = P.detach().cpu().double().reshape(-1, 4, 4)
    bounds = frustum_voxel_bounds(K, P, height, width, grid, z_far_m=z_far_m)
    M = voxel_to_camera_affine(K, P, grid)  # (T, 3, 4) float64, CPU
    X, Y, Z = grid.dims
    units: List[Tuple[int, int, int]] = []  # (frame, i0, i1) slabs of frustum boxes
    for f in range(len(bounds)):
        lo, hi = bounds[f]
        if (lo > hi).any():
            continue
        njk = int((hi[1] - lo[1] + 1) * (hi[2] - lo[2] + 1))
        slab = max(1, int(max_elements) // njk)
        for i0 in range(int(lo[0]), int(hi[0]) + 1, slab):
            units.append((f, i0, min(int(hi[0]) + 1, i0 + slab)))
    group: List[Tuple[int, int, int]] = []
    dims_max = [0, 0, 0]
    actual = 0  # voxels of the group's boxes without padding
    for unit in units + [None]:  # type: ignore[list-item]
        if unit is not None:
            f, i0, i1 = unit
            lo, hi = bounds[f]
            nd = [i1 - i0, int(hi[1] - lo[1] + 1), int(hi[2] - lo[2] + 1)]
            new_max = [max(a, b) for a, b in zip(dims_max, nd)]
            padded = (len(group) + 1) * new_max[0] * new_max[1] * new_max[2]
            size = nd[0] * nd[1] * nd[2]
            # join the batch if it stays within the budget and padding wastes at most a third
            fits = padded <= max_elements and padded * 3 <= (actual + size) * 4
            if (fits and len(group) < max_frames) or not group:
                group.append(unit)
                dims_max = new_max
                actual += size
                continue
        if group:
            yield _evaluate_group(group, bounds, M, dims_max, height, width, (X, Y, Z), device)
        group = [unit] if unit is not None else []
        if unit is not None:
            dims_max = nd
            actual = nd[0] * nd[1] * nd[2]


def _evaluate_group(group, bounds, M, dims_max, height, width, dims, device):
    """Evaluate a padded batch of (frame, i0, i1) slabs; see :func:`iter_frustum_voxels`."""
    X, Y, Z = dims
    G = len(group)
    ni, nj, nk = dims_max
    frames = torch.tensor([g[0] for g in group], dtype=torch.long)
    i0 = torch.tensor([g[1] for g in group], dtype=torch.long)
    i1 = torch.tensor([g[2] for g in group], dtype=torch.long)
    lo = torch.as_tensor(bounds[frames.numpy(), 0])  # (G, 3)
    hi = torch.as_tensor(bounds[frames.numpy(), 1])
    starts = torch.stack([i0, lo[:, 1], lo[:, 2]], 1)  # (G, 3)
    ends = torch.stack([i1, hi[:, 1] + 1, hi[:, 2] + 1], 1)
    Mg = M[frames]  # (G, 3, 4)
    terms = []
    for a, n in enumerate((ni, nj, nk)):
        ar = torch.arange(n, dtype=torch.long)
        idx = starts[:, a : a + 1] + ar[None]  # (G, n)
        t = Mg[:, :, a : a + 1] * idx[:, None, :].double()  # (G, 3, n)
        if a == 2:
            t = t + Mg[:, :, 3:4]
        pad = idx >= ends[:, a : a + 1]
        t[:, 2][pad] = -1e30  # padded positions get z << 0: never inside
        terms.append(t.to(device=device, dtype=torch.float32))
    ti, tj, tk = terms
    z = ti[:, 2, :, None, None] + tj[:, 2, None, :, None] + tk[:, 2, None, None, :]  # (G, ni, nj, nk)
    u = (ti[:, 0, :, None, None] + tj[:, 0, None, :, None] + tk[:, 0, None, None, :]).div_(z)
    v = (ti[:, 1, :, None, None] + tj[:, 1, None, :, None] + tk[:, 1, None, None, :]).div_(z)
    inside = (z > 0) & (u >= -0.5) & (u < width - 0.5) & (v >= -0.5) & (v < height - 0.5)
    sel = inside.view(-1).nonzero().squeeze(1)
    zc = z.view(-1).index_select(0, sel)
    uc = u.view(-1).index_select(0, sel)
    vc = v.view(-1).index_select(0, sel)
    per_g = ni * nj * nk
    # decompose the padded flat index; int32 arithmetic is about twice as fast as int64 here
    idt = torch.int32 if G * per_g < 2**31 and X * Y * Z < 2**31 else torch.int64
    rem = sel.to(idt)
    st = starts.to(device)
    base = (st[:, 0] * (Y * Z) + st[:, 1] * Z + st[:, 2]).to(idt)  # (G,) linear index of each box corner
    if G > 1:
        g = torch.div(rem, per_g, rounding_mode="floor")
        rem = rem - g * per_g
        vox = base.index_select(0, g)
        frame = frames.to(device).index_select(0, g)
    else:
        vox = base.expand(rem.shape[0])
        frame = frames.to(device).expand(rem.shape[0])
    i = torch.div(rem, nj * nk, rounding_mode="floor")
    rem = rem - i * (nj * nk)
    j = torch.div(rem, nk, rounding_mode="floor")
    k = rem - j * nk
    vox = (vox + i * (Y * Z) + j * Z + k).long()
    return frame, vox, uc, vc, zc
