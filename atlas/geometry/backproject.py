"""Back-projection of 2D feature maps into a voxel grid (Atlas, SPEC §1-2).

Every voxel whose centre projects inside a frame's feature map with camera
depth ``z > 0`` receives that frame's feature at the projected pixel: the
whole camera ray is filled, regardless of depth. Over frames, the volume is
the running average ``sum / count`` with weight 1 inside the frustum and 0
outside; voxels never seen hold 0.

Conventions: world frame metric (metres), Z up; ``cam_to_world`` maps an
OpenCV camera (x right, y down, z forward) to the world; ``intrinsics`` is the
K *of the feature map* (see :func:`atlas.geometry.projection.scale_intrinsics`);
integer pixel coordinates are pixel centres, ``u = fx x / z + cx``; a voxel is
inside when its nearest pixel ``floor(u + 0.5), floor(v + 0.5)`` is inside the
``h x w`` map.

Sampling:

* ``"nearest"`` (the release): the feature of the nearest pixel.
* ``"bilinear"``: bilinear interpolation between the four surrounding pixel
  centres, the sample position clamped to ``[0, w - 1] x [0, h - 1]`` (border
  pixels are replicated in the half pixel next to the map's edge). The set of
  voxels that count as inside is the same as for ``"nearest"``.

Work per frame is limited to the voxels in view, never the whole grid
(:func:`iter_view_voxels`): inside the box that bounds the frame's frustum
clipped to the grid, each voxel column (fixed ``i, j``) meets the frustum in
one interval of ``k``, found from the five half-spaces of the frustum (each is
linear in ``k``); only those intervals (slightly widened) are projected and
tested, with the same float32 arithmetic and the same inside test as
:func:`~atlas.geometry.projection.iter_frustum_voxels`, so both give identical
pairs. The (voxel, pixel) pairs are then gathered and scattered in
cache-sized pieces (``index_select`` + ``index_add_``; one ``grid_sample``
per frame for bilinear sampling), so no temporary grows with the frame.
On the CPU without autograd, nearest sampling uses strided block adds
instead (:func:`_accumulate_nearest_runs`; same sums, bit for bit).

Memory: the sum is kept channels-last, i.e. the returned ``(C, X, Y, Z)``
``feature_sum`` is a permuted view of an ``(X, Y, Z, C)`` contiguous tensor
(:func:`new_feature_sum`), so that a voxel's C features are contiguous for the
scatter. Gradients w.r.t. the features use a custom autograd function whose
backward recomputes the pairs, so training memory does not grow with the
number of (voxel, frame) pairs.
"""

from __future__ import annotations

from typing import Iterator, List, Optional, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor

from atlas.geometry import native
from atlas.geometry.grid import VoxelGrid
from atlas.geometry.projection import (
    frustum_voxel_bounds,
    iter_frustum_voxels,
    pixel_index,
    pixel_index_,
    voxel_to_camera_affine,
)

__all__ = ["backproject_accumulate", "new_feature_sum", "iter_view_voxels", "iter_voxels_in_view", "feature_pixels",
           "frame_tables", "run_frame_kernel", "SAMPLINGS"]

SAMPLINGS = ("nearest", "bilinear")

_MAX_BOX_VOXELS = 1 << 21  # frustum-box voxels evaluated at once (bounds temporary memory)
_CANDIDATES = 1 << 18  # voxels projected at once by iter_view_voxels (a few MB: stays in cache)
_SCATTER_PAIRS = 1 << 15  # pairs gathered + scattered at once (C = 32: a 4 MB temporary)
_USE_COLUMNS = True  # on the CPU; False: projection.iter_frustum_voxels (the whole frustum box); same pairs
_USE_RUNS = True  # CPU, nearest, no autograd: contiguous slice adds (_accumulate_nearest_runs); False: index_add_
_USE_NATIVE = True  # CPU, nearest, no autograd: the compiled kernel when it builds (_accumulate_nearest_native)


def new_feature_sum(channels: int, grid: VoxelGrid, device=None, dtype=torch.float32) -> Tensor:
    """Zero ``(C, X, Y, Z)`` sum volume with channels-last storage (the fast layout here)."""
    X, Y, Z = grid.dims
    return torch.zeros((X, Y, Z, int(channels)), device=device, dtype=dtype).permute(3, 0, 1, 2)


def _column_intervals(M: Tensor, lo, hi, h: int, w: int) -> Tuple[Tensor, Tensor]:
    """Per column ``(i, j)`` of the box ``lo..hi``: the ``k`` interval that may be in view.

    ``M`` (3, 4) float64 voxel -> ``(u z, v z, z)``. Each frustum half-space is
    ``A(i, j) + B k >= 0`` with ``B`` constant per frame; the interval is
    widened by a small margin (0.01 pixel, 1 mm of depth, one voxel) so that
    it contains every voxel the exact float32 test accepts. Returns ``k_lo,
    k_hi`` (ni, nj) int64, inclusive, clamped to the box (empty: ``k_lo > k_hi``).
    """
    ii = torch.arange(int(lo[0]), int(hi[0]) + 1, dtype=torch.float64)
    jj = torch.arange(int(lo[1]), int(hi[1]) + 1, dtype=torch.float64)
    rows = M[:, 0, None, None] * ii[None, :, None] + M[:, 1, None, None] * jj[None, None, :] + M[:, 3, None, None]
    slope = M[:, 2]
    d = 0.01  # pixels of margin
    A = torch.stack([rows[0] + (0.5 + d) * rows[2], (w - 0.5 + d) * rows[2] - rows[0],
                     rows[1] + (0.5 + d) * rows[2], (h - 0.5 + d) * rows[2] - rows[1], rows[2] + 1e-3])
    B = torch.stack([slope[0] + (0.5 + d) * slope[2], (w - 0.5 + d) * slope[2] - slope[0],
                     slope[1] + (0.5 + d) * slope[2], (h - 0.5 + d) * slope[2] - slope[1], slope[2]])
    k0, k1 = float(lo[2]), float(hi[2])
    klo = torch.full(A.shape[1:], k0, dtype=torch.float64)
    khi = torch.full(A.shape[1:], k1, dtype=torch.float64)
    for a, b in zip(A, B.tolist()):
        if b > 0:  # k >= -a / b
            klo = torch.maximum(klo, torch.ceil((-a / b).clamp(k0 - 2, k1 + 2)) - 1)
        elif b < 0:  # k <= a / -b
            khi = torch.minimum(khi, torch.floor((a / -b).clamp(k0 - 2, k1 + 2)) + 1)
        else:  # independent of k: the whole column or none of it
            khi = torch.where(a >= 0, khi, torch.full_like(khi, k0 - 1))
    return klo.long(), khi.long()


def iter_view_voxels(
    intrinsics: Tensor,
    cam_to_world: Tensor,
    height: int,
    width: int,
    grid: VoxelGrid,
    device=None,
    max_candidates: Optional[int] = None,
) -> Iterator[Tuple[Tensor, Tensor, Tensor, Tensor, Tensor]]:
    """All (frame, voxel) pairs with the voxel centre in the frame's view, in batches.

    The same pairs, in the same order and with bit-identical ``u, v, z`` as
    :func:`atlas.geometry.projection.iter_frustum_voxels` (``z_far_m=None``),
    but only the voxels of each column's in-view interval (see
    :func:`_column_intervals`) are projected, instead of the whole frustum
    box: for a camera inside a room the box holds several times the voxels
    in view.

    Args:
        intrinsics: ``(T, 3, 3)`` K of the feature map; cam_to_world ``(T, 4, 4)``.
        height, width: feature map size in pixels.
        grid: voxel grid.
        device: device of the returned tensors (default: that of ``cam_to_world``).
        max_candidates: voxels projected per batch (bounds temporary memory).

    Yields:
        ``(frame (m,) int64, vox (m,) int64 = i*Y*Z + j*Z + k, u (m,) float32,
        v (m,) float32, z (m,) float32 metres)``, sorted by frame then voxel;
        each batch holds one frame.
    """
    if device is None:
        device = torch.as_tensor(cam_to_world).device
    for f, vox, u, v, z, inside in _iter_view_candidates(intrinsics, cam_to_world, height, width, grid, max_candidates):
        sel = inside.nonzero().squeeze(1)
        if sel.numel() == 0:
            continue
        m = sel.numel()
        yield (torch.full((m,), f, dtype=torch.long, device=device), vox.index_select(0, sel).to(device),
               u.index_select(0, sel).to(device), v.index_select(0, sel).to(device), z.index_select(0, sel).to(device))


def iter_voxels_in_view(
    intrinsics: Tensor,
    cam_to_world: Tensor,
    height: int,
    width: int,
    grid: VoxelGrid,
    device=None,
    max_elements: Optional[int] = None,
) -> Iterator[Tuple[Tensor, Tensor, Tensor, Tensor, Tensor]]:
    """The (frame, voxel) pairs in view that back-projection uses: one source for every accumulator.

    On the CPU (with ``_USE_COLUMNS``) :func:`iter_view_voxels` (only the voxels of each
    column's in-view interval are projected), elsewhere
    :func:`~atlas.geometry.projection.iter_frustum_voxels` (the frustum boxes, evaluated in
    parallel on the device, ``max_elements`` voxels at a time; default ``_MAX_BOX_VOXELS``).
    Both give the same pairs in the same order with bit-identical ``u, v, z``; the
    yielded tuples are those of :func:`iter_view_voxels`.
    """
    if device is None:
        device = torch.as_tensor(cam_to_world).device
    if _USE_COLUMNS and torch.device(device).type == "cpu":  # on a GPU the box is evaluated in parallel on the device
        return iter_view_voxels(intrinsics, cam_to_world, height, width, grid, device=device)
    cap = _MAX_BOX_VOXELS if max_elements is None else max_elements
    return iter_frustum_voxels(intrinsics, cam_to_world, height, width, grid, device=device, max_elements=max(1, cap))


def _frame_columns(intrinsics: Tensor, cam_to_world: Tensor, height: int, width: int, grid: VoxelGrid) -> Iterator[tuple]:
    """Per frame, the voxel columns that may be in view and the float32 terms of their projection (CPU).

    Yields ``(frame, lo (3,) box corner, k_first (b,), length (b,), col (b,) linear column index
    i * Y + j, col_term (3, b), tk (3, nk))`` for the ``b`` columns of the frame's frustum box with a
    non-empty interval (:func:`_column_intervals`), in order of ``col``. ``col_term`` is the ``i + j``
    part of ``(u z, v z, z)`` and ``tk[:, k - lo[2]]`` the ``k`` part with the constant, each computed
    in float64 and rounded to float32 exactly as ``projection._evaluate_group`` does, so that
    ``z = col_term[2] + tk[2]`` and ``u = (col_term[0] + tk[0]) / z`` in float32 are bit-identical to it.
    Frames whose box is empty are skipped.
    """
    tables = frame_tables(intrinsics, cam_to_world, height, width, grid)  # the same terms the kernels read
    _, Y, _ = grid.dims
    for f in range(tables["box"].shape[0]):
        lo, hi = tables["box"][f].numpy()
        if (lo > hi).any():
            continue
        M = tables["M"][f]
        klo, khi = _column_intervals(M, lo, hi, height, width)
        length = (khi - klo + 1).clamp_(min=0).view(-1)
        cols = length.nonzero().squeeze(1)
        if cols.numel() == 0:
            continue
        nj = int(hi[1] - lo[1] + 1)
        ci = torch.div(cols, nj, rounding_mode="floor")
        cj = cols - ci * nj
        ti = tables["ti"][f, :, int(lo[0]):int(hi[0]) + 1]  # (3, ni)
        tj = tables["tj"][f, :, int(lo[1]):int(hi[1]) + 1]  # (3, nj)
        tk = tables["tk"][f, :, int(lo[2]):int(hi[2]) + 1]  # (3, nk)
        col_term = ti[:, ci] + tj[:, cj]  # (3, ncols): the i + j part, summed first as there
        col_col = (ci + int(lo[0])) * Y + (cj + int(lo[1]))
        yield (f, lo, klo.view(-1).index_select(0, cols), length.index_select(0, cols), col_col, col_term, tk)


def _iter_view_candidates(
    intrinsics: Tensor,
    cam_to_world: Tensor,
    height: int,
    width: int,
    grid: VoxelGrid,
    max_candidates: Optional[int] = None,
    with_columns: bool = False,
) -> Iterator[tuple]:
    """The candidates of :func:`iter_view_voxels` before the inside test is applied (CPU tensors).

    Yields ``(frame, vox (n,), u (n,), v (n,), z (n,), inside (n,) bool)`` per
    batch: every voxel of the batch's column intervals, sorted by voxel; the
    voxels in view are those with ``inside``. ``with_columns``: a 7th item,
    ``(col (b,) linear column index i * Y + j, k_first (b,), length (b,),
    owner (n,) column of each candidate, k (n,))`` of the batch's ``b`` columns.
    """
    cap = int(max_candidates or _CANDIDATES)
    Z = grid.dims[2]
    for f, lo, klo, length, col_col, col_term, tk in _frame_columns(intrinsics, cam_to_world, height, width, grid):
        col_base = col_col * Z  # linear index of voxel (i, j, 0)
        kstart = klo - int(lo[2])  # first k of the interval, relative to the box
        ends = torch.cumsum(length, 0)
        # split the columns into batches of about `cap` candidates
        cuts = torch.searchsorted(ends, torch.arange(cap, int(ends[-1]) + cap, cap, dtype=ends.dtype), right=False)
        start_col = 0
        ncols = length.numel()
        for cut in cuts.tolist() + [ncols - 1]:
            end_col = min(int(cut) + 1, ncols)
            if end_col <= start_col:
                continue
            sl = slice(start_col, end_col)
            start_col = end_col
            lens = length[sl]
            n = int(lens.sum())
            owner = torch.repeat_interleave(torch.arange(lens.numel()), lens, output_size=n)
            first = torch.cumsum(lens, 0) - lens  # offset of each column in the batch
            k_rel = torch.arange(n) - first.index_select(0, owner) + kstart[sl].index_select(0, owner)
            ct = col_term[:, sl]
            z = ct[2].index_select(0, owner) + tk[2].index_select(0, k_rel)
            u = (ct[0].index_select(0, owner) + tk[0].index_select(0, k_rel)).div_(z)
            v = (ct[1].index_select(0, owner) + tk[1].index_select(0, k_rel)).div_(z)
            inside = (z > 0) & (u >= -0.5) & (u < width - 0.5) & (v >= -0.5) & (v < height - 0.5)
            k_abs = k_rel.add_(int(lo[2]))
            vox = col_base[sl].index_select(0, owner).add_(k_abs)
            if with_columns:  # per column of the batch: linear (i, j), first k, number of candidates
                yield f, vox, u, v, z, inside, (col_col[sl], klo[sl], lens, owner, k_abs)
            else:
                yield f, vox, u, v, z, inside


def _accumulate_nearest_runs(
    out: Tensor,
    cnt: Tensor,
    feat_pix: Tensor,
    intrinsics: Tensor,
    cam_to_world: Tensor,
    h: int,
    w: int,
    grid: VoxelGrid,
) -> None:
    """In-place nearest-pixel accumulation (CPU, no autograd) with strided block adds instead of a scatter.

    Each batch of :func:`iter_view_voxels` is one frame's voxels, sorted. Per
    slab ``i`` of a batch, the voxels in view lie in the columns ``j0..j1`` and
    the depths ``k0..k1`` (their bounding rectangle holds about 1.2x the
    voxels in view for a camera inside a room): that rectangle of the
    channels-last sum is a strided ``(columns, depths, C)`` view, which gets
    ``+= feats[pix]`` with ``pix`` pointing at an extra zero feature row for
    the voxels of the rectangle not in view: a row gather plus a dense add,
    instead of ``index_add_``'s per-row scatter (about 2x the time per row).
    Adding ``+0.0`` leaves those voxels unchanged and every voxel still
    receives its frames in order, so the sums and counts are bit-identical to
    the scatter path.
    """
    C = out.shape[1]
    X, Y, Z = grid.dims
    out3 = out.view(X * Y, Z, C)
    cnt2 = cnt.view(X * Y, Z)
    n_pix = feat_pix.shape[0]
    src = torch.cat([feat_pix, feat_pix.new_zeros(1, C)])  # row n_pix: zeros (voxel of a block not in view)
    ones = torch.ones(n_pix + 1, dtype=cnt.dtype)
    ones[n_pix] = 0
    step = max(1, _SCATTER_PAIRS * 32 // max(1, C))  # voxels gathered + added at once (a 4 MB buffer)
    buf = torch.empty(0, dtype=out.dtype)  # grown to the largest piece (at most `step` voxels)
    cbuf = torch.empty(0, dtype=cnt.dtype)
    for frame, vox, u, v, _, inside, cols in _iter_view_candidates(intrinsics, cam_to_world, h, w, grid,
                                                                   with_columns=True):
        n = vox.numel()
        if n == 0 or not bool(inside.any()):
            continue
        # clamped as floats (in place): out-of-view candidates may be inf/NaN
        pix = pixel_index_(u, v, h, w, frame).masked_fill_(~inside, n_pix)
        ccol, ck0, clen, owner, kk = cols
        ck1 = ck0 + clen - 1
        # one rectangle (columns c0..c1 x depths k0..k1) per slab i of the batch
        _, per_slab = torch.unique_consecutive(torch.div(ccol, Y, rounding_mode="floor"), return_counts=True)
        nseg = per_slab.numel()
        seg = torch.repeat_interleave(torch.arange(nseg), per_slab)
        last = torch.cumsum(per_slab, 0)
        c0 = ccol.index_select(0, last - per_slab)
        nc = ccol.index_select(0, last - 1) - c0 + 1
        k0 = torch.full((nseg,), Z, dtype=torch.long).scatter_reduce_(0, seg, ck0, "amin")
        L = torch.full((nseg,), -1, dtype=torch.long).scatter_reduce_(0, seg, ck1, "amax") - k0 + 1
        size = nc * L
        off = torch.cumsum(size, 0) - size
        colpos = off.index_select(0, seg) + (ccol - c0.index_select(0, seg)) * L.index_select(0, seg) - k0.index_select(0, seg)
        idx_all = torch.full((int(size.sum()),), n_pix, dtype=torch.long)
        idx_all.index_put_((colpos.index_select(0, owner).add_(kk),), pix)
        for o, c_0, n_c, k_0, l_k in zip(off.tolist(), c0.tolist(), nc.tolist(), k0.tolist(), L.tolist()):
            per = max(1, step // l_k)  # columns per piece
            for q0 in range(0, n_c, per):
                q1 = min(n_c, q0 + per)
                m = (q1 - q0) * l_k
                if m > cbuf.numel():
                    buf = torch.empty(m * C, dtype=out.dtype)
                    cbuf = torch.empty(m, dtype=cnt.dtype)
                part = idx_all[o + q0 * l_k : o + q1 * l_k]
                g = torch.index_select(src, 0, part, out=buf[: m * C].view(m, C))
                out3[c_0 + q0 : c_0 + q1, k_0 : k_0 + l_k].add_(g.view(q1 - q0, l_k, C))
                gc = torch.index_select(ones, 0, part, out=cbuf[:m])
                cnt2[c_0 + q0 : c_0 + q1, k_0 : k_0 + l_k].add_(gc.view(q1 - q0, l_k))


def frame_tables(intrinsics: Tensor, cam_to_world: Tensor, height: int, width: int, grid: VoxelGrid) -> dict:
    """What the compiled frame kernels (``atlas_bp_frames_f32``, ``atlas_fuse_frames_f32``) read, for ``T`` frames.

    ``M`` (T, 3, 4) float64 voxel -> ``(u z, v z, z)``; ``box`` (T, 2, 3) int64 the frustum boxes
    (:func:`~atlas.geometry.projection.frustum_voxel_bounds`); ``ti`` (T, 3, X), ``tj`` (T, 3, Y),
    ``tk`` (T, 3, Z) float32: the ``i``, ``j`` and ``k`` (with the constant) parts of ``(u z, v z, z)``,
    computed in float64 and rounded to float32 exactly as ``projection._evaluate_group`` does; the PyTorch
    candidates (:func:`_frame_columns`) read the same tables, so the kernels' ``(ti + tj) + tk`` is
    bit-identical to them. All contiguous CPU tensors.
    """
    K = torch.as_tensor(intrinsics).detach().cpu().double().reshape(-1, 3, 3)
    P = torch.as_tensor(cam_to_world).detach().cpu().double().reshape(-1, 4, 4)
    box = torch.from_numpy(frustum_voxel_bounds(K, P, height, width, grid)).to(torch.int64).contiguous()
    M = voxel_to_camera_affine(K, P, grid).contiguous()  # (T, 3, 4)
    ar = [torch.arange(int(n), dtype=torch.float64) for n in grid.dims]
    ti = (M[:, :, 0:1] * ar[0]).float().contiguous()
    tj = (M[:, :, 1:2] * ar[1]).float().contiguous()
    tk = (M[:, :, 2:3] * ar[2] + M[:, :, 3:4]).float().contiguous()
    return {"M": M, "box": box, "ti": ti, "tj": tj, "tk": tk, "h": int(height), "w": int(width)}


def run_frame_kernel(lib, fn, head: tuple, tables: dict, grid: VoxelGrid) -> int:
    """Call a frame kernel over all frames at once: ``fn(*head, h, w, T, M, box, ti, tj, tk, X, Y, Z, ...)``.

    The slabs ``i`` are shared among ``torch.get_num_threads()`` threads (:func:`~atlas.geometry.native.run_loop`:
    no two threads write the same voxel, and each voxel gets its frames in order). Returns the kernel's
    total count.
    """
    X, Y, Z = (int(d) for d in grid.dims)
    T = int(tables["M"].shape[0])
    if T == 0:
        return 0
    fixed = tuple(head) + (tables["h"], tables["w"], T, tables["M"].data_ptr(), tables["box"].data_ptr(),
                           tables["ti"].data_ptr(), tables["tj"].data_ptr(), tables["tk"].data_ptr(), X, Y, Z)
    return native.run_loop(lib, fn, fixed, X)


def _accumulate_nearest_native(
    out: Tensor,
    cnt: Tensor,
    feat_pix: Tensor,
    intrinsics: Tensor,
    cam_to_world: Tensor,
    h: int,
    w: int,
    grid: VoxelGrid,
) -> bool:
    """In-place nearest-pixel accumulation with the compiled kernel (:mod:`atlas.geometry.native`).

    One call for all frames (``atlas_bp_frames_f32``): the kernel finds each column's in-view
    interval (the double arithmetic of :func:`_column_intervals`), projects, tests and adds each
    voxel, with the float32 per-axis terms of :func:`frame_tables`, so the sums, counts and in-view
    sets are bit-identical to the PyTorch paths. Threads take the slabs ``i`` in turn and each
    voxel gets its frames in order. Returns False (nothing done) when the kernel or the layout is
    not available: float32 contiguous ``out (N, C)``, ``cnt (N,)``, ``feat_pix``.
    """
    lib = native.kernel()
    if lib is None or out.dtype != torch.float32 or cnt.dtype != torch.float32 or feat_pix.dtype != torch.float32:
        return False
    if not (out.is_contiguous() and cnt.is_contiguous() and feat_pix.is_contiguous()):
        return False
    tables = frame_tables(intrinsics, cam_to_world, h, w, grid)
    run_frame_kernel(lib, lib.atlas_bp_frames_f32, (out.data_ptr(), cnt.data_ptr(), feat_pix.data_ptr(), out.shape[1]),
                     tables, grid)
    return True


class _Pairs:
    """(voxel, pixel) correspondences of a batch of frames.

    ``vox``: (M,) int64 linear voxel index ``i * Y * Z + j * Z + k``.
    nearest: ``pix`` (M,) int64 index into the ``(T * h * w)`` flattened pixels.
    bilinear: ``uv`` (M, 2) float32 sample positions in ``grid_sample``'s
    normalised coordinates (align_corners=True: -1 / +1 = first / last pixel
    centre) and ``segments``: list of ``(frame, start, end)`` row ranges.
    """

    __slots__ = ("vox", "pix", "uv", "segments")

    def __init__(self, vox: Tensor, pix: Optional[Tensor], uv: Optional[Tensor], segments) -> None:
        self.vox, self.pix, self.uv, self.segments = vox, pix, uv, segments


def _iter_pairs(
    intrinsics: Tensor,
    cam_to_world: Tensor,
    h: int,
    w: int,
    grid: VoxelGrid,
    sampling: str,
    device,
    chunk_frames: int,
    max_pairs: int,
) -> Iterator[_Pairs]:
    """Batches of pairs: at most ``chunk_frames`` frames and about ``max_pairs`` pairs per batch."""
    pend: List[Tuple[Tensor, Tensor, Tensor, Tensor]] = []
    n_pend = 0
    frames_pend: set = set()

    def take() -> _Pairs:
        frame = torch.cat([p[0] for p in pend])
        vox = torch.cat([p[1] for p in pend])
        u = torch.cat([p[2] for p in pend])
        v = torch.cat([p[3] for p in pend])
        pend.clear()
        frames_pend.clear()
        if sampling == "nearest":
            return _Pairs(vox, pixel_index(u, v, h, w, frame), None, None)
        # normalised coordinates of grid_sample(align_corners=True); border padding = clamping to the map
        gu = u.mul_(2.0 / (w - 1)).sub_(1.0) if w > 1 else torch.zeros_like(u)
        gv = v.mul_(2.0 / (h - 1)).sub_(1.0) if h > 1 else torch.zeros_like(v)
        ids, counts = torch.unique_consecutive(frame, return_counts=True)
        ends = torch.cumsum(counts, 0).tolist()
        segments = list(zip(ids.tolist(), [0] + ends[:-1], ends))
        return _Pairs(vox, None, torch.stack([gu, gv], 1), segments)

    for frame, vox, u, v, _ in iter_voxels_in_view(intrinsics, cam_to_world, h, w, grid, device):
        n = vox.numel()
        if n == 0:
            continue
        step = max(1, int(max_pairs))
        for a in range(0, n, step):  # split so that no batch holds much more than max_pairs pairs
            b = min(n, a + step)
            if len(frames_pend) >= chunk_frames and int(frame[a]) not in frames_pend:
                yield take()
                n_pend = 0
            pend.append((frame[a:b], vox[a:b], u[a:b], v[a:b]))
            frames_pend.update(torch.unique_consecutive(frame[a:b]).tolist())
            n_pend += b - a
            if n_pend >= max_pairs:
                yield take()
                n_pend = 0
    if pend:
        yield take()


def _bilinear_samples(features: Tensor, pairs: _Pairs) -> Tensor:
    """(M, C) bilinear samples of ``features`` (T, C, h, w) at the pairs' positions."""
    vals = []
    with _no_autocast(features.device):
        for f, a, b in pairs.segments:
            ft = features[f : f + 1]
            if ft.dtype not in (torch.float32, torch.float64):
                ft = ft.float()  # sample positions must not be rounded to 16-bit floats
            g = pairs.uv[a:b].to(ft.dtype)[None, None]  # (1, 1, m, 2)
            s = F.grid_sample(ft, g, mode="bilinear", padding_mode="border", align_corners=True)
            vals.append(s[0, :, 0].t())  # (m, C)
    return torch.cat(vals)


def _no_autocast(device: torch.device):
    return torch.autocast(device_type=device.type, enabled=False)


def _scatter_features(out: Tensor, features: Tensor, feat_pix: Optional[Tensor], pairs: _Pairs) -> None:
    """``out[vox] += sample(features, pair)`` in place; ``out`` (N, C), ``feat_pix`` (T*h*w, C) (nearest)."""
    if pairs.pix is None:
        out.index_add_(0, pairs.vox, _bilinear_samples(features, pairs).to(out.dtype))
        return
    # gather + scatter in pieces whose temporary stays in cache (and below the allocator's mmap threshold)
    step = max(1, _SCATTER_PAIRS * 32 // max(1, out.shape[1]))
    src = feat_pix if feat_pix.dtype == out.dtype else feat_pix.to(out.dtype)
    n = pairs.vox.numel()
    for a in range(0, n, step):
        b = min(n, a + step)
        out.index_add_(0, pairs.vox[a:b], src.index_select(0, pairs.pix[a:b]))


def _gather_grad(grad_features: Tensor, grad_pix: Optional[Tensor], grad_out: Tensor, pairs: _Pairs) -> None:
    """Adjoint of :func:`_scatter_features`: accumulates ``d<out, grad_out>/d features``.

    nearest: ``grad_pix[pix] += grad_out[vox]``; bilinear: the adjoint of
    ``grid_sample`` per frame, added into ``grad_features`` (T, C, h, w).
    """
    g = grad_out.index_select(0, pairs.vox)
    if pairs.pix is not None:
        grad_pix.index_add_(0, pairs.pix, g.to(grad_pix.dtype))
        return
    for f, a, b in pairs.segments:
        with torch.enable_grad(), _no_autocast(grad_features.device):
            ft = torch.zeros((1,) + tuple(grad_features.shape[1:]), dtype=grad_features.dtype, device=grad_features.device)
            ft.requires_grad_(True)
            uv = pairs.uv[a:b].to(ft.dtype)[None, None]
            s = F.grid_sample(ft, uv, mode="bilinear", padding_mode="border", align_corners=True)
            (gf,) = torch.autograd.grad(s, ft, g[a:b].t().to(ft.dtype)[None, :, None, :])
        grad_features[f] += gf[0]


def feature_pixels(features: Tensor) -> Tensor:
    """(T, C, h, w) -> (T*h*w, C) contiguous (pixel-major): row :func:`~atlas.geometry.projection.pixel_index`."""
    T, C, h, w = features.shape
    return features.permute(0, 2, 3, 1).reshape(T * h * w, C)


_feature_pixels = feature_pixels  # the former private name


class _BackprojectFunction(torch.autograd.Function):
    """``out = base + B(features)`` with B the (linear) back-projection; backward recomputes pairs."""

    @staticmethod
    def forward(ctx, features, base, intrinsics, cam_to_world, grid, sampling, chunk_frames, max_pairs, count):
        _, _, h, w = features.shape
        out = base.clone()
        feat_pix = feature_pixels(features).to(base.dtype) if sampling == "nearest" else None
        for pairs in _iter_pairs(intrinsics, cam_to_world, h, w, grid, sampling, features.device, chunk_frames, max_pairs):
            _scatter_features(out, features, feat_pix, pairs)
            if count is not None:
                count.index_add_(0, pairs.vox, torch.ones(pairs.vox.numel(), dtype=count.dtype, device=count.device))
        ctx.meta = (features.shape, features.dtype, grid, sampling, chunk_frames, max_pairs)
        ctx.save_for_backward(intrinsics, cam_to_world)
        return out

    @staticmethod
    def backward(ctx, grad_out):
        intrinsics, cam_to_world = ctx.saved_tensors
        (T, C, h, w), dtype, grid, sampling, chunk_frames, max_pairs = ctx.meta
        grad_features = None
        if ctx.needs_input_grad[0]:
            grad_out_c = grad_out.contiguous()
            dev, gdt = grad_out_c.device, grad_out_c.dtype
            nearest = sampling == "nearest"
            grad_pix = torch.zeros(T * h * w, C, dtype=gdt, device=dev) if nearest else None
            grad_f = None if nearest else torch.zeros(T, C, h, w, dtype=gdt, device=dev)
            for pairs in _iter_pairs(intrinsics, cam_to_world, h, w, grid, sampling, dev, chunk_frames, max_pairs):
                _gather_grad(grad_f, grad_pix, grad_out_c, pairs)
            if nearest:
                grad_f = grad_pix.view(T, h, w, C).permute(0, 3, 1, 2)
            grad_features = grad_f.to(dtype)
        grad_base = grad_out if ctx.needs_input_grad[1] else None
        return grad_features, grad_base, None, None, None, None, None, None, None


def backproject_accumulate(
    features: Tensor,
    intrinsics: Tensor,
    cam_to_world: Tensor,
    grid: VoxelGrid,
    feature_sum: Optional[Tensor] = None,
    count: Optional[Tensor] = None,
    sampling: str = "nearest",
    chunk_frames: int = 16,
    max_elements: int = 1 << 24,
) -> Tuple[Tensor, Tensor]:
    """Add the back-projection of ``T`` feature maps to a running sum and count.

    Args:
        features: ``(T, C, h, w)`` feature maps (any float dtype).
        intrinsics: ``(T, 3, 3)`` K of the *feature map* (image K scaled by 1/stride).
        cam_to_world: ``(T, 4, 4)`` OpenCV camera to world, metres.
        grid: the voxel grid (voxel centre = origin + size * ijk, world metres).
        feature_sum: ``(C, X, Y, Z)`` running sum, or None to start at 0 (float32,
            channels-last storage, see :func:`new_feature_sum`).
        count: ``(1, X, Y, Z)`` running number of frames that saw each voxel, or
            None to start at 0 (float32).
        sampling: ``"nearest"`` or ``"bilinear"``.
        chunk_frames: frames whose (voxel, pixel) pairs are gathered in one batch.
        max_elements: cap on ``pairs * C`` values gathered at once (temporary memory).

    Returns:
        ``(feature_sum, count)``. The mean volume is ``feature_sum / count.clamp(min=1)``.

    Autograd: when grad mode is on and ``features`` (or ``feature_sum``)
    requires grad, ``feature_sum`` is returned out of place and is
    differentiable w.r.t. ``features``; otherwise (e.g. under
    :func:`torch.no_grad`) both tensors are updated IN PLACE and returned, and no
    autograd state is kept. ``count`` is never differentiable and is always
    updated in place when given. A given ``feature_sum`` that is not
    channels-last is still correct but slower (it is copied).
    """
    if sampling not in SAMPLINGS:
        raise ValueError(f"sampling must be one of {SAMPLINGS}, got {sampling!r}")
    if features.dim() != 4:
        raise ValueError(f"features must be (T, C, h, w), got shape {tuple(features.shape)}")
    T, C, h, w = features.shape
    device = features.device
    intrinsics = torch.as_tensor(intrinsics, device=device).reshape(-1, 3, 3).to(torch.float64)
    cam_to_world = torch.as_tensor(cam_to_world, device=device).reshape(-1, 4, 4).to(torch.float64)
    if intrinsics.shape[0] != T or cam_to_world.shape[0] != T:
        raise ValueError(
            f"backproject_accumulate: {T} feature maps but {intrinsics.shape[0]} intrinsics and "
            f"{cam_to_world.shape[0]} poses"
        )
    X, Y, Z = grid.dims
    N = X * Y * Z
    if feature_sum is None:
        feature_sum = new_feature_sum(C, grid, device=device)
    if tuple(feature_sum.shape) != (C, X, Y, Z):
        raise ValueError(f"feature_sum must be {(C, X, Y, Z)}, got {tuple(feature_sum.shape)}")
    if count is None:
        count = torch.zeros((1, X, Y, Z), device=device, dtype=torch.float32)
    if tuple(count.shape) != (1, X, Y, Z):
        raise ValueError(f"count must be {(1, X, Y, Z)}, got {tuple(count.shape)}")
    count_flat = count.view(N) if count.is_contiguous() else None
    max_pairs = max(1, int(max_elements) // max(C, 1))

    need_grad = torch.is_grad_enabled() and (features.requires_grad or feature_sum.requires_grad)
    flat = feature_sum.permute(1, 2, 3, 0)
    if need_grad:
        base = flat.reshape(N, C)
        cnt = count_flat if count_flat is not None else torch.zeros(N, device=device, dtype=count.dtype)
        out = _BackprojectFunction.apply(
            features, base, intrinsics, cam_to_world, grid, sampling, chunk_frames, max_pairs, cnt
        )
        if count_flat is None:
            count += cnt.view(1, X, Y, Z)
        return out.view(X, Y, Z, C).permute(3, 0, 1, 2), count

    with torch.no_grad():
        in_place = flat.is_contiguous()
        out = flat.view(N, C) if in_place else flat.reshape(N, C).clone()
        cnt = count_flat if count_flat is not None else torch.zeros(N, device=device, dtype=count.dtype)
        feats = features.detach()
        feat_pix = feature_pixels(feats).to(out.dtype) if sampling == "nearest" else None
        cpu_nearest = sampling == "nearest" and _USE_COLUMNS and device.type == "cpu"
        if cpu_nearest and _USE_NATIVE and _accumulate_nearest_native(
                out, cnt, feat_pix.contiguous(), intrinsics, cam_to_world, h, w, grid):
            pass
        elif cpu_nearest and _USE_RUNS:
            _accumulate_nearest_runs(out, cnt, feat_pix.contiguous(), intrinsics, cam_to_world, h, w, grid)
        else:
            for pairs in _iter_pairs(intrinsics, cam_to_world, h, w, grid, sampling, device, chunk_frames, max_pairs):
                _scatter_features(out, feats, feat_pix, pairs)
                cnt.index_add_(0, pairs.vox, torch.ones(pairs.vox.numel(), dtype=cnt.dtype, device=device))
        if not in_place:
            feature_sum.copy_(out.view(X, Y, Z, C).permute(3, 0, 1, 2))
        if count_flat is None:
            count += cnt.view(1, X, Y, Z)
    return feature_sum, count
