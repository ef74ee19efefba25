"""Classical multi-view stereo + TSDF fusion: the kind of baseline the paper compared against.

For every reference frame a depth map is estimated by a plane sweep:

1. ``num_planes`` fronto-parallel planes of the reference camera, uniform in
   inverse depth between ``depth_min_m`` and ``depth_max_m``;
2. each of up to ``num_sources`` neighbouring frames (nearest in the sequence
   with a baseline of at least ``min_baseline_m`` and optical axes within
   ``max_angle_deg``) is warped into the reference view for every plane
   (each reference pixel back-projected at the plane's depth, projected into
   the source, sampled bilinearly);
3. photo-consistency per pixel and plane: ``ncc`` -- 1 - normalised cross
   correlation over a ``window`` x ``window`` patch -- or ``census`` -- the
   fraction of differing bits of the census transforms (each neighbour of the
   patch brighter than its centre or not), box-filtered over the patch;
   averaged over the sources whose warp lands inside their image;
4. winner-take-all over the planes with parabolic refinement in the plane
   index; pixels are dropped when the best cost exceeds ``max_cost``, the
   patch is untextured (std below ``min_std``), or the minimum lies on the
   first or last plane.

The depth maps (camera z, metres, 0 = no estimate) are then fused into a TSDF
with :func:`atlas.geometry.fusion.fuse_depth_tsdf` (the ground truth's
truncation and depth cut-off) and meshed where all 8 cell corners were
observed. Images are grey, in [0, 1]; poses camera-to-world, OpenCV axes.

    python -m atlas.baselines.mvs data=PREPARED_ROOT scenes=[a,b] out=DIR [cost=census] [voxel_size_m=0.08]
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image

from atlas.runtime.cli import tool_args
from atlas.data.prepare import load_scene_gt
from atlas.data.scene import SceneFolder
from atlas.geometry.fusion import fuse_depth_tsdf
from atlas.geometry.meshing import tsdf_to_mesh
from atlas.geometry.prediction import Prediction
from atlas.geometry.projection import resize_intrinsics
from atlas.baselines.gt_fusion import save_prediction

__all__ = ["plane_depths", "warp_to_reference", "ncc_cost", "census_cost", "plane_sweep_depth", "select_sources",
           "mvs_scene_depths", "mvs_reconstruct"]


def plane_depths(depth_min_m: float, depth_max_m: float, num_planes: int) -> torch.Tensor:
    """``(D,)`` float64 plane depths (metres), uniform in inverse depth, nearest first."""
    if not 0 < depth_min_m < depth_max_m or num_planes < 2:
        raise ValueError(f"need 0 < depth_min_m < depth_max_m and num_planes >= 2, got {depth_min_m}, "
                         f"{depth_max_m}, {num_planes}")
    inv = torch.linspace(1.0 / depth_min_m, 1.0 / depth_max_m, int(num_planes), dtype=torch.float64)
    return 1.0 / inv


def warp_to_reference(src: torch.Tensor, H: int, W: int, K_ref: torch.Tensor, ref_to_world: torch.Tensor,
                      K_src: torch.Tensor, src_to_world: torch.Tensor, depths: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """Sample a source image at the ``H x W`` reference pixels placed on each plane.

    Args:
        src: ``(H_s, W_s)`` source image.
        K_ref, K_src: ``(3, 3)`` intrinsics; ``ref_to_world``, ``src_to_world``: ``(4, 4)`` camera-to-world.
        depths: ``(D,)`` reference-camera z of the planes, metres.

    Returns:
        ``warped (D, H, W)`` float32 (bilinear, 0 outside) and ``valid (D, H, W)``
        bool (in front of the source camera and inside its image).
    """
    dt = torch.float64
    v, u = torch.meshgrid(torch.arange(H, dtype=dt), torch.arange(W, dtype=dt), indexing="ij")
    rays = torch.stack([u, v, torch.ones_like(u)], -1) @ torch.linalg.inv(K_ref.to(dt)).T  # (H, W, 3), z = 1
    rel = torch.linalg.inv(src_to_world.to(dt)) @ ref_to_world.to(dt)  # reference camera -> source camera
    R, t = rel[:3, :3], rel[:3, 3]
    base = (rays @ R.T @ K_src.to(dt).T).float()  # (H, W, 3): K_src R ray, projective source pixel per metre
    shift = (K_src.to(dt) @ t).float()
    proj = depths.float()[:, None, None, None] * base[None] + shift  # (D, H, W, 3) = K_src (d R ray + t)
    z = proj[..., 2]
    zs = torch.where(z > 1e-6, z, torch.ones_like(z))
    us, vs = proj[..., 0] / zs, proj[..., 1] / zs
    Hs, Ws = src.shape[-2:]
    valid = (z > 1e-6) & (us >= 0) & (us <= Ws - 1) & (vs >= 0) & (vs <= Hs - 1)
    grid = torch.stack([2 * us / max(Ws - 1, 1) - 1, 2 * vs / max(Hs - 1, 1) - 1], -1).float()  # align_corners=True
    img = src.float()[None, None].expand(len(depths), 1, Hs, Ws)
    warped = F.grid_sample(img, grid, mode="bilinear", padding_mode="zeros", align_corners=True)[:, 0]
    return warped, valid


def _box(x: torch.Tensor, window: int) -> torch.Tensor:
    """Mean over a ``window`` x ``window`` patch of ``(N, H, W)``, patches clipped at the border."""
    return F.avg_pool2d(x[:, None], window, stride=1, padding=window // 2, count_include_pad=False)[:, 0]


def ncc_cost(ref: torch.Tensor, warped: torch.Tensor, window: int = 5, eps: float = 1e-6) -> torch.Tensor:
    """``(D, H, W)`` 1 - NCC between the ``(H, W)`` reference and each ``(D, H, W)`` warped patch (0 = identical)."""
    r = ref.float()[None].expand_as(warped)
    mr, mw = _box(r, window), _box(warped, window)
    var_r = (_box(r * r, window) - mr * mr).clamp_min(0)
    var_w = (_box(warped * warped, window) - mw * mw).clamp_min(0)
    cov = _box(r * warped, window) - mr * mw
    return 1.0 - cov / (torch.sqrt(var_r * var_w) + eps)


def _census_offsets(window: int):
    h = window // 2
    return [(dy, dx) for dy in range(-h, h + 1) for dx in range(-h, h + 1) if dy or dx]


def census_cost(ref: torch.Tensor, warped: torch.Tensor, window: int = 5) -> torch.Tensor:
    """``(D, H, W)`` fraction of differing census bits, averaged over a ``window`` x ``window`` patch.

    The census bit of a pixel for neighbour offset ``o`` is ``I(p + o) > I(p)``
    over the ``window**2 - 1`` offsets of the patch (borders replicated).
    """
    h = window // 2
    r = ref.float()[None]
    w = warped.float()
    rp = F.pad(r[:, None], (h, h, h, h), mode="replicate")[:, 0]
    wp = F.pad(w[:, None], (h, h, h, h), mode="replicate")[:, 0]
    H, W = r.shape[-2:]
    differ = torch.zeros_like(w)
    offsets = _census_offsets(window)
    for dy, dx in offsets:
        bit_r = rp[:, h + dy:h + dy + H, h + dx:h + dx + W] > r
        bit_w = wp[:, h + dy:h + dy + H, h + dx:h + dx + W] > w
        differ += (bit_r != bit_w).float()
    return _box(differ / len(offsets), window)


def plane_sweep_depth(ref: torch.Tensor, sources: Sequence[torch.Tensor], K: torch.Tensor, ref_to_world: torch.Tensor,
                      src_to_world: Sequence[torch.Tensor], depth_min_m: float = 0.3, depth_max_m: float = 5.0,
                      num_planes: int = 64, cost: str = "census", window: int = 7, max_cost: Optional[float] = None,
                      min_std: float = 0.01) -> Tuple[torch.Tensor, torch.Tensor]:
    """Depth of one reference view by plane sweep (see the module docstring).

    Args:
        ref: ``(H, W)`` grey reference image in [0, 1]; ``sources``: ``(H, W)`` images.
        K: ``(3, 3)`` intrinsics of all these images; poses ``(4, 4)`` camera-to-world.
        max_cost: reject pixels whose best cost is above this (default 0.6 for
            ``ncc``, 0.3 for ``census``).

    Returns:
        ``depth (H, W)`` float32 metres (0 = rejected) and ``best_cost (H, W)`` float32.
    """
    if cost not in ("ncc", "census"):
        raise ValueError(f"cost must be 'ncc' or 'census', got {cost!r}")
    if max_cost is None:
        max_cost = 0.6 if cost == "ncc" else 0.3
    H, W = ref.shape
    depths = plane_depths(depth_min_m, depth_max_m, num_planes)
    total = torch.zeros(num_planes, H, W)
    count = torch.zeros(num_planes, H, W)
    for src, P_src in zip(sources, src_to_world):
        warped, valid = warp_to_reference(torch.as_tensor(src), H, W, torch.as_tensor(K), torch.as_tensor(ref_to_world),
                              torch.as_tensor(K), torch.as_tensor(P_src), depths)
        c = ncc_cost(ref, warped, window) if cost == "ncc" else census_cost(ref, warped, window)
        ok = valid & torch.isfinite(c)
        total += torch.where(ok, c, torch.zeros_like(c))
        count += ok.float()
    mean = torch.where(count > 0, total / count.clamp_min(1), torch.full_like(total, float("inf")))
    best, k = mean.min(0)
    # parabolic refinement in the plane index (inverse depth is linear in it)
    kk = k.clamp(1, num_planes - 2)
    c0 = mean.gather(0, (kk - 1)[None])[0]
    c1 = mean.gather(0, kk[None])[0]
    c2 = mean.gather(0, (kk + 1)[None])[0]
    den = c0 - 2 * c1 + c2
    off = torch.where(torch.isfinite(den) & (den > 1e-9), 0.5 * (c0 - c2) / den.clamp_min(1e-9), torch.zeros_like(den))
    idx = kk.double() + off.double().clamp(-0.5, 0.5)
    inv = 1.0 / depths
    step = inv[1] - inv[0]
    depth = 1.0 / (inv[0] + step * idx)
    r = ref.float()[None]
    std = torch.sqrt((_box(r * r, window) - _box(r, window) ** 2).clamp_min(0))[0]
    keep = torch.isfinite(best) & (best <= max_cost) & (k > 0) & (k < num_planes - 1) & (std >= min_std)
    return torch.where(keep, depth.float(), torch.zeros_like(best)), best.float()


def select_sources(cam_to_world: np.ndarray, ref: int, num_sources: int = 4, min_baseline_m: float = 0.05,
                   max_angle_deg: float = 30.0, max_offset: int = 15) -> List[int]:
    """Indices of up to ``num_sources`` frames near ``ref`` in the sequence with a usable baseline.

    Candidates are frames ``ref +- 1 .. max_offset``, nearest in the sequence first,
    kept when their centre is at least ``min_baseline_m`` from the reference's
    and their optical axis within ``max_angle_deg`` of it.
    """
    P = np.asarray(cam_to_world, np.float64)
    out: List[int] = []
    for off in range(1, max_offset + 1):
        for j in (ref - off, ref + off):
            if not 0 <= j < len(P) or len(out) >= num_sources:
                continue
            base = np.linalg.norm(P[j, :3, 3] - P[ref, :3, 3])
            cosang = float(np.clip(P[j, :3, 2] @ P[ref, :3, 2], -1, 1))
            if base >= min_baseline_m and math.degrees(math.acos(cosang)) <= max_angle_deg:
                out.append(j)
    return out


def _grey_frames(scene, ids: Sequence[int], width: int) -> Tuple[torch.Tensor, np.ndarray]:
    """Grey images ``(T, H, W)`` in [0, 1] resized to ``width`` pixels wide and their ``(3, 3)`` K."""
    K0 = np.asarray(scene.intrinsics_color, np.float64)
    imgs = []
    K = K0
    for i in ids:
        rgb = scene.read_color(i)
        h0, w0 = rgb.shape[:2]
        height = int(round(h0 * width / w0))
        img = Image.fromarray(rgb).convert("L").resize((width, height), Image.BILINEAR)
        imgs.append(np.asarray(img, np.float32) / 255.0)
        K = resize_intrinsics(K0, (w0, h0), (width, height))
    return torch.from_numpy(np.stack(imgs)), K


def mvs_scene_depths(scene, width: int = 160, frame_step: int = 1, num_sources: int = 4, **sweep) -> Dict[str, object]:
    """Plane-sweep depth maps of a scene's frames (every ``frame_step``-th frame is a reference).

    Returns ``{"depths": (T, H, W) float32 metres, "intrinsics": (3, 3), "cam_to_world": (T, 4, 4),
    "frame_ids": list}``.
    """
    ids = list(scene.frame_ids)
    images, K = _grey_frames(scene, ids, width)
    poses = np.stack([scene.read_pose(i) for i in ids])
    refs = list(range(0, len(ids), max(1, int(frame_step))))
    depths = []
    for r in refs:
        src = select_sources(poses, r, num_sources)
        if not src:
            depths.append(torch.zeros_like(images[r]))
            continue
        d, _ = plane_sweep_depth(images[r], [images[s] for s in src], torch.from_numpy(K), torch.from_numpy(poses[r]),
                                 [torch.from_numpy(poses[s]) for s in src], **sweep)
        depths.append(d)
    return {"depths": torch.stack(depths), "intrinsics": K, "cam_to_world": poses[refs],
            "frame_ids": [ids[r] for r in refs]}


def mvs_reconstruct(scene_dir: str, grid, trunc_vox: float = 3.0, max_depth_m: float = 3.0, width: int = 160,
                    frame_step: int = 1, num_sources: int = 4, **sweep):
    """Plane-sweep depth for the scene's frames, fused into a TSDF on ``grid`` and meshed.

    Returns an :class:`atlas.geometry.prediction.Prediction` (world metres).
    """
    scene = SceneFolder(scene_dir)
    est = mvs_scene_depths(scene, width=width, frame_step=frame_step, num_sources=num_sources, **sweep)
    T = len(est["frame_ids"])
    K = torch.from_numpy(np.repeat(np.asarray(est["intrinsics"])[None], T, 0))
    tsdf, weight = fuse_depth_tsdf(est["depths"], K, torch.from_numpy(est["cam_to_world"]), grid, trunc_vox, max_depth_m)
    tsdf, weight = tsdf.numpy(), weight.numpy()
    v, f = tsdf_to_mesh(tsdf, grid, observed=weight > 0)
    return Prediction(v, f, tsdf=tsdf, grid=grid, source=f"mvs ({sweep.get('cost', 'census')})")


def main(argv=None) -> None:
    args = tool_args(argv, {"data": ..., "scenes": ..., "out": ..., "voxel_size_m": 0.08, "cost": "census",
                           "width": 160, "num_planes": 64, "num_sources": 4, "frame_step": 1, "torch_threads": None},
                    __doc__)
    if args["torch_threads"]:
        torch.set_num_threads(int(args["torch_threads"]))
    scenes = [args["scenes"]] if isinstance(args["scenes"], str) else list(args["scenes"])
    for s in scenes:
        scene_dir = Path(args["data"]) / s
        grid, _, _ = load_scene_gt(scene_dir, float(args["voxel_size_m"]))
        pred = mvs_reconstruct(str(scene_dir), grid, width=int(args["width"]), frame_step=int(args["frame_step"]),
                               num_sources=int(args["num_sources"]), cost=args["cost"], num_planes=int(args["num_planes"]))
        npz, ply = save_prediction(pred, args["out"], s)
        print(f"mvs: {s}: {len(pred.faces)} faces -> {ply}")


if __name__ == "__main__":
    main()
