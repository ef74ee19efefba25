"""The reconstruction grid is fitted to what the cameras observe and capped with a message."""

import numpy as np
import pytest

from atlas.inference.reconstruction import estimate_memory_bytes, fit_grid, frustum_points
from geometry_helpers import look_at


def _cameras(xs):
    K = np.array([[100.0, 0, 80], [0, 100.0, 60], [0, 0, 1]])
    poses = np.stack([look_at((x, 0.0, 1.5), (x + 1.0, 0.0, 1.0)) for x in xs])
    return np.repeat(K[None], len(xs), 0), poses


def test_grid_covers_the_frusta_and_is_divisible():
    K, P = _cameras([0.0, 0.5, 1.0])
    grid, notes = fit_grid(K, P, 160, 120, 0.08, multiple=8, fit_depth_m=3.0)
    assert notes == []
    assert all(d % 8 == 0 for d in grid.dims)
    pts = frustum_points(K, P, 160, 120, [0.1, 1.5, 3.0])
    ijk = grid.world_to_voxel(pts)
    assert (ijk >= -0.5).all() and (ijk <= np.array(grid.dims) - 0.5).all()


def test_grid_larger_than_the_cap_is_clipped_and_says_so():
    K, P = _cameras(np.linspace(0.0, 30.0, 20))
    grid, notes = fit_grid(K, P, 160, 120, 0.08, multiple=8, max_extent_m=(16.0, 16.0, 4.16))
    assert len(notes) == 1 and notes[0].startswith("x:") and "clipped" in notes[0]
    assert grid.extent_m[0] <= 16.0 + 8 * 0.08
    assert estimate_memory_bytes(grid, 32, [32, 64, 128]) > grid.memory_bytes(32)


def test_fitted_grid_is_on_the_gt_lattice_so_l1_does_not_move_with_the_offset(tmp_path):
    """The same geometry fitted with different sub-voxel offsets scores the same TSDF L1 (defect: up to 0.42 voxel)."""
    import numpy as np

    from atlas.data.scene import SceneFolder
    from atlas.data.synthetic import generate_scene
    from atlas.evaluation.scene_eval import SceneEvaluator
    from atlas.inference.reconstruction import fit_grid

    vs = 0.16
    scene_dir = generate_scene(tmp_path, 5, name="room", num_frames=16, width=64, height=48, gt_voxel_sizes_m=[vs])
    scene = SceneFolder(scene_dir)
    poses = scene.poses()
    K = np.stack([scene.intrinsics_color] * len(poses))
    ev = SceneEvaluator(str(scene_dir), vs)
    gt_origin = np.asarray(ev.gt_grid.origin_m) if hasattr(ev, "gt_grid") else None
    l1 = {}
    for snap in (True, False):
        for depth in (2.93, 3.0, 3.05, 3.11):  # the fitted extent, hence the unsnapped origin, moves by fractions of a voxel
            grid, _ = fit_grid(K, poses, 64, 48, vs, fit_depth_m=depth, snap=snap)
            frac = np.asarray(grid.origin_m) / vs - np.round(np.asarray(grid.origin_m) / vs)
            if snap:
                assert np.abs(frac).max() < 1e-9
                if gt_origin is not None:
                    off = (np.asarray(grid.origin_m) - gt_origin) / vs
                    assert np.abs(off - np.round(off)).max() < 1e-6
            l1.setdefault(snap, []).append(ev.fusion_upper_bound(grid)["l1"])
    assert max(l1[True]) - min(l1[True]) < 1e-6 * max(1.0, max(l1[True]))
    assert max(l1[False]) - min(l1[False]) > 10 * (max(l1[True]) - min(l1[True]) + 1e-9)


def test_mesh_mask_keeps_the_voxels_seen_and_near_the_prior():
    from atlas.inference.reconstruction import mesh_mask

    rng = np.random.default_rng(0)
    views = rng.integers(0, 4, size=(6, 5, 4)).astype(np.uint16)
    reached = np.zeros((6, 5, 4), bool)
    reached[2, 2, 1] = True
    every = np.stack(np.meshgrid(*[np.arange(n) for n in reached.shape], indexing="ij"), -1)
    near1 = np.abs(every - np.array([2, 2, 1])).sum(-1) <= 1
    assert np.array_equal(mesh_mask(views, reached, 2, 1), (views >= 2) & near1)
    assert np.array_equal(mesh_mask(views, reached, 0, 1), near1)
    assert np.array_equal(mesh_mask(views, reached, 0, 0), reached)
    assert np.array_equal(mesh_mask(views, None, 2, 1), views >= 2)  # no prior: the views alone
    assert np.array_equal(mesh_mask(views, reached, 1, None), views >= 1)  # off
    assert mesh_mask(views, None, 0, 1) is None  # every cell
    for bad in (-1, 1.5):
        with pytest.raises(ValueError, match="mesh_near_prior_vox"):
            mesh_mask(views, reached, 1, bad)


def test_prior_reached_counts_the_frames_behind_the_confidence():
    import torch

    from atlas.accumulators.ray_cue import frames_confidence
    from atlas.inference.reconstruction import prior_reached

    frames = torch.arange(0, 301, dtype=torch.float32)  # w frames fused the voxel: the accumulator's confidence
    # reconstruction keeps the volume in float32; even bf16 (8 bits of mantissa) resolves the small counts
    for dtype, counts in ((torch.float32, (1, 2, 4, 8, 50, 300)), (torch.bfloat16, (1, 2, 4, 8))):
        confidence = frames_confidence(frames).to(dtype).float().numpy()
        for m in counts:
            assert np.array_equal(prior_reached(confidence, m), frames.numpy() >= m), (dtype, m)
    assert np.array_equal(prior_reached(frames_confidence(frames).numpy(), 1), frames.numpy() > 0)  # 1 = any
    assert float(frames_confidence(torch.tensor(1.0))) == pytest.approx(1 / 3)
    for bad in (0, -2, 2.5, True):
        with pytest.raises(ValueError, match="mesh_prior_min_frames"):
            prior_reached(np.zeros(3), bad)


def test_the_meshing_defaults_agree_between_the_configs_and_the_functions():
    # reconstruct.py, evaluate.py ckpt=... and the Python API must mesh the same way unless told otherwise
    import inspect
    from pathlib import Path

    from omegaconf import OmegaConf

    from atlas.inference.reconstruction import reconstruct_scene
    from atlas.inference.run import RECONSTRUCT_KEYS, reconstruct_all

    conf = Path(__file__).resolve().parents[2] / "conf"
    reconstruct = OmegaConf.load(conf / "reconstruct.yaml")
    evaluate = OmegaConf.load(conf / "tools" / "evaluate.yaml").reconstruct
    for fn in (reconstruct_scene, reconstruct_all):
        params = inspect.signature(fn).parameters
        for key in RECONSTRUCT_KEYS:
            assert reconstruct[key] == evaluate[key] == params[key].default, (fn.__name__, key)
