"""Evaluate a reconstruction of one scene against its ground truth, under any protocol.

The protocols (``atlas``, ``atlas_fixed``, ``occlusion_mask``) and the point
modes are described in :mod:`atlas.evaluation.protocols`. For every protocol:

* TSDF L1: the predicted TSDF resampled (trilinear) onto the scene's ground
  truth grid of the same voxel size, mean ``|t - t*|`` over voxels with t* < 1.
* Mesh: Acc = mean distance pred -> GT, Comp = GT -> pred, Prec / Recall =
  fractions under ``threshold_m`` in those two directions, F = their harmonic
  mean (:func:`~atlas.evaluation.metrics.mesh_metrics`).
* Depth (2D, :mod:`atlas.evaluation.depth_metrics`): the predicted mesh,
  untrimmed, rendered at every GT pose with the depth camera's intrinsics.
* Semantics (:mod:`atlas.evaluation.semantic`), when the prediction has
  vertex labels and the scene a labelled GT mesh: scored on the GT vertices that
  the frames' true depth saw (:meth:`SceneEvaluator.seen_gt_vertices`), as a
  ScanNet GT mesh, fused from its capture, holds only those.

The ground-truth surface is the scene's GT mesh (``<scene>_vh_clean_2[.labels].ply``,
``gt_surface="mesh"``; ``"auto"`` picks it when the scene has one) or the
true depth maps back-projected up to ``max_depth_m`` (``gt_surface="depth"``).
Semantic scores need the labelled GT mesh.
Every frame of the scene is used (``frame_step`` thins them for speed);
rendering and re-fusion stream the frames in chunks.
"""

from __future__ import annotations

from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch

from atlas.baselines.gt_fusion import fuse_true_depth
from atlas.data.prepare import available_gt_sizes, load_scene_gt
from atlas.data.scene import SceneFolder
from atlas.geometry.grid import GridSchemaError, VoxelGrid, grid_from_arrays
from atlas.geometry.meshing import tsdf_to_mesh
from atlas.geometry.points import backproject_depth, seen_in_depth
from atlas.geometry.prediction import Prediction
from atlas.geometry.resample import resample_gt
from atlas.runtime.io import DataError, load_npz, read_ply
from atlas.evaluation.depth_metrics import worst_case_depth_scores
from atlas.evaluation.metrics import downsample_points, mesh_metrics, worst_case_mesh_scores
from atlas.evaluation.protocols import POINT_MODES, PROTOCOLS, Protocol, get_protocol
from atlas.evaluation.semantic import semantic_scores, transfer_labels
from atlas.evaluation.trim import render_and_refuse

PROTOCOL = "atlas"
#: a GT vertex counts as seen when a frame's true depth at its pixel lies within this of its own depth
SEEN_TOLERANCE_M = 0.05


def check_mesh(vertices: np.ndarray, faces: np.ndarray, source: str) -> List[str]:
    """Raise DataError for a mesh that cannot be evaluated; return warnings for one that can.

    Errors: vertices not ``(V, 3)`` or not finite, faces not ``(F, 3)`` or
    indexing outside the vertices. Warnings: an empty mesh, edges shared by
    more than two faces (non-manifold; still scored: the metrics use points).
    """
    v = np.asarray(vertices)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3:
        raise DataError(f"{source}: vertices must be (V, 3), got shape {v.shape}")
    if f.size and (f.ndim != 2 or f.shape[1] != 3):
        raise DataError(f"{source}: faces must be triangles (F, 3), got shape {f.shape}")
    if not np.isfinite(v).all():
        raise DataError(f"{source}: {int((~np.isfinite(v)).any(1).sum())} vertices are not finite")
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise DataError(f"{source}: faces index vertices outside 0..{len(v) - 1}")
    notes = []
    if f.size == 0:
        notes.append(f"{source}: empty mesh (scored as no prediction)")
        return notes
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    bad = int((counts > 2).sum())
    if bad:
        notes.append(f"{source}: non-manifold mesh ({bad} edges shared by more than two faces); scored on its points")
    return notes


def sample_surface(vertices: np.ndarray, faces: np.ndarray, spacing_m: float = 0.01, seed: int = 0,
                   max_points: int = 2_000_000, num_points: Optional[int] = None,
                   include_vertices: bool = True) -> np.ndarray:
    """Area-weighted random points ``(N, 3)`` on a triangle mesh (world metres).

    ``num_points`` given: exactly that many (seeded); else about one per
    ``spacing_m**2`` of area, at most ``max_points``. The vertices are
    appended when ``include_vertices``.
    """
    vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if len(faces) == 0:
        return vertices if include_vertices else np.zeros((0, 3))
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    n = int(num_points) if num_points is not None else int(min(max_points, max(1, area.sum() / spacing_m**2)))
    rng = np.random.default_rng(seed)
    tri = rng.choice(len(faces), size=n, p=area / area.sum()) if area.sum() > 0 else rng.integers(0, len(faces), n)
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    pts = (1 - s)[:, None] * a[tri] + (s * (1 - r2))[:, None] * b[tri] + (s * r2)[:, None] * c[tri]
    return np.concatenate([pts, vertices], 0) if include_vertices else pts


def mesh_points(vertices: np.ndarray, faces: np.ndarray, mode: str, point_voxel_m: float = 0.02,
                num_samples: int = 200_000, seed: int = 0) -> np.ndarray:
    """The points a mesh is scored on (see :mod:`atlas.evaluation.protocols`), ``(N, 3)`` metres."""
    if mode not in POINT_MODES:
        raise ValueError(f"unknown point mode {mode!r}; known: {', '.join(POINT_MODES)}")
    vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if len(faces) == 0:
        return np.zeros((0, 3))
    if mode == "vertices":
        return downsample_points(vertices[np.unique(faces)], point_voxel_m)
    if mode == "samples":
        return sample_surface(vertices, faces, num_points=num_samples, seed=seed, include_vertices=False)
    return downsample_points(sample_surface(vertices, faces, point_voxel_m / 2, seed=seed), point_voxel_m)


def load_depth_frames(scene, frame_step: int = 1) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Depth (T, H, W) metres, depth intrinsics (T, 3, 3) and cam_to_world (T, 4, 4) of a scene."""
    ids = list(scene.frame_ids)[::frame_step]
    depths = np.stack([scene.read_depth(i) for i in ids])
    K = np.repeat(np.asarray(scene.intrinsics_depth, np.float64)[None], len(ids), 0)
    poses = np.stack([scene.read_pose(i) for i in ids])
    return (torch.as_tensor(depths, dtype=torch.float32), torch.as_tensor(K, dtype=torch.float32),
            torch.as_tensor(poses, dtype=torch.float32))


def depth_points(depths: torch.Tensor, intrinsics: torch.Tensor, cam_to_world: torch.Tensor,
                 max_depth_m: float, voxel_m: float) -> np.ndarray:
    """World points of every valid depth pixel (0 < d <= max_depth_m), downsampled on a ``voxel_m`` grid."""
    chunks = [downsample_points(backproject_depth(d.numpy(), K.double().numpy(), P.double().numpy(), max_depth_m), voxel_m)
              for d, K, P in zip(depths, intrinsics, cam_to_world)]
    return downsample_points(np.concatenate(chunks, 0), voxel_m) if chunks else np.zeros((0, 3))


class SceneEvaluator:
    """Holds one scene's ground truth (depth frames, GT surface, GT volume) for repeated evaluations.

    Args:
        scene_dir: the prepared scene folder (``gt/tsdf_XX.npz`` at ``voxel_size_m``).
        voxel_size_m: finest predicted voxel size; the GT volume at this size is used.
        threshold_m: Prec / Recall threshold (metres); None = 1.5 voxels.
        max_depth_m, trunc_vox: depth cut-off and truncation of all re-fusion (as the GT).
        point_voxel_m: downsampling cube (2 cm); points, num_samples, seed: see protocols.
        frame_step: use every n-th frame (1 = all).
        gt_surface: ``"depth"`` (the true depth back-projected; the default here, kept for the
            README's results), ``"mesh"`` or ``"auto"`` (the GT mesh when the scene has one,
            else depth; what ``evaluate.py`` uses).
        depth_metrics: compute the 2D metrics.
    """

    def __init__(self, scene_dir: str, voxel_size_m: float, threshold_m: Optional[float] = None,
                 max_depth_m: float = 3.0, trunc_vox: float = 3.0, point_voxel_m: float = 0.02, frame_step: int = 1,
                 points: str = "dense", num_samples: int = 200_000, seed: int = 0, gt_surface: str = "depth",
                 depth_metrics: bool = True) -> None:
        if points not in POINT_MODES:
            raise ValueError(f"unknown point mode {points!r}; known: {', '.join(POINT_MODES)}")
        self.scene = SceneFolder(scene_dir)
        self.voxel_size_m = float(voxel_size_m)
        self.threshold_m = float(threshold_m) if threshold_m is not None else 1.5 * self.voxel_size_m
        self.max_depth_m = max_depth_m
        self.trunc_vox = trunc_vox
        self.point_voxel_m = point_voxel_m
        self.points, self.num_samples, self.seed = points, int(num_samples), int(seed)
        self.frame_step = int(frame_step)
        self.with_depth_metrics = bool(depth_metrics)
        try:
            self.gt_grid, self.gt_tsdf, _ = load_scene_gt(scene_dir, self.voxel_size_m)
        except DataError as err:
            have = ", ".join(f"{s:g}" for s in available_gt_sizes(scene_dir)) or "none"
            raise DataError(f"{err} -- the prediction's voxel size is {self.voxel_size_m:g} m; ground truth "
                            f"prepared at: {have} m") from None
        self.depths, self.K, self.poses = load_depth_frames(self.scene, self.frame_step)
        mesh_path = self.scene.gt_mesh_path
        if gt_surface == "auto":
            gt_surface = "mesh" if mesh_path is not None else "depth"
        if gt_surface not in ("mesh", "depth"):
            raise ValueError(f"gt_surface must be auto, mesh or depth, got {gt_surface!r}")
        if gt_surface == "mesh" and mesh_path is None:
            raise DataError(f"{self.scene.path}: no GT mesh (<scene>_vh_clean_2[.labels].ply) for gt_surface=mesh")
        self.gt_surface = gt_surface
        self.gt_mesh: Optional[Dict[str, np.ndarray]] = None
        if gt_surface == "mesh":
            self.gt_mesh = read_ply(mesh_path)
            check_mesh(self.gt_mesh["vertices"], self.gt_mesh["faces"], str(mesh_path))
        self._gt_points: Dict[str, np.ndarray] = {}
        self._seen_gt: Optional[np.ndarray] = None

    # -- ground truth ---------------------------------------------------------
    @property
    def params(self) -> Dict[str, object]:
        """Parameters shared by every protocol (the protocol's own are added per result)."""
        return {"protocol": PROTOCOL, "threshold_m": self.threshold_m, "point_voxel_m": self.point_voxel_m,
                "max_depth_m": self.max_depth_m, "trunc_vox": self.trunc_vox, "voxel_size_m": self.voxel_size_m,
                "points": self.points, "num_samples": self.num_samples, "seed": self.seed,
                "gt_surface": self.gt_surface, "frame_step": self.frame_step}

    def protocol_params(self, protocol: Protocol) -> Dict[str, object]:
        return dict(self.params, protocol=protocol.name, trim_pred=protocol.trim_pred, trim_gt=protocol.trim_gt,
                    occlusion_mask=protocol.occlusion_mask, clamp_m=protocol.clamp_m,
                    missing_is_worst=protocol.missing_is_worst)

    @property
    def image_size(self) -> Tuple[int, int]:
        return int(self.depths.shape[1]), int(self.depths.shape[2])

    def observed(self, points: np.ndarray) -> np.ndarray:
        """``(N,)`` bool: the GT voxel nearest each point was observed by a camera (t* < 1)."""
        ijk = np.round(self.gt_grid.world_to_voxel(np.asarray(points, np.float64).reshape(-1, 3))).astype(np.int64)
        inside = np.all((ijk >= 0) & (ijk < np.asarray(self.gt_grid.dims)), axis=1)
        out = np.zeros(len(ijk), bool)
        i = ijk[inside]
        out[inside] = self.gt_tsdf[i[:, 0], i[:, 1], i[:, 2]] < 1
        return out

    def gt_points(self, protocol: Protocol) -> np.ndarray:
        """The GT points a protocol scores against (cached per kind)."""
        kind = "trimmed" if protocol.trim_gt else ("masked" if protocol.occlusion_mask else "full")
        if kind in self._gt_points:
            return self._gt_points[kind]
        if self.gt_mesh is None:
            pts = depth_points(self.depths, self.K, self.poses, self.max_depth_m, self.point_voxel_m)
            if self.points == "samples" and len(pts) > self.num_samples:
                pts = pts[np.random.default_rng(self.seed).choice(len(pts), self.num_samples, replace=False)]
        else:
            v, f = self.gt_mesh["vertices"], self.gt_mesh["faces"]
            if kind == "trimmed":
                H, W = self.image_size
                tsdf, weight, _ = render_and_refuse(v, f, self.K, self.poses, H, W, self.gt_grid, self.trunc_vox,
                                                    self.max_depth_m)
                v, f = tsdf_to_mesh(tsdf.numpy(), self.gt_grid, observed=weight.numpy() > 0)
            pts = mesh_points(v, f, self.points, self.point_voxel_m, self.num_samples, self.seed)
        if kind == "masked":
            pts = pts[self.observed(pts)]
        self._gt_points[kind] = pts
        return pts

    # -- scores ---------------------------------------------------------------
    def tsdf_l1(self, tsdf: np.ndarray, grid: VoxelGrid) -> float:
        """Mean ``|t - t*|`` over GT-observed voxels, the prediction resampled (trilinear) onto the GT grid."""
        if abs(grid.voxel_size_m - self.gt_grid.voxel_size_m) > 1e-6:
            raise DataError(f"predicted grid has {grid.voxel_size_m:g} m voxels, the ground truth "
                            f"{self.gt_grid.voxel_size_m:g} m")
        on_gt, _ = resample_gt(grid, tsdf, None, self.gt_grid, np.eye(4))
        observed = self.gt_tsdf < 1
        if not observed.any():
            return float("nan")
        return float(np.abs(on_gt.numpy() - self.gt_tsdf)[observed].mean())

    def worst_tsdf_l1(self) -> float:
        """The largest possible L1 (every voxel at the far end of [-1, 1]): mean ``1 + |t*|``."""
        obs = self.gt_tsdf < 1
        return float((1 + np.abs(self.gt_tsdf[obs])).mean()) if obs.any() else float("nan")

    def worst_case(self, protocol: Protocol) -> Dict[str, float]:
        """Scores of a missing prediction under ``protocol``."""
        scores = {"l1": self.worst_tsdf_l1()}
        scores.update(worst_case_mesh_scores(protocol.clamp_m))
        if self.with_depth_metrics:
            scores.update(worst_case_depth_scores())
        return scores

    def evaluate_all(self, pred: Prediction, protocols: Sequence[Protocol]) -> Dict[str, Dict[str, object]]:
        """Score one prediction under every protocol; ``{protocol name: scores}``.

        Rendering of the prediction at the GT poses (trimming and depth
        metrics) is shared between protocols.
        """
        protocols = [get_protocol(p) if isinstance(p, str) else p for p in protocols]
        H, W = self.image_size
        faces = np.asarray(pred.faces, np.int64).reshape(-1, 3)
        verts = np.asarray(pred.vertices, np.float64).reshape(-1, 3)
        need_trim = any(p.trim_pred for p in protocols) and len(faces) > 0
        depth_scores = None
        trimmed = (np.zeros((0, 3)), np.zeros((0, 3), np.int64))
        if len(faces) and (need_trim or self.with_depth_metrics):
            trim_grid = pred.grid if pred.grid is not None else self.gt_grid
            tsdf, weight, depth_scores = render_and_refuse(
                verts, faces, self.K, self.poses, H, W, trim_grid if need_trim else None, self.trunc_vox,
                self.max_depth_m, gt_depths=self.depths if self.with_depth_metrics else None)
            if need_trim:
                trimmed = tsdf_to_mesh(tsdf.numpy(), trim_grid, observed=weight.numpy() > 0)
        if depth_scores is None and self.with_depth_metrics:
            depth_scores = worst_case_depth_scores()
        l1 = self.tsdf_l1(pred.tsdf, pred.grid) if pred.tsdf is not None and pred.grid is not None else float("nan")
        sem = self._semantics(pred)
        out: Dict[str, Dict[str, object]] = {}
        cache: Dict[bool, np.ndarray] = {}
        for protocol in protocols:
            if protocol.trim_pred not in cache:
                v, f = trimmed if protocol.trim_pred else (verts, faces)
                cache[protocol.trim_pred] = mesh_points(v, f, self.points, self.point_voxel_m, self.num_samples, self.seed)
            pts = cache[protocol.trim_pred]
            if protocol.occlusion_mask:
                pts = pts[self.observed(pts)]
            scores: Dict[str, object] = {"l1": l1}
            scores.update(mesh_metrics(pts, self.gt_points(protocol), self.threshold_m, clamp_m=protocol.clamp_m))
            if depth_scores is not None:
                scores.update(depth_scores)
            scores.update(sem)
            out[protocol.name] = scores
        return out

    def seen_gt_vertices(self) -> np.ndarray:
        """``(V,)`` bool: the GT-mesh vertices that some evaluated frame's true depth saw (cached).

        A ScanNet GT mesh is fused from its capture, so it holds only what the cameras saw; a
        synthetic room's mesh is the whole room, ceiling and the far side of every piece of
        furniture included. Semantics is scored on the seen vertices only, so that both kinds of
        scene are scored on the surfaces the frames show (:func:`atlas.geometry.points.seen_in_depth`,
        within 5 cm of the depth, up to ``max_depth_m`` like the GT volume).
        """
        if self._seen_gt is None:
            self._seen_gt = seen_in_depth(self.gt_mesh["vertices"], self.depths.numpy(), self.K.numpy(),
                                          self.poses.numpy(), self.max_depth_m, SEEN_TOLERANCE_M)
        return self._seen_gt

    def _semantics(self, pred: Prediction) -> Dict[str, object]:
        if pred.labels is None or self.gt_mesh is None or "label" not in self.gt_mesh:
            return {}
        seen = self.seen_gt_vertices()
        gt_v = self.gt_mesh["vertices"][seen]
        scores = semantic_scores(np.asarray(self.gt_mesh["label"])[seen],
                                 transfer_labels(pred.vertices, pred.labels, gt_v))
        scores["semantic_gt_seen"] = float(seen.mean()) if len(seen) else float("nan")
        return scores

    # -- the historical single-protocol API (used by compare.py and the tests) --
    def mesh_scores(self, vertices: np.ndarray, faces: np.ndarray, grid: VoxelGrid, trim: bool = True) -> Dict[str, float]:
        protocol = PROTOCOLS["atlas"] if trim else Protocol("untrimmed", False, False, False, None, False)
        scores = self.evaluate_all(Prediction(vertices, faces, grid=grid), [protocol])[protocol.name]
        return {k: scores[k] for k in ("acc", "comp", "prec", "recall", "fscore")}

    def evaluate(self, tsdf: np.ndarray, grid: VoxelGrid, vertices: np.ndarray, faces: np.ndarray,
                 trim: bool = True, protocol: str = "atlas") -> Dict[str, float]:
        """Scores under one protocol (``trim=False`` = the ``atlas`` protocol without trimming)."""
        p = get_protocol(protocol)
        if not trim:
            p = Protocol(p.name, False, p.trim_gt, p.occlusion_mask, p.clamp_m, p.missing_is_worst)
        return self.evaluate_all(Prediction(vertices, faces, tsdf=tsdf, grid=grid), [p])[p.name]

    def fusion_upper_bound(self, grid: VoxelGrid, protocol: str = "atlas") -> Dict[str, float]:
        """TSDF fusion of the true depth on ``grid``, evaluated exactly like a prediction."""
        return self.evaluate_all(fuse_true_depth(self, grid), [get_protocol(protocol)])[protocol]


def load_prediction_full(pred_dir: str, scene: str) -> Prediction:
    """``<pred_dir>/<scene>.ply`` (mesh, optional ``label`` vertex property) and ``.npz`` (TSDF, optional).

    Raises DataError naming the file when the mesh is missing or malformed,
    or the ``.npz`` lacks ``tsdf`` / ``origin_m`` / ``voxel_size_m`` or its shapes disagree.
    The grid is read with :func:`atlas.geometry.grid.grid_from_arrays`: files
    written before the one schema (``origin`` / ``voxel_size``) are read too.
    """
    npz = Path(pred_dir) / f"{scene}.npz"
    ply = Path(pred_dir) / f"{scene}.ply"
    if not ply.is_file():
        raise DataError(f"{ply}: predicted mesh not found")
    tsdf = grid = None
    if npz.is_file():
        arrays = load_npz(npz)
        if "tsdf" not in arrays:
            raise DataError(f"{npz}: missing array 'tsdf'")
        tsdf = arrays["tsdf"]
        if tsdf.ndim != 3:
            raise DataError(f"{npz}: tsdf must be a (X, Y, Z) volume, got shape {tsdf.shape}")
        if "dims" in arrays and tuple(int(d) for d in arrays["dims"]) != tuple(tsdf.shape):
            raise DataError(f"{npz}: tsdf shape {tsdf.shape} does not match dims {tuple(arrays['dims'])}")
        try:
            grid = grid_from_arrays(arrays, dims=tsdf.shape)
        except GridSchemaError as err:
            raise DataError(f"{npz}: {err}") from err
    mesh = read_ply(ply)
    notes = check_mesh(mesh["vertices"], mesh["faces"], str(ply))
    labels = mesh.get("label")
    return Prediction(mesh["vertices"], mesh["faces"], tsdf=tsdf, grid=grid,
                      labels=None if labels is None else np.asarray(labels).astype(np.int64), source=str(ply), notes=notes)


def load_prediction(pred_dir: str, scene: str) -> Tuple[np.ndarray, VoxelGrid, np.ndarray, np.ndarray]:
    """TSDF, grid and mesh of ``<pred_dir>/<scene>.npz`` / ``.ply`` (as written by reconstruct.py)."""
    p = load_prediction_full(pred_dir, scene)
    if p.tsdf is None:
        raise DataError(f"{Path(pred_dir) / (scene + '.npz')}: file not found")
    return p.tsdf, p.grid, p.vertices, p.faces
