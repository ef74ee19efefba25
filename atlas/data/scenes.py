"""Scene-sample datasets over folders in ScanNet's export layout.

Each item is one sample of one scene (see :mod:`atlas.data.base` for the
keys): ``num_frames`` frames drawn from the whole sequence (random for
training, evenly spaced for validation), resized to ``image_size``, and the
ground truth resampled onto the sample grid (random placement for training,
centred for validation; :mod:`atlas.data.placement`).
"""

from __future__ import annotations

from collections import OrderedDict
from functools import lru_cache
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image
from torch.utils.data import Dataset

from atlas.geometry.grid import GridPyramid, VoxelGrid, scale_key
from atlas.geometry.resample import resample_gt
from atlas.runtime.io import DataError, resolve_inside
from atlas.data.base import DATASETS
from atlas.data.placement import sample_placement
from atlas.data.scene import SceneFolder


def resize_image(image: np.ndarray, intrinsics: np.ndarray, size_wh: Sequence[int]) -> tuple:
    """Resize an (H, W, 3) uint8 image to ``size_wh`` and rescale K (fx, cx by sx; fy, cy by sy)."""
    w, h = int(size_wh[0]), int(size_wh[1])
    H0, W0 = image.shape[:2]
    if (W0, H0) != (w, h):
        image = _pil_resize(image, w, h)
    return image, _rescaled_K(intrinsics, (W0, H0), (w, h))


def _rescaled_K(intrinsics: np.ndarray, src_wh: Sequence[int], size_wh: Sequence[int]) -> np.ndarray:
    """K (float64 copy) of an image resized from ``src_wh`` to ``size_wh``: rows 0 and 1 scaled by sx and sy."""
    K = np.asarray(intrinsics, dtype=np.float64).copy()
    if tuple(src_wh) != tuple(size_wh):
        K[0] *= size_wh[0] / src_wh[0]
        K[1] *= size_wh[1] / src_wh[1]
    return K


def _pil_resize(image: np.ndarray, w: int, h: int) -> np.ndarray:
    """PIL's bilinear (antialiased) resize of an (H, W, 3) uint8 image to (h, w, 3): what :func:`resize_image` gives."""
    return np.asarray(Image.fromarray(image).resize((w, h), Image.BILINEAR))


def _torch_resize(images: torch.Tensor, w: int, h: int) -> torch.Tensor:
    """(N, H, W, 3) uint8 -> (N, 3, h, w) uint8 by torch's antialiased bilinear kernel (a channels-last batch)."""
    return F.interpolate(images.permute(0, 3, 1, 2), size=(h, w), mode="bilinear", antialias=True, align_corners=False)


#: (W0, H0, w, h) -> whether torch's kernel gave PIL's exact bytes for that resize in this process
_TORCH_RESIZE_EXACT: Dict[Tuple[int, int, int, int], bool] = {}


def torch_resize_matches_pil(src_wh: Sequence[int], size_wh: Sequence[int]) -> bool:
    """Whether torch's uint8 antialiased bilinear resize gives PIL's bytes for this pair of sizes, here.

    Both compute the same separable triangle filter in fixed point (torch's uint8
    kernel follows PIL's), but which kernel torch runs depends on the CPU and the
    build. So each pair of sizes is checked once per process, on probe images
    (uniform noise, which reaches every rounding case, and the extremes 0 and 255).
    """
    key = (int(src_wh[0]), int(src_wh[1]), int(size_wh[0]), int(size_wh[1]))
    if key not in _TORCH_RESIZE_EXACT:
        W0, H0, w, h = key
        probe = np.random.default_rng(sum(key)).integers(0, 256, (3, H0, W0, 3), dtype=np.uint8)
        probe[1, : H0 // 2] = 0
        probe[2, :, : W0 // 2] = 255
        got = _torch_resize(torch.from_numpy(probe), w, h).permute(0, 2, 3, 1).numpy()
        _TORCH_RESIZE_EXACT[key] = all(np.array_equal(got[i], _pil_resize(probe[i], w, h)) for i in range(len(probe)))
    return _TORCH_RESIZE_EXACT[key]


def resize_images(images: Sequence[np.ndarray], size_wh: Sequence[int]) -> torch.Tensor:
    """``(N, 3, h, w)`` uint8: each (H, W, 3) uint8 image (all of one size) as :func:`resize_image` resizes it.

    The same bytes as PIL's bilinear resize, image by image; computed as one batch
    by torch's kernel where that kernel was found to give PIL's bytes for this pair
    of sizes (:func:`torch_resize_matches_pil`), else by PIL.
    """
    w, h = int(size_wh[0]), int(size_wh[1])
    if not len(images):
        return torch.empty((0, 3, h, w), dtype=torch.uint8)
    H0, W0 = images[0].shape[:2]
    if any(im.shape != images[0].shape for im in images):
        raise ValueError(f"resize_images: images of several sizes ({sorted({im.shape for im in images})})")
    if (W0, H0) == (w, h):
        return torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2).contiguous()
    if torch_resize_matches_pil((W0, H0), (w, h)):
        return _torch_resize(torch.from_numpy(np.stack(images)), w, h).contiguous()
    return torch.from_numpy(np.stack([_pil_resize(im, w, h) for im in images])).permute(0, 3, 1, 2).contiguous()


#: how training samples draw their frames (SceneDataset's ``frame_selection``)
FRAME_SELECTIONS = ("random",)


def select_frames(num_available: int, num_frames: Optional[int], rng: Optional[np.random.Generator]) -> np.ndarray:
    """Indices of the frames of one sample: random (sorted) with ``rng``, evenly spaced without; all if None."""
    if num_frames is None or num_frames >= num_available:
        return np.arange(num_available)
    if rng is not None:
        return np.sort(rng.choice(num_available, size=num_frames, replace=False))
    return np.unique(np.linspace(0, num_available - 1, num_frames).round().astype(int))


def load_frames(scene, frame_ids: Sequence[int], image_size: Sequence[int], as_uint8: bool = False
                ) -> Dict[str, torch.Tensor]:
    """Images (T,3,H,W) float [0,1] (``as_uint8``: uint8 0..255), intrinsics (T,3,3), cam_to_world (T,4,4) of a
    scene's frames.

    Each image and K is what :func:`resize_image` gives; the frames of one source size are
    resized together (:func:`resize_images`).
    """
    w, h = int(image_size[0]), int(image_size[1])
    raw, Ks, poses = [], [], []
    for fid in frame_ids:
        K0 = scene.color_intrinsics(fid) if hasattr(scene, "color_intrinsics") else scene.intrinsics_color
        img = scene.read_color(fid)
        raw.append(img)
        Ks.append(_rescaled_K(K0, (img.shape[1], img.shape[0]), (w, h)))
        poses.append(scene.read_pose(fid))
    stacked = torch.empty((len(raw), 3, h, w), dtype=torch.uint8)
    by_size: Dict[Tuple[int, ...], List[int]] = {}
    for t, img in enumerate(raw):
        by_size.setdefault(img.shape, []).append(t)
    for idx in by_size.values():
        stacked[idx] = resize_images([raw[t] for t in idx], (w, h))
    return {
        "images": stacked if as_uint8 else stacked.float().div_(255.0),
        "intrinsics": torch.as_tensor(np.stack(Ks) if Ks else np.zeros((0, 3, 3)), dtype=torch.float32),
        "cam_to_world": torch.as_tensor(np.stack(poses) if poses else np.zeros((0, 4, 4)), dtype=torch.float32),
    }


def load_depths(scene, frame_ids: Sequence[int], intrinsics: np.ndarray, image_size: Sequence[int]) -> torch.Tensor:
    """GT depth (T, H, W) float32 metres (0 = invalid) of the frames, resampled onto the resized colour images.

    ``intrinsics`` (T, 3, 3) are the K of the resized colour images; every
    colour pixel centre takes the depth of the nearest depth pixel along the
    same ray (colour and depth cameras share their optical centre, as in the
    export layout's identity extrinsics). Pixels outside the depth image get 0.
    """
    w, h = int(image_size[0]), int(image_size[1])
    Kd = np.asarray(scene.intrinsics_depth, dtype=np.float64)
    us, vs = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    out = np.zeros((len(frame_ids), h, w), np.float32)
    for t, fid in enumerate(frame_ids):
        d = scene.read_depth(fid)
        K = np.asarray(intrinsics[t], dtype=np.float64)
        ud = np.floor(Kd[0, 0] * (us - K[0, 2]) / K[0, 0] + Kd[0, 2] + 0.5).astype(np.int64)
        vd = np.floor(Kd[1, 1] * (vs - K[1, 2]) / K[1, 1] + Kd[1, 2] + 0.5).astype(np.int64)
        inside = (ud >= 0) & (ud < d.shape[1]) & (vd >= 0) & (vd < d.shape[0])
        out[t][inside] = d[vd[inside], ud[inside]]
    out[~np.isfinite(out)] = 0.0
    return torch.from_numpy(out)


@DATASETS.register("scenes")
class SceneDataset(Dataset):
    """Samples of prepared scenes in ScanNet's export layout with ground truth volumes.

    Args:
        root: folder holding one sub-folder per scene.
        scenes: scene names, or None for every scene folder under ``root`` (sorted).
        split: ``"train"`` (random frames and placement) or anything else (deterministic).
        num_frames: frames per sample.
        image_size: (width, height) the images are resized to.
        voxel_size_m: finest voxel size.
        grid_dims: sample grid dims at the finest scale.
        gt_voxel_sizes_m: voxel sizes at which ground truth is returned (whole
            multiples of ``voxel_size_m``; read once into :attr:`pyramid`).
        gt_scales: the same as integer factors of ``voxel_size_m`` (e.g. the
            model's ``gt_scales``); wins over ``gt_voxel_sizes_m`` when given.
        samples_per_epoch: length of the dataset (scenes are cycled); default one per scene.
        seed: base seed of the deterministic (validation) placement.
        load_depth: also return ``depths`` (T, H, W) metres, 0 = invalid: the GT
            depth of each frame on its resized image (:func:`load_depths`).
        frame_selection: training frames: ``"random"`` (uniform over the
            sequence, the paper; the one choice left: ``crop`` and ``stretch`` were
            measured and removed, docs/results.md). Validation
            always spaces frames evenly.
        cache_mb: ground-truth volumes and decoded, resized frames kept in memory
            per process (each loader worker has its own), least recently used first
            out. Reading a volume again means decompressing it and re-checking that
            it is current (the scene's poses are read to hash them); a frame, decoding
            and resizing its image. 0 keeps none.
        pad_below_m: ``(min, max)`` metres of grid below the scene's lowest observed point: training
            grids start anywhere from ``max`` below it up to where the grid's top meets the scene's;
            validation grids start ``min`` below it (:func:`atlas.data.placement.sample_placement`).
    """

    def __init__(
        self,
        root: str,
        scenes: Optional[Sequence[str]] = None,
        split: str = "train",
        num_frames: int = 50,
        image_size: Sequence[int] = (640, 480),
        voxel_size_m: float = 0.04,
        grid_dims: Sequence[int] = (160, 160, 64),
        gt_voxel_sizes_m: Optional[Sequence[float]] = None,
        gt_scales: Optional[Sequence[int]] = None,
        samples_per_epoch: Optional[int] = None,
        seed: int = 0,
        rotate: bool = True,
        load_depth: bool = False,
        frame_selection: str = "random",
        cache_mb: float = 1024.0,
        pad_below_m: Sequence[float] = (0.25, 0.25),
        **unused: Any,
    ) -> None:
        if frame_selection not in FRAME_SELECTIONS:
            raise ValueError(f"frame_selection must be one of {FRAME_SELECTIONS}, got {frame_selection!r}")
        below = [float(pad_below_m)] * 2 if isinstance(pad_below_m, (int, float)) else [float(b) for b in pad_below_m]
        if len(below) != 2 or not 0 <= below[0] <= below[1]:
            raise ValueError(f"pad_below_m must be (min, max) with 0 <= min <= max, got {pad_below_m!r}")
        self.pad_below_m = below
        self.cache = _BytesLRU(int(float(cache_mb) * 2**20))
        self.root = Path(root)
        self.split = split
        self.num_frames = num_frames
        self.image_size = tuple(image_size)
        self.grid = VoxelGrid((0.0, 0.0, 0.0), voxel_size_m, tuple(grid_dims))
        # the grids of the GT scales, built once: integer factors, never recovered from float ratios per sample
        if gt_scales is not None:
            self.pyramid = GridPyramid(self.grid, tuple(int(s) for s in gt_scales))
        else:
            self.pyramid = GridPyramid.from_voxel_sizes(self.grid, list(gt_voxel_sizes_m or [voxel_size_m]))
        self.gt_voxel_sizes_m = [g.voxel_size_m for g in self.pyramid.grids]
        self.seed = seed
        self.rotate = rotate
        self.load_depth = bool(load_depth)
        self.scene_names = list(scenes) if scenes is not None else self.list_scenes(self.root)
        for name in self.scene_names:  # names come from configs and split files: each must stay inside root
            resolve_inside(self.root, str(name), f"scene list of {self.root}")
        if not self.scene_names:
            raise DataError(f"{self.root}: no scenes found")
        self.samples_per_epoch = samples_per_epoch or len(self.scene_names)

    @staticmethod
    def list_scenes(root: Path) -> List[str]:
        if not root.is_dir():
            raise DataError(f"{root}: dataset folder does not exist")
        return sorted(p.name for p in root.iterdir() if (p / "scene.json").is_file())

    def __len__(self) -> int:
        return self.samples_per_epoch

    @lru_cache(maxsize=4096)
    def _scene(self, name: str):
        return SceneFolder(self.root / name)

    def _gt(self, name: str, voxel_size_m: float):
        # imported here, not at the top: atlas.data's __init__ imports this module, and `python -m atlas.data.prepare`
        # must not find prepare imported by its own package first (runpy would run a second copy of it)
        from atlas.data.prepare import load_scene_gt

        key = ("gt", name, round(float(voxel_size_m), 9))
        hit = self.cache.get(key)
        if hit is None:
            hit = load_scene_gt(self._scene(name), voxel_size_m)  # the scene's poses as read once, hashed
            self.cache.put(key, hit, sum(a.nbytes for a in hit[1:] if a is not None))
        return hit

    def _frames(self, name: str, scene, ids: Sequence[int]) -> Dict[str, torch.Tensor]:
        """:func:`load_frames` of ``ids``, each frame decoded and resized once while it stays in the cache."""
        keys = [("frame", name, int(fid), self.image_size) for fid in ids]
        parts = [self.cache.get(key) for key in keys]
        missing = [t for t, p in enumerate(parts) if p is None]
        if missing:  # the frames not in the cache, read and resized together
            new = load_frames(scene, [ids[t] for t in missing], self.image_size, as_uint8=True)
            for j, t in enumerate(missing):
                parts[t] = (new["images"][j].clone(), new["intrinsics"][j].clone(), new["cam_to_world"][j].clone())
                self.cache.put(keys[t], parts[t], parts[t][0].numel())
        return {"images": torch.stack([p[0] for p in parts]).float().div_(255.0),
                "intrinsics": torch.stack([p[1] for p in parts]),
                "cam_to_world": torch.stack([p[2] for p in parts])}

    @lru_cache(maxsize=64)
    def _bounds(self, name: str):
        grid, tsdf, _ = self._gt(name, self.pyramid.grid(min(self.pyramid.scales)).voxel_size_m)  # the finest scale
        observed = tsdf < 1
        # the first and last observed index along each axis (what argwhere's min / max give, without the indices)
        spans = [np.flatnonzero(observed.any(axis=tuple(b for b in range(3) if b != a))) for a in range(3)]
        if len(spans[0]) == 0:
            raise DataError(f"{self.root / name}: the ground truth TSDF observes no voxel")
        lo = grid.voxel_to_world(np.array([s[0] for s in spans]))
        hi = grid.voxel_to_world(np.array([s[-1] for s in spans]))
        return lo, hi

    def __getitem__(self, index: int) -> Dict[str, Any]:
        name = self.scene_names[index % len(self.scene_names)]
        scene = self._scene(name)
        train = self.split == "train"
        # training draws from torch's generator, which Lightning seeds per run and per loader worker,
        # so a seeded run sees the same samples; validation is fixed by (seed, index)
        rng = np.random.default_rng(int(torch.randint(0, 2**62, ()).item()) if train else self.seed + index)
        lo, hi = self._bounds(name)
        # the paper: frames first (the seeded draw order of earlier runs), then the crop
        ids = np.asarray(scene.frame_ids)[select_frames(len(scene.frame_ids), self.num_frames, rng)]
        sample = self._frames(name, scene, ids)
        if self.load_depth:
            sample["depths"] = load_depths(scene, ids, sample["intrinsics"].numpy(), self.image_size)
        world_to_sample, origin = sample_placement(lo, hi, self.grid.extent_m, rng if train else None,
                                                   rotate=self.rotate, pad_below_m=self.pad_below_m[0],
                                                   pad_below_max_m=self.pad_below_m[1])
        sample_to_world = np.linalg.inv(world_to_sample)
        sample["cam_to_world"] = torch.as_tensor(world_to_sample, dtype=torch.float32) @ sample["cam_to_world"]
        pyramid = self.pyramid.with_origin(origin)
        sample["grid"] = pyramid.finest
        sample["scene"] = name
        for gt_grid in pyramid.grids:
            scene_grid, tsdf, labels = self._gt(name, gt_grid.voxel_size_m)
            t, lab = resample_gt(scene_grid, tsdf, labels, gt_grid, sample_to_world)
            sample[scale_key("tsdf", gt_grid)] = t[None]
            # a scene without semantic ground truth (e.g. a real capture) is all unlabelled (0, ignored by the
            # semantic loss): the samples of every scene carry the same keys, so they mix in one batch
            sample[scale_key("labels", gt_grid)] = lab if lab is not None else torch.zeros(t.shape, dtype=torch.int64)
        return sample


class _BytesLRU:
    """A least-recently-used cache bounded by the bytes of what it holds (values put with their size)."""

    def __init__(self, max_bytes: int) -> None:
        self.max_bytes = max(0, int(max_bytes))
        self.bytes = 0
        self._items: "OrderedDict[Any, Tuple[Any, int]]" = OrderedDict()

    def __len__(self) -> int:
        return len(self._items)

    def get(self, key: Any) -> Any:
        item = self._items.get(key)
        if item is None:
            return None
        self._items.move_to_end(key)
        return item[0]

    def put(self, key: Any, value: Any, nbytes: int) -> None:
        if key in self._items:
            self.bytes -= self._items.pop(key)[1]
        if nbytes > self.max_bytes:
            return
        self._items[key] = (value, int(nbytes))
        self.bytes += int(nbytes)
        while self.bytes > self.max_bytes:
            self.bytes -= self._items.popitem(last=False)[1][1]


def collate_samples(samples: List[Dict[str, Any]]) -> Dict[str, Any]:
    """Stack tensors across samples; grids and scene names become lists."""
    out: Dict[str, Any] = {}
    for key in samples[0]:
        values = [s[key] for s in samples]
        if isinstance(values[0], torch.Tensor):
            out[key] = torch.stack(values)
        else:
            out[key] = values
    if "grid" in out:
        out["grids"] = out.pop("grid")
    return out
