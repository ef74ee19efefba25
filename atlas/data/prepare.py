"""Ground-truth volumes of a scene (SPEC §4): fused TSDF and per-voxel labels at several scales.

For a scene folder in ScanNet's export layout (:class:`~atlas.data.scene.SceneFolder`):

* :func:`scene_grid` fits an axis-aligned grid to the observed region (points
  back-projected from valid depth <= ``max_depth_m`` of all frames, and the
  camera centres) plus a margin. Its origin is a multiple of the coarsest
  voxel size; its dims are divisible by 8 (and by the coarsest factor) at the
  finest scale.
* :func:`prepare_scene_gt` fuses all valid depth frames at each voxel size
  (truncation ``trunc_vox`` voxels of that scale, depth beyond ``max_depth_m``
  ignored; :func:`atlas.geometry.fusion.fuse_depth_tsdf`) and labels every
  voxel with ``|tsdf| < 1`` by the NYU40 label of the nearest labelled GT-mesh
  surface point within ``label_radius_m`` (a TRUE Euclidean distance, 5 cm by
  default; 0 = unlabelled).

Files (all written atomically)::

    gt/tsdf_XX.npz   tsdf (X,Y,Z) float16 in [-1, 1] (negative in front of the surface,
                     1 = never observed), labels (X,Y,Z) uint8 NYU40 (absent without a
                     labelled GT mesh), origin_m (3,) float64 (centre of voxel (0,0,0), metres),
                     voxel_size_m, dims (3,) int64, and the parameters trunc_vox,
                     max_depth_m, margin_m, origin_quantum_m, label_radius_m,
                     num_frames, frame_stride, version, and source_hash (str: what
                     the volume was fused from, :func:`gt_source_hash`)
    scene.json       index of the scene, written last (frames, invalid-pose count,
                     image sizes, intrinsics, available GT voxel sizes, GT grid,
                     gt_source_hash when every GT file records the same one)

Stale ground truth: when the poses or intrinsics change after the GT was
fused (e.g. ``python -m atlas.data.check fix=gravity``), the recorded
``source_hash`` no longer matches: :func:`prepare_scene_gt` fuses such files
again and :func:`load_scene_gt` raises a DataError saying how to rebuild
them. Files written before the hash existed carry none and are used as they are.

World frame: metric, Z up; poses camera-to-world, OpenCV camera.
"""

from __future__ import annotations

import hashlib
import inspect
import json
import sys
import weakref
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
import torch

from atlas.runtime.cli import print_error, tool_args
from atlas.geometry.fitting import depth_bounds, grid_from_bounds
from atlas.geometry.fusion import fuse_depth_tsdf
from atlas.geometry.grid import LEGACY_GRID_KEYS, GridSchemaError, VoxelGrid, grid_from_arrays, grid_to_arrays, scale_key
from atlas.geometry.points import backproject_depth  # noqa: F401  (importable from here, as before)
from atlas.runtime.io import DataError, PathLike, read_ply, save_npz_atomic, write_json_atomic
from atlas.data.scene import SceneFolder

GT_VERSION = 1
#: largest |tsdf| stored for a voxel inside the truncation band (float16 would round 0.9999 to 1 = "unobserved")
_MAX_OBSERVED_F16 = float(np.float16(1.0) - np.float16(2.0 ** -11))


def _as_scene(scene: Union[SceneFolder, PathLike]) -> SceneFolder:
    return scene if isinstance(scene, SceneFolder) else SceneFolder(scene)


def _gt_path(scene_dir: Path, voxel_size_m: float) -> Path:
    return Path(scene_dir) / "gt" / f"{scale_key('tsdf', voxel_size_m)}.npz"


def gt_source_hash(scene: Union[SceneFolder, PathLike], frame_stride: int = 1) -> str:
    """What a GT volume is fused from, as a hex SHA-256: the fused frames' ids and poses and the depth and
    colour intrinsics (float64, rounded to 1e-9 so that re-writing the same numbers gives the same hash).

    The frames are ``scene.frame_ids[::frame_stride]``, those :func:`prepare_scene_gt` fuses.
    """
    scene = _as_scene(scene)
    ids = scene.frame_ids[:: max(1, int(frame_stride))]

    def canon(a: np.ndarray) -> bytes:
        return (np.round(np.asarray(a, np.float64), 9) + 0.0).astype("<f8").tobytes()  # + 0.0: no -0.0

    h = hashlib.sha256(b"atlas gt source v1\n")
    h.update(np.asarray(ids, "<i8").tobytes())
    h.update(canon(np.stack([scene.read_pose(i) for i in ids])))
    h.update(canon(scene.intrinsics_depth))
    h.update(canon(scene.intrinsics_color))
    return h.hexdigest()


def _stored_hash(path: Path) -> Optional[str]:
    """The ``source_hash`` of an existing GT file; None when it is missing, unreadable or has none."""
    try:
        with np.load(path, allow_pickle=False) as f:
            return str(f["source_hash"].item()) if "source_hash" in f.files else None
    except Exception:
        return None


def stale_gt_message(scene_dir: PathLike, path: PathLike) -> str:
    """The error for a GT file whose recorded source hash differs from the scene's current poses / intrinsics."""
    return (f"{scene_dir}: stale ground truth {Path(path).name}: it was fused from other poses or intrinsics than the "
            "scene has now (changed since, e.g. by `python -m atlas.data.check fix=...`), so it no longer lines up "
            f"with the cameras; rebuild it: python -m atlas.data.prepare {scene_dir} overwrite=true")


# ---------------------------------------------------------------------------
# grid
# ---------------------------------------------------------------------------
def observed_bounds(scene: SceneFolder, max_depth_m: float = 3.0, pixel_stride: int = 4, frame_stride: int = 1,
                    depths: Optional[Dict[int, np.ndarray]] = None) -> Tuple[np.ndarray, np.ndarray]:
    """Axis-aligned bounds (lo, hi), metres, of the observed points (subsampled) and camera centres.

    The scene's frames (every ``frame_stride``-th) fed to :func:`atlas.geometry.fitting.depth_bounds`;
    ``depths``: depth maps already read, by frame id.
    """
    K = scene.intrinsics_depth

    def frames():
        for fid in scene.frame_ids[:: max(1, int(frame_stride))]:
            pose = scene.read_pose(fid)
            yield (depths[fid] if depths is not None and fid in depths else scene.read_depth(fid)), K, pose

    return depth_bounds(frames(), max_depth_m, pixel_stride)


def scene_grid(scene: Union[SceneFolder, PathLike], voxel_size_m: float, coarsest_factor: int = 1, margin_m: float = 0.25,
               max_depth_m: float = 3.0, pixel_stride: int = 4, frame_stride: int = 1) -> VoxelGrid:
    """Axis-aligned grid at ``voxel_size_m`` covering a scene's observed region plus ``margin_m``.

    Observed region: the camera centres and the points back-projected from the
    valid depth (0 < d <= ``max_depth_m``) of all frames (every
    ``frame_stride``-th frame, every ``pixel_stride``-th pixel). The origin is
    a multiple of ``voxel_size_m * coarsest_factor``, dims are divisible by 8
    and by ``coarsest_factor`` (see :func:`grid_from_bounds`).
    """
    scene = _as_scene(scene)
    lo, hi = observed_bounds(scene, max_depth_m, pixel_stride, frame_stride)
    return grid_from_bounds(lo, hi, voxel_size_m, coarsest_factor, margin_m)


# ---------------------------------------------------------------------------
# labels
# ---------------------------------------------------------------------------
def label_points(points_m: np.ndarray, vertices: np.ndarray, faces: Optional[np.ndarray], vertex_labels: np.ndarray,
                 radius_m: float = 0.05) -> np.ndarray:
    """Label of the nearest labelled surface point within ``radius_m`` (true Euclidean distance).

    Args:
        points_m: (N, 3) query points, metres.
        vertices: (V, 3) GT mesh vertices, metres.
        faces: (F, 3) triangles, or None / empty to use the vertices as points.
        vertex_labels: (V,) labels, 0 = unlabelled.
        radius_m: largest distance (metres, not squared) at which a label is given.

    Returns:
        (N,) int64 labels, 0 where no labelled surface lies within ``radius_m``.
        With faces, distances are to the triangles that have a labelled vertex,
        and the label is that of the triangle's labelled vertex nearest to the
        closest point; without, to the labelled vertices.
    """
    points_m = np.asarray(points_m, np.float64).reshape(-1, 3)
    vertex_labels = np.asarray(vertex_labels).reshape(-1).astype(np.int64)
    out = np.zeros(len(points_m), np.int64)
    if len(points_m) == 0:
        return out
    vertices = np.asarray(vertices, np.float64).reshape(-1, 3)
    labelled = vertex_labels > 0
    faces = None if faces is None else np.asarray(faces, np.int64).reshape(-1, 3)
    if faces is not None and len(faces):
        fl = labelled[faces]  # (F, 3)
        keep = fl.any(1)
        faces = faces[keep]
        fl = fl[keep]
    if faces is None or len(faces) == 0:
        from scipy.spatial import cKDTree

        idx = np.nonzero(labelled)[0]
        if len(idx) == 0:
            return out
        dist, nn = cKDTree(vertices[idx]).query(points_m, k=1, distance_upper_bound=radius_m)
        hit = np.isfinite(dist) & (dist <= radius_m)
        out[hit] = vertex_labels[idx[nn[hit]]]
        return out

    import open3d as o3d

    # local coordinates keep float32 precise for scenes far from the origin
    centre = vertices.mean(0)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(vertices - centre, np.float32)),
                        o3d.core.Tensor(np.ascontiguousarray(faces, np.uint32)))
    q = np.ascontiguousarray(points_m - centre, np.float32)
    ans = scene.compute_closest_points(o3d.core.Tensor(q))
    closest = ans["points"].numpy().astype(np.float64)
    prim = ans["primitive_ids"].numpy().astype(np.int64)
    dist = np.linalg.norm(closest - (points_m - centre), axis=1)
    hit = dist <= radius_m
    if not hit.any():
        return out
    tri = faces[prim[hit]]  # (M, 3)
    dv = np.linalg.norm(vertices[tri] - centre - closest[hit][:, None, :], axis=2)  # (M, 3)
    dv[~fl[prim[hit]]] = np.inf  # only labelled corners
    best = tri[np.arange(len(tri)), np.argmin(dv, axis=1)]
    out[hit] = vertex_labels[best]
    return out


# ---------------------------------------------------------------------------
# ground truth
# ---------------------------------------------------------------------------
def _gt_params(voxel_size_m: float, trunc_vox: float, max_depth_m: float, margin_m: float, origin_quantum_m: float,
               label_radius_m: float, num_frames: int, frame_stride: int) -> Dict[str, float]:
    return {
        "voxel_size_m": float(voxel_size_m),
        "trunc_vox": float(trunc_vox),
        "max_depth_m": float(max_depth_m),
        "margin_m": float(margin_m),
        "origin_quantum_m": float(origin_quantum_m),
        "label_radius_m": float(label_radius_m),
        "num_frames": int(num_frames),
        "frame_stride": int(frame_stride),
        "version": GT_VERSION,
    }


def _stored_params(path: Path, keys: Sequence[str]) -> Optional[Dict[str, float]]:
    """The scalar parameters of an existing GT file, or None if it is missing or unreadable."""
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as f:
            files = set(f.files)
            if not {"tsdf", "dims"} <= files or not ({"origin_m", LEGACY_GRID_KEYS["origin_m"]} & files):
                return None
            return {k: f[k].item() for k in keys if k in f.files}
    except Exception:
        return None


def _params_equal(a: Dict[str, float], b: Optional[Dict[str, float]]) -> bool:
    if b is None or set(a) != set(b):
        return False
    return all(abs(float(a[k]) - float(b[k])) <= 1e-9 * max(1.0, abs(float(a[k]))) for k in a)


def _coarsest_factor(sizes: Sequence[float], origin_quantum_m: float) -> Tuple[float, int]:
    finest = min(sizes)
    factors = []
    for s in sizes:
        f = s / finest
        if abs(f - round(f)) > 1e-6:
            raise ValueError(f"voxel sizes {list(sizes)} must be integer multiples of the finest ({finest})")
        factors.append(int(round(f)))
    factor = max(factors)
    fq = origin_quantum_m / finest
    if origin_quantum_m > 0 and abs(fq - round(fq)) < 1e-6 and round(fq) >= factor:
        factor = int(round(fq))  # origin on a fixed lattice, independent of the set of sizes asked for
    return finest, factor


def _fuse_all(scene: SceneFolder, frame_ids: Sequence[int], cache: Optional[Dict[int, np.ndarray]], K: np.ndarray,
              grids: Dict[float, VoxelGrid], todo: Sequence[float], trunc_vox: float, max_depth_m: float,
              chunk_frames: int):
    """Fuse the frames in chunks; per size the weighted TSDF sum and the weight (float64 tensors, (X,Y,Z))."""
    sums = {s: torch.zeros(grids[s].dims, dtype=torch.float64) for s in todo}
    weights = {s: torch.zeros(grids[s].dims, dtype=torch.float64) for s in todo}
    step = max(1, int(chunk_frames))
    for c0 in range(0, len(frame_ids), step):
        ids = frame_ids[c0 : c0 + step]
        depths = torch.from_numpy(np.stack([cache[i] if cache is not None else scene.read_depth(i) for i in ids]))
        Ks = torch.from_numpy(np.broadcast_to(K, (len(ids), 3, 3)).copy())
        poses = torch.from_numpy(np.stack([scene.read_pose(i) for i in ids]))
        for s in todo:
            t, w = fuse_depth_tsdf(depths, Ks, poses, grids[s], trunc_vox=trunc_vox, max_depth_m=max_depth_m)
            w = w.double()
            sums[s] += t.double() * w
            weights[s] += w
    return sums, weights


def prepare_scene_gt(
    scene_dir: PathLike,
    voxel_sizes_m: Sequence[float],
    trunc_vox: float = 3.0,
    max_depth_m: float = 3.0,
    margin_m: float = 0.25,
    origin_quantum_m: float = 0.32,
    label_radius_m: float = 0.05,
    frame_stride: int = 1,
    chunk_frames: int = 64,
    overwrite: bool = False,
    extra_index: Optional[Dict[str, Any]] = None,
    verbose: bool = False,
    num_threads: Optional[int] = 1,
    gt_mesh: Optional[Dict[str, np.ndarray]] = None,
) -> Dict[str, Any]:
    """Fuse a scene's GT TSDF and labels at each voxel size and write ``gt/tsdf_XX.npz`` + ``scene.json``.

    Args:
        scene_dir: scene folder (ScanNet export layout).
        voxel_sizes_m: voxel sizes, metres, integer multiples of the smallest (e.g. [0.04, 0.08, 0.16]).
        trunc_vox: truncation in voxels of each scale (3 -> 12 / 24 / 48 cm at 4 / 8 / 16 cm).
        max_depth_m: depth beyond this is ignored (fusion and grid fitting).
        margin_m: margin around the observed region, metres.
        origin_quantum_m: the grid origin is a multiple of this (when it is a multiple of the
            finest voxel size and at least the coarsest), so every scale of every call shares
            one origin; otherwise a multiple of the coarsest voxel size.
        label_radius_m: labels come from labelled GT-mesh surface within this true distance.
        frame_stride: fuse every ``frame_stride``-th valid frame.
        chunk_frames: depth maps fused per call of the fusion (bounds memory; the running
            average of chunks is exact).
        overwrite: recompute even when files with the same parameters exist.
        extra_index: extra entries for ``scene.json``.
        gt_mesh: the labelled GT mesh already in memory (``vertices`` (V,3) metres, ``faces``
            (F,3), ``label`` (V,)); default: read ``scene.gt_mesh_path``.
        num_threads: torch intra-op threads during fusion (restored afterwards); 1 by
            default because 2 threads were several times slower than 1 on a shared
            2-core machine (SPEC §11); None leaves torch's setting alone.

    Returns:
        ``{"scene": name, "files": {voxel size: path}, "computed": [voxel sizes computed],
        "grids": {voxel size: VoxelGrid dict}, "has_labels": bool}``.
    """
    scene_dir = Path(scene_dir)
    sizes = sorted({round(float(v), 9) for v in voxel_sizes_m})
    if not sizes:
        raise ValueError("prepare_scene_gt: no voxel sizes given")
    if any(s <= 0 for s in sizes):
        raise ValueError(f"prepare_scene_gt: voxel sizes must be positive, got {sizes}")
    scene = SceneFolder(scene_dir)
    frame_ids = scene.frame_ids[:: max(1, int(frame_stride))]
    finest, factor = _coarsest_factor(sizes, origin_quantum_m)
    params = {s: _gt_params(s, trunc_vox, max_depth_m, margin_m, origin_quantum_m, label_radius_m, len(frame_ids), frame_stride)
              for s in sizes}
    source = gt_source_hash(scene, frame_stride)
    # redone: other parameters, or a recorded source hash that is not the current one (files without one are kept)
    todo = [s for s in sizes if overwrite or not _params_equal(params[s], _stored_params(_gt_path(scene_dir, s), list(params[s])))
            or _stored_hash(_gt_path(scene_dir, s)) not in (None, source)]
    result: Dict[str, Any] = {"scene": scene.name, "files": {s: str(_gt_path(scene_dir, s)) for s in sizes}, "computed": todo}
    if todo:
        K = scene.intrinsics_depth
        # keep all depth maps in memory when they fit in ~1 GB, else read them twice
        W, H = scene.depth_size
        cache: Optional[Dict[int, np.ndarray]] = {} if len(frame_ids) * W * H * 4 <= (1 << 30) else None
        if cache is not None:
            for fid in frame_ids:
                cache[fid] = scene.read_depth(fid)
        lo, hi = observed_bounds(scene, max_depth_m, 4, frame_stride, depths=cache)
        fine = grid_from_bounds(lo, hi, finest, factor, margin_m)
        grids = {s: fine.downsample(int(round(s / finest))) for s in todo}
        old_threads = torch.get_num_threads()
        if num_threads is not None:
            torch.set_num_threads(int(num_threads))
        try:
            sums, weights = _fuse_all(scene, frame_ids, cache, K, grids, todo, trunc_vox, max_depth_m, chunk_frames)
        finally:
            torch.set_num_threads(old_threads)
        del cache
        mesh_path = scene.gt_mesh_path
        mesh = gt_mesh
        if mesh is None and mesh_path is not None:
            mesh = read_ply(mesh_path)
            if "label" not in mesh:
                mesh = None
        for s in todo:
            g = grids[s]
            w = weights[s]
            tsdf = torch.where(w > 0, sums[s] / w.clamp(min=1), torch.ones_like(w)).float().numpy()
            near = np.abs(tsdf) < 1  # observed, within the truncation band
            # float16 would round values just inside (-1, 1) to +-1: keep them inside
            stored = np.where(near, np.clip(tsdf, -_MAX_OBSERVED_F16, _MAX_OBSERVED_F16), tsdf).astype(np.float16)
            arrays: Dict[str, Any] = {
                "tsdf": stored,
                **grid_to_arrays(VoxelGrid(g.origin_m, s, g.dims)),  # the one grid schema (voxel size as requested)
                **{k: np.asarray(v) for k, v in params[s].items()},
                "source_hash": np.asarray(source),
            }
            if mesh is not None:
                ijk = np.argwhere(near)
                lab = label_points(g.voxel_to_world(ijk), mesh["vertices"], mesh["faces"], mesh["label"], label_radius_m)
                if lab.max(initial=0) > 255:
                    raise DataError(f"{mesh_path}: labels above 255 ({lab.max()}) do not fit the uint8 label volume")
                labels = np.zeros(g.dims, np.uint8)
                labels[near] = lab.astype(np.uint8)
                arrays["labels"] = labels
            save_npz_atomic(_gt_path(scene_dir, s), arrays)
            if verbose:
                print(f"{scene.name}: {scale_key('tsdf', s)} dims {g.dims} origin {g.origin_m}", file=sys.stderr)
    grids_out = {}
    has_labels = False
    hashes = set()
    for s in sizes:
        with np.load(_gt_path(scene_dir, s), allow_pickle=False) as f:
            stored_grid = grid_from_arrays({k: f[k] for k in (*LEGACY_GRID_KEYS, *LEGACY_GRID_KEYS.values(), "dims")
                                            if k in f.files})
            grids_out[s] = VoxelGrid(stored_grid.origin_m, s, stored_grid.dims).to_dict()
            has_labels = has_labels or "labels" in f.files
            hashes.add(str(f["source_hash"].item()) if "source_hash" in f.files else None)
    result["grids"] = grids_out
    result["has_labels"] = has_labels
    extra = {**(extra_index or {}), "gt_grid": grids_out[sizes[0]], "gt_params": {
        "trunc_vox": float(trunc_vox), "max_depth_m": float(max_depth_m), "margin_m": float(margin_m),
        "origin_quantum_m": float(origin_quantum_m), "label_radius_m": float(label_radius_m), "frame_stride": int(frame_stride)}}
    if hashes == {source}:
        extra["gt_source_hash"] = source
    write_scene_index(scene_dir, scene=scene, extra=extra, drop=() if hashes == {source} else ("gt_source_hash",))
    return result


def available_gt_sizes(scene_dir: PathLike) -> List[float]:
    """Voxel sizes (metres, ascending) of the ``gt/tsdf_XX.npz`` files of a scene."""
    out = []
    gt = Path(scene_dir) / "gt"
    if gt.is_dir():
        for p in gt.glob("tsdf_*.npz"):
            params = _stored_params(p, ["voxel_size_m"])
            if params and "voxel_size_m" in params:
                out.append(round(float(params["voxel_size_m"]), 9))
    return sorted(out)


def write_scene_index(scene_dir: PathLike, scene: Optional[SceneFolder] = None, extra: Optional[Dict[str, Any]] = None,
                      drop: Sequence[str] = ()) -> Dict[str, Any]:
    """Write ``scene.json`` atomically (keeping unknown entries of an existing one except those in ``drop``) and return it.

    Entries: name, num_frames, frame_ids (valid frames), num_invalid_poses,
    color_size / depth_size ([width, height] pixels), intrinsics_color /
    intrinsics_depth (3x3), gt_mesh (file name or null), gt_voxel_sizes_m
    (sizes with a GT file), plus ``extra``.
    """
    scene_dir = Path(scene_dir)
    scene = scene if scene is not None else SceneFolder(scene_dir)
    old: Dict[str, Any] = {}
    try:
        old = json.loads((scene_dir / "scene.json").read_text())
    except (OSError, ValueError):
        old = {}
    for key in drop:
        old.pop(key, None)
    mesh = scene.gt_mesh_path
    index = {
        **old,
        "name": scene.name,
        "num_frames": len(scene.frame_ids),
        "frame_ids": [int(i) for i in scene.frame_ids],
        "num_invalid_poses": int(scene.num_invalid_poses),
        "color_size": list(scene.color_size),
        "depth_size": list(scene.depth_size),
        "intrinsics_color": np.round(scene.intrinsics_color, 6).tolist(),
        "intrinsics_depth": np.round(scene.intrinsics_depth, 6).tolist(),
        "gt_mesh": mesh.name if mesh is not None else None,
        "gt_voxel_sizes_m": available_gt_sizes(scene_dir),
        **(extra or {}),
    }
    write_json_atomic(scene_dir / "scene.json", index)
    return index


#: the arrays of a GT file that load_scene_gt reads: the volumes, the grid (new and old key names), the source check
_GT_READ_KEYS = frozenset(("tsdf", "labels", "dims", "source_hash", "frame_stride", *LEGACY_GRID_KEYS,
                           *LEGACY_GRID_KEYS.values()))
#: SceneFolder -> {frame_stride: gt_source_hash}: a folder's poses are read once, at its construction, so their
#: hash is one per folder object and stride (the GT files of several voxel sizes check the same one)
_SOURCE_HASHES: "weakref.WeakKeyDictionary[SceneFolder, Dict[int, str]]" = weakref.WeakKeyDictionary()


def _scene_source_hash(scene: SceneFolder, stride: int) -> str:
    known = _SOURCE_HASHES.setdefault(scene, {})
    if stride not in known:
        known[stride] = gt_source_hash(scene, stride)
    return known[stride]


def load_scene_gt(scene_dir: Union[SceneFolder, PathLike], voxel_size_m: float
                  ) -> Tuple[VoxelGrid, np.ndarray, Optional[np.ndarray]]:
    """Read ``gt/tsdf_XX.npz``: ``(grid, tsdf (X,Y,Z) float32 in [-1, 1], labels (X,Y,Z) uint8 or None)``.

    ``tsdf`` is negative in front of surfaces, 1 where unobserved; ``labels``
    holds NYU40 ids (0 = unlabelled) and is None when the scene had no
    labelled GT mesh. Raises DataError when the file is missing or inconsistent,
    or stale: its recorded ``source_hash`` differs from the scene's current poses
    and intrinsics (:func:`gt_source_hash`; files without one are not checked).
    ``scene_dir``: the scene folder, or a :class:`SceneFolder` already read (its poses are then
    hashed as read, instead of reading every pose file again).
    """
    scene = scene_dir if isinstance(scene_dir, SceneFolder) else None
    scene_dir = scene.path if scene is not None else Path(scene_dir)
    path = _gt_path(scene_dir, voxel_size_m)
    if not path.is_file():
        raise DataError(f"{path}: ground truth not prepared (run atlas.data.prepare.prepare_scene_gt)")
    data = {}
    try:  # only the arrays read below (a file holds a dozen; each costs a zip member's header and inflate)
        with np.load(path, allow_pickle=False) as f:
            data = {k: f[k] for k in f.files if k in _GT_READ_KEYS}
    except Exception as err:
        raise DataError(f"{path}: not a readable .npz file ({type(err).__name__}: {err})") from err
    for key in ("tsdf", "dims"):
        if key not in data:
            raise DataError(f"{path}: missing array {key!r}")
    try:  # the one grid schema; files with the keys of predictions written before are read too
        grid = grid_from_arrays(data)
    except GridSchemaError as err:
        raise DataError(f"{path}: {err}") from err
    tsdf = data["tsdf"].astype(np.float32)
    if tuple(tsdf.shape) != grid.dims:
        raise DataError(f"{path}: tsdf shape {tsdf.shape} does not match dims {grid.dims}")
    labels = data.get("labels")
    if labels is not None and tuple(labels.shape) != grid.dims:
        raise DataError(f"{path}: labels shape {labels.shape} does not match dims {grid.dims}")
    if "source_hash" in data:
        stride = int(data["frame_stride"].item()) if "frame_stride" in data else 1
        try:
            current = _scene_source_hash(scene, stride) if scene is not None else gt_source_hash(scene_dir, stride)
        except DataError as err:
            raise DataError(f"{path}: cannot tell whether the ground truth is current: {err}") from err
        if str(data["source_hash"].item()) != current:
            raise DataError(stale_gt_message(scene_dir, path))
    return grid, tsdf, labels


#: the command line's options and their types (defaults from :func:`prepare_scene_gt`)
CLI_TYPES: Dict[str, Any] = {
    "voxel_sizes_m": List[float], "trunc_vox": float, "max_depth_m": float, "margin_m": float,
    "origin_quantum_m": float, "label_radius_m": float, "frame_stride": int, "chunk_frames": int, "overwrite": bool,
}
#: voxel sizes the command line prepares when none are given
CLI_VOXEL_SIZES_M = [0.04, 0.08, 0.16]


def parse_args(argv: Optional[Sequence[str]] = None) -> Dict[str, Any]:
    """The command line's scene folders (``scene_dirs``) and options, defaults from :func:`prepare_scene_gt`."""
    params = inspect.signature(prepare_scene_gt).parameters
    defaults = {k: CLI_VOXEL_SIZES_M if k == "voxel_sizes_m" else params[k].default for k in CLI_TYPES}
    return tool_args(argv, defaults, main.__doc__ or "", positional="scene_dirs", types=CLI_TYPES)


def main(argv: Optional[Sequence[str]] = None) -> int:
    """usage: python -m atlas.data.prepare SCENE_DIR... [voxel_sizes_m=0.04,0.08,0.16] [trunc_vox=3]
    [max_depth_m=3] [margin_m=0.25] [origin_quantum_m=0.32] [label_radius_m=0.05] [frame_stride=1]
    [chunk_frames=64] [overwrite=false]

    Returns the exit status: 0 done (or the usage printed), 1 bad data, 2 bad arguments."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv:  # nothing to do: the usage
        print(main.__doc__)
        return 0
    try:
        kw = parse_args(argv)
    except SystemExit as stop:  # --help, or a bad argument (its error line is printed)
        return int(stop.code or 0)
    dirs = kw.pop("scene_dirs")
    sizes = kw.pop("voxel_sizes_m")
    try:
        for d in dirs:
            r = prepare_scene_gt(d, sizes, verbose=True, **kw)
            print(f"{d}: computed {r['computed']}, files {sorted(r['files'].values())}")
    except DataError as err:
        print_error(err)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
