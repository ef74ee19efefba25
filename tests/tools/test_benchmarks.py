"""The benchmark scripts: their reference implementations are right, their variants compose; the research probes
of ``experiments/`` compile and the GPU check runs (tiny, on the CPU)."""

from __future__ import annotations

import json
import py_compile
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "benchmarks"))
sys.path.insert(0, str(ROOT / "experiments"))


def test_dense_reference_equals_backproject():
    from backproject import dense_reference
    from common import K_640, room_cameras

    from atlas.geometry.backproject import backproject_accumulate
    from atlas.geometry.grid import VoxelGrid
    from atlas.geometry.projection import scale_intrinsics

    grid = VoxelGrid((0.013, 0.021, 0.017), 0.25, (64, 64, 17))  # a 16 x 16 x 4.25 m room, coarse voxels
    T = 4
    poses = torch.tensor(room_cameras(T, grid, seed=3))
    K = scale_intrinsics(torch.tensor(K_640), 0.25, 0.25)
    feats = torch.randn(T, 5, 120, 160, generator=torch.Generator().manual_seed(0))
    N = grid.num_voxels
    centres = grid.voxel_centres().reshape(N, 3)
    ref_sum, ref_cnt = torch.zeros(5, N), torch.zeros(N)
    for t in range(T):
        dense_reference(feats[t], K, poses[t], centres, ref_sum, ref_cnt)
    with torch.no_grad():
        s, n = backproject_accumulate(feats, K[None].repeat(T, 1, 1), poses, grid)
    n = n.view(N)
    assert 0.01 < (ref_cnt > 0).float().mean() < 0.9
    # float32 (reference) and float64-based (atlas) projection may disagree on voxels within rounding of a pixel border
    agree = (n == ref_cnt)
    assert agree.float().mean() > 0.9999
    mean = s.permute(1, 2, 3, 0).reshape(N, 5) / n.clamp(min=1)[:, None]
    ref_mean = ref_sum.T / ref_cnt.clamp(min=1)[:, None]
    close = ((mean - ref_mean).abs() < 1e-5).all(1)
    assert close[agree].float().mean() > 0.9999


def test_room_cameras_are_inside_the_room():
    from common import TEST_GRID, room_cameras

    P = room_cameras(50)
    lo = np.asarray(TEST_GRID.origin_m)
    hi = lo + np.asarray(TEST_GRID.extent_m)
    assert ((P[:, :3, 3] > lo) & (P[:, :3, 3] < hi)).all()
    R = P[:, :3, :3]
    assert np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-9) and np.allclose(np.linalg.det(R), 1)


def test_int_tuple_and_peak_memory():
    from common import PeakMemory, int_tuple

    assert int_tuple("400,400,104") == (400, 400, 104) == int_tuple((400, 400, 104)) == int_tuple("400x400x104")
    with PeakMemory() as pm:
        x = torch.ones(64, 1024, 1024)  # 256 MiB
        x += 1
    assert pm.growth_bytes > 200 * 2**20
    del x


def test_runner_lists_every_benchmark(capsys, monkeypatch):
    import run_all

    from atlas.runtime import precision

    monkeypatch.setattr(precision, "native_bf16", lambda device_type="cpu": (True, "pretended"))
    run_all.main(["dry_run=true"])
    printed = capsys.readouterr().out
    for name in run_all.BENCHMARKS:
        assert f"benchmarks/{name}.py" in printed
    # without native bf16 the bf16-kernel benchmarks are skipped, each with the reason; the rest still run
    monkeypatch.setattr(precision, "native_bf16", lambda device_type="cpu": (False, "no bf16 here"))
    run_all.main(["dry_run=true"])
    printed = capsys.readouterr().out
    for name in run_all.BENCHMARKS:
        if name in run_all.BF16_ONLY:
            assert f"skipping {name}: no bf16 here" in printed and f"benchmarks/{name}.py" not in printed
        else:
            assert f"benchmarks/{name}.py" in printed
    with pytest.raises(SystemExit, match="unknown benchmark"):
        run_all.main(["only=nope", "dry_run=true"])


def test_every_recipe_variant_composes():
    """The one table of variants that train_speed, train_step_parts and seeded_losses run names overrides the current
    config knows, and each of the three reads its variants from it (an unknown name stops it before any work)."""
    import seeded_losses
    import train_speed
    import train_step_parts
    from hydra import compose, initialize_config_dir
    from trees import RECIPE_VARIANTS

    for name, overrides in RECIPE_VARIANTS.items():
        with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
            compose("train", overrides=["experiment=synthetic_cpu", *overrides])
    for script in (train_speed, train_step_parts, seeded_losses):
        with pytest.raises(SystemExit, match="unknown variant"):
            script.main(["variants=[recipe,nope]"])


def test_the_research_probes_compile(tmp_path):
    """``experiments/`` holds the probes the docs cite; they are not run by the tests, but they must still parse."""
    probes = sorted((ROOT / "experiments").glob("*.py"))
    assert len(probes) >= 7, probes
    for path in probes:
        py_compile.compile(str(path), cfile=str(tmp_path / (path.stem + ".pyc")), doraise=True)


def test_gpu_check_script_parses():
    assert subprocess.run(["bash", "-n", str(ROOT / "experiments" / "gpu_check.sh")], check=False).returncode == 0


@pytest.mark.slow
def test_gpu_check_dry_run_on_cpu(tmp_path):
    import gpu_check

    gpu_check.main(["dry_run=true", f"out={tmp_path}"])
    report = json.loads((tmp_path / "gpu_check.json").read_text())
    assert report["dry_run"] and report["device"] == "cpu"
    t = report["timing"]
    assert "error" not in t and t["per_frame_s"] > 0, t
    assert t["per_sequence_dense_s"] > 0 and t["per_sequence_tiled_s"] > 0, t
    tr = report["train"]
    assert "error" not in tr, tr.get("traceback")
    assert tr["median_step_s"] > 0 and tr["finite"]
    assert "GPU check" in (tmp_path / "gpu_check.md").read_text()


def test_learning_curve_summary_is_the_mean_and_spread_over_seeds(tmp_path):
    from learning_curve import summarise

    def variant(name, f_by_seed):
        return {"name": name, "overrides": [f"x={name}"], "protocol": "atlas_fixed", "seeds": {
            str(s): {"train_wall_s": 120.0, "steps": {"400": {"F": f, "L1": 1 - f}, "800": {"F": f + 0.1, "L1": 0.9 - f}}}
            for s, f in enumerate(f_by_seed)}}

    (tmp_path / "a.json").write_text(json.dumps(variant("a", [0.2, 0.4, 0.3])))
    b = variant("b", [0.5])
    for step in b["seeds"]["0"]["steps"].values():  # a run with a semantic head records mIoU too
        step["mIoU"] = step["F"] / 5
    (tmp_path / "b.json").write_text(json.dumps(b))
    summarise(tmp_path)
    table = (tmp_path / "table.md").read_text()
    assert "| a | 400 | 0.300 ± 0.100 | 0.700 ± 0.100 | — | 3 |" in table  # sample std of 0.2, 0.4, 0.3
    assert "| a | 800 | 0.400 ± 0.100 | 0.600 ± 0.100 | — | 3 | 2.0 |" in table  # wall minutes on the last step
    assert "| b | 400 | 0.500 ± 0.000 | 0.500 ± 0.000 | 0.100 ± 0.000 | 1 |" in table
    png = (tmp_path / "curves.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000


def test_tagged_results_and_the_baseline_worktree(tmp_path):
    """The comparison benchmarks read a run's result from its last tagged line (a failed run, or none, raises and
    names the log, which holds the output), and check out a baseline commit into a worktree removed afterwards."""
    from trees import baseline_worktree, run_tagged, tagged_result

    log = tmp_path / "runs.log"
    assert tagged_result("noise\nRESULT {\"a\": 1}\nRESULT {\"a\": 2}\n", "RESULT", 0, log, "first") == {"a": 2}
    for text, code in (("RESULT {\"a\": 1}", 1), ("RESULTS {\"a\": 1}", 0)):
        with pytest.raises(RuntimeError, match="runs.log"):
            tagged_result(text, "RESULT", code, log, "bad")
    assert "### first" in log.read_text() and "### bad" in log.read_text()
    runner = "import json, os, sys; print('OUT ' + json.dumps([os.environ['PYTHONPATH'], int(sys.argv[1])]))"
    got = run_tagged(ROOT, runner, [7], "OUT", log, "env")
    assert got == [str(ROOT), 7]
    with baseline_worktree("HEAD") as tree:
        assert (tree / "atlas" / "__init__.py").is_file()
    assert not tree.exists()


def test_neighbour_is_another_process_to_a_sibling():
    """The benchmarks' busy neighbour is counted by the thread policy of a process started beside it."""
    from trees import Neighbour

    code = ("import time; from atlas.runtime.threads import CpuSampler; s = CpuSampler(); time.sleep(0.6); "
            "print(s.others_busy())")
    with Neighbour():
        out = subprocess.run([sys.executable, "-c", code], cwd=str(ROOT), capture_output=True, text=True, check=True)
    assert float(out.stdout.strip().splitlines()[-1]) > 0.5


@pytest.mark.slow
def test_reconstruct_neighbour_reports_both_sides(tmp_path):
    import reconstruct_neighbour

    report = reconstruct_neighbour.main(["pairs=1", f"out={tmp_path}"])
    assert len(report["runs"]["alone"]) == len(report["runs"]["neighbour"]) == 1
    for key in ("wall_s", "compute_s"):
        assert report[key]["alone"] > 0 and report[key]["neighbour"] > 0 and len(report[key]["pair_slowdowns"]) == 1
    assert all(r["threads"] >= 1 for side in report["runs"].values() for r in side)
    assert "slowdown" in (tmp_path / "reconstruct_neighbour.md").read_text()


def test_pose_noise_benchmark_perturbs_each_frame_by_its_own_draw(tmp_path) -> None:
    """benchmarks/pose_noise_cue.py: within the block every frame's pose is off by its own (seed, frame) draw,
    the same whatever the order of reading; outside it the poses are the files' again."""
    from pose_noise_cue import perturbed_scene_poses

    from atlas.data.scenes import load_frames

    from atlas.data.scene import SceneFolder
    from atlas.data.synthetic import generate_scenes

    (scene_dir,) = generate_scenes(tmp_path, 1, seed=4, gt_voxel_sizes_m=[], width=32, height=24, num_frames=4)
    scene = SceneFolder(scene_dir)
    exact = [scene.read_pose(i) for i in scene.frame_ids]
    with perturbed_scene_poses(0.5, 0.01, seed=3):
        forward = [scene.read_pose(i) for i in scene.frame_ids]
        backward = [scene.read_pose(i) for i in reversed(scene.frame_ids)][::-1]
    for e, f, b in zip(exact, forward, backward):
        np.testing.assert_array_equal(f, b)
        assert 0 < np.abs(f[:3, 3] - e[:3, 3]).max() < 0.1
        # a rotation about the centre: as orthonormal as the file's own (its text keeps a few digits)
        np.testing.assert_allclose(f[:3, :3] @ f[:3, :3].T, e[:3, :3] @ e[:3, :3].T, atol=1e-7)
    np.testing.assert_array_equal(scene.read_pose(scene.frame_ids[0]), exact[0])
    with perturbed_scene_poses(0.0, 0.0, seed=3):  # level 0: the files' poses
        np.testing.assert_array_equal(scene.read_pose(scene.frame_ids[1]), exact[1])
    noise = perturbed_scene_poses(0.5, 0.01, seed=3)
    with noise:  # frames read inside the block, and frames read outside and perturbed after: the same poses
        inside = load_frames(scene, list(scene.frame_ids), (32, 24))["cam_to_world"]
    after = noise.frames(list(scene.frame_ids), load_frames(scene, list(scene.frame_ids), (32, 24))["cam_to_world"])
    np.testing.assert_allclose(inside.numpy(), np.stack(forward), atol=1e-6)
    np.testing.assert_allclose(after.numpy(), inside.numpy(), atol=1e-6)
