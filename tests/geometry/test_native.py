"""The optional compiled back-projection kernel: build, cache, fallback, thread split."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch
from geometry_helpers import look_at

from atlas.geometry import native
from atlas.geometry.backproject import backproject_accumulate
from atlas.geometry.grid import VoxelGrid


@pytest.fixture
def fresh_state(monkeypatch):
    """A private kernel state (the module caches the loaded library per process)."""
    monkeypatch.setattr(native, "_state", {})
    return native._state


def test_kernel_builds_where_required():
    """CI sets ATLAS_REQUIRE_NATIVE=1: there the kernel must build, so the fast path is what gets tested."""
    if os.environ.get("ATLAS_REQUIRE_NATIVE") != "1" and native.kernel() is None:
        pytest.skip("no C compiler here")
    assert native.kernel() is not None


def test_cache_is_reused_and_atomic(tmp_path, monkeypatch, fresh_state):
    if native._compiler() is None:
        pytest.skip("no C compiler here")
    monkeypatch.setenv("ATLAS_CACHE_DIR", str(tmp_path / "cache"))
    lib = native.kernel()
    assert lib is not None
    built = sorted((tmp_path / "cache").iterdir())
    assert len(built) == 1 and built[0].name.startswith("atlas_native_") and built[0].suffix == ".so"
    mtime = built[0].stat().st_mtime_ns
    fresh_state.clear()
    assert native.kernel() is not None  # loaded from the cache, not rebuilt
    assert sorted((tmp_path / "cache").iterdir()) == built and built[0].stat().st_mtime_ns == mtime


def test_damaged_cache_file_is_rebuilt(tmp_path, monkeypatch, fresh_state):
    """A cached file that does not load (e.g. copied from another machine) is rebuilt, not a fallback."""
    cc = native._compiler()
    if cc is None:
        pytest.skip("no C compiler here")
    monkeypatch.setenv("ATLAS_CACHE_DIR", str(tmp_path))
    built = native._build(cc, tmp_path)  # built, never loaded by this process
    damaged = tmp_path / "damaged"
    damaged.write_bytes(b"not a shared object")
    os.replace(damaged, built)  # replaced by rename, as anything here writes: never in place
    assert native.kernel() is not None
    assert built.stat().st_size > 1000  # a real shared object again


def test_disabled_by_environment(monkeypatch, fresh_state):
    monkeypatch.setenv("ATLAS_NATIVE", "0")
    assert native.kernel() is None


def test_missing_compiler_falls_back_with_one_warning(monkeypatch, fresh_state, tmp_path):
    monkeypatch.setenv("ATLAS_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(native, "_compiler", lambda: None)
    with pytest.warns(RuntimeWarning, match="no C compiler"):
        assert native.kernel() is None
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert native.kernel() is None  # decided once per process


def test_failing_compile_falls_back_and_leaves_nothing(monkeypatch, fresh_state, tmp_path):
    """A compiler that fails: a warning naming the command, no partial file in the cache, and the PyTorch path."""
    fake = tmp_path / "bin" / "cc"
    fake.parent.mkdir()
    fake.write_text("#!/bin/sh\necho 'fatal: broken compiler' >&2\nexit 1\n")
    fake.chmod(0o755)
    monkeypatch.setattr(native, "_compiler", lambda: str(fake))
    monkeypatch.setenv("ATLAS_CACHE_DIR", str(tmp_path / "cache"))
    with pytest.warns(RuntimeWarning, match="broken compiler"):
        assert native.kernel() is None
    assert list((tmp_path / "cache").iterdir()) == []
    # back-projection still works (through the PyTorch path)
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.1, (10, 10, 8))
    K = torch.tensor([[[8.0, 0, 7.5], [0, 8.0, 5.5], [0, 0, 1]]], dtype=torch.float64)
    P = torch.tensor(look_at(np.array([0.5, -1.0, 0.4]), np.array([0.5, 0.5, 0.4])))[None]
    with torch.no_grad():
        s, n = backproject_accumulate(torch.ones(1, 3, 12, 16), K, P, grid)
    assert int(n.sum()) > 50 and torch.equal(s[0], n[0])


def test_kernels_share_pytorchs_openmp_runtime():
    """Where PyTorch runs on libgomp, the kernels are built with OpenMP and loaded against that same runtime: one
    libgomp in the process, so their loops run on PyTorch's threads instead of competing with them."""
    lib = native.kernel()
    if lib is None or not native._openmp_flags():
        pytest.skip("no kernel, or PyTorch's parallel backend is not libgomp here")
    assert lib.atlas_openmp() == 1
    with open("/proc/self/maps") as f:
        runtimes = {line.split()[-1] for line in f if "libgomp" in line or "libomp" in line or "libiomp" in line}
    assert len(runtimes) == 1, runtimes


@pytest.mark.skipif(native.kernel() is None, reason="no C compiler")
@pytest.mark.parametrize("threads", [1, 2, 3])
def test_both_thread_splits_equal_the_pytorch_path(monkeypatch, threads):
    """run_loop's two splits (OpenMP's shared loop; Python threads taking every ``threads``-th slab or ray) give the
    PyTorch path's back-projection and fusion bit for bit, and the same ray depths."""
    import atlas.geometry.backproject as bp
    from atlas.geometry.fusion import fuse_depth_tsdf
    from atlas.geometry.ray_cost import ray_argmin_depth

    grid = VoxelGrid((-0.4, -0.3, -0.2), 0.06, (23, 19, 13))
    rng = np.random.default_rng(5)
    T, h, w = 6, 15, 20
    K = torch.tensor([[[rng.uniform(10, 18), 0, 9.5], [0, rng.uniform(10, 18), 7.0], [0, 0, 1]] for _ in range(T)])
    centre = np.asarray(grid.origin_m) + 0.5 * 0.06 * np.asarray(grid.dims)
    P = torch.tensor(np.stack([look_at(centre + rng.normal(size=3) * 0.5, centre + rng.normal(size=3) * 0.2)
                               for _ in range(T)]))
    feats = torch.randn(T, 4, h, w, generator=torch.Generator().manual_seed(5))
    depth = torch.tensor(rng.uniform(0.1, 1.2, (T, h, w)), dtype=torch.float32)
    cost = torch.rand(grid.dims, generator=torch.Generator().manual_seed(6))
    count = torch.full(grid.dims, 5.0)

    def run(path):
        monkeypatch.setattr(bp, "_USE_NATIVE", path != "torch")
        with torch.no_grad():
            s, n = backproject_accumulate(feats, K, P, grid)
        fused = fuse_depth_tsdf(depth, K, P, grid, use_native=path != "torch")
        d, b = ray_argmin_depth(cost, count, grid, K, P, (h, w), use_native=path != "torch")
        return s, n, fused[0], fused[1], d

    want = run("torch")
    monkeypatch.setattr(torch, "get_num_threads", lambda: threads)
    lib = native.kernel()
    for openmp in (bool(lib.atlas_openmp()), False):
        monkeypatch.setitem(native._state, ("openmp", id(lib)), openmp)
        got = run("native")
        for a, b in zip(want[:4], got[:4]):
            assert torch.equal(a, b), openmp
        assert int(want[1].sum()) > 500 and int((want[3] > 0).sum()) > 200
        close = (got[4] - want[4]).abs() < 1e-4  # the march: float64 in the kernel, float32 in PyTorch
        assert float(close.float().mean()) > 0.99


def test_choose_follows_use_native():
    """``use_native``: False is the PyTorch path, True insists on the kernel (an error naming the caller where it
    cannot run), None takes the kernel on the CPU when there is one."""
    import pytest

    from atlas.geometry import native as nat

    assert nat.choose(False, "cpu", "f") is None
    assert nat.choose(None, "cpu", "f") is nat.kernel()
    assert nat.choose(None, "meta", "f") is None
    with pytest.raises(RuntimeError, match=r"f\(use_native=True\)"):
        nat.choose(True, "meta", "f")


def _march_reference(vol, origin, vox, rays, cent, n, zs, k0, k1, step):
    """The ray march of ``atlas_ray_march`` written out in Python floats (IEEE doubles, the kernel's operations in
    its order), one ray and one sample at a time over each frame's whole stretch ``zs[k0[t]..k1[t]]`` (the kernel
    skips a prefix and suffix that cannot hold a candidate)."""
    import math

    X, Y, Z = vol.shape[:3]
    depth = np.zeros(len(rays), np.float32)
    best = np.full(len(rays), np.inf, np.float32)
    for r in range(len(rays)):
        t = r // n
        ka, kz = int(k0[t]), int(k1[t])
        if kz - ka < 2:
            continue
        a = [(float(cent[t][i]) - float(origin[i])) / vox for i in range(3)]
        b = [float(rays[r][i]) / vox for i in range(3)]
        bmin = before = after = prev = math.inf
        kb, want_after = -1, False
        for k in range(ka, kz + 1):
            z = float(zs[k])
            p = [a[i] + z * b[i] for i in range(3)]
            f = [math.floor(q) for q in p]
            frac = [p[i] - f[i] for i in range(3)]
            ix, iy, iz = (int(q) for q in f)
            s0 = s1 = 0.0
            if -1 <= ix < X and -1 <= iy < Y and -1 <= iz < Z:
                for dx in (0, 1):
                    if not 0 <= ix + dx < X:
                        continue
                    wx = frac[0] if dx else 1.0 - frac[0]
                    for dy in (0, 1):
                        if not 0 <= iy + dy < Y:
                            continue
                        wxy = wx * (frac[1] if dy else 1.0 - frac[1])
                        for dz in (0, 1):
                            if not 0 <= iz + dz < Z:
                                continue
                            wgt = wxy * (frac[2] if dz else 1.0 - frac[2])
                            s0 += wgt * float(vol[ix + dx, iy + dy, iz + dz, 0])
                            s1 += wgt * float(vol[ix + dx, iy + dy, iz + dz, 1])
            cost = s0 / (s1 if s1 > 0.5 else 0.5) if s1 >= 0.5 else math.inf
            if want_after:
                after, want_after = cost, False
            if cost < bmin:
                bmin, kb, before, after, want_after = cost, k, prev, math.inf, True
            prev = cost
        kl, D = kb - ka, kz - ka + 1
        if kb < 0 or kl < 1 or kl > D - 2 or not math.isfinite(before) or not math.isfinite(after):
            continue
        den = before - 2.0 * bmin + after
        off = 0.0
        if den > 1e-12:
            off = min(max(0.5 * (before - after) / den, -0.5), 0.5)
        depth[r] = float(zs[ka]) + step * (float(kl) + off)
        best[r] = bmin
    return depth, best


@pytest.mark.skipif(native.kernel() is None, reason="no C compiler")
def test_ray_march_kernel_equals_a_step_by_step_reference():
    """The compiled march (its unrolled path for samples whose eight corners are inside the grid, and the checked
    path at the grid's edge and outside it) gives, bit for bit, the depths and least costs of the march written
    out in Python doubles; rays start inside, outside and across the grid, and the candidate weight varies, so
    samples are candidates, partial candidates and none."""
    from atlas.geometry.ray_cost import _lattice_spans, _march_native

    grid = VoxelGrid((-0.4, -0.3, -0.2), 0.06, (13, 11, 9))
    rng = np.random.default_rng(11)
    T, h, w = 4, 5, 7
    K = torch.tensor([[[rng.uniform(5, 8), 0, 3.0], [0, rng.uniform(5, 8), 2.0], [0, 0, 1]] for _ in range(T)],
                     dtype=torch.float64)
    centre = np.asarray(grid.origin_m) + 0.5 * 0.06 * np.asarray(grid.dims)
    eyes = [centre + np.array([0.1, 0.05, 0.0]), centre + np.array([0.9, -0.6, 0.3]),
            centre + np.array([-0.7, 0.8, -0.2]), centre + np.array([0.05, -1.2, 0.6])]
    P = torch.tensor(np.stack([look_at(e, centre + rng.normal(size=3) * 0.1) for e in eyes]))
    cost = torch.rand(grid.dims, generator=torch.Generator().manual_seed(3))
    candidate = (torch.rand(grid.dims, generator=torch.Generator().manual_seed(4)) > 0.25).float()
    vol = torch.stack([cost * candidate, candidate], -1)
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")
    pix = torch.stack([u.reshape(-1), v.reshape(-1), torch.ones(h * w, dtype=torch.float64)], 0)
    rays = P[:, :3, :3] @ torch.linalg.solve(K, pix)  # (T, 3, hw) world ray per unit depth
    step, z0 = 0.03, 0.05
    zs = torch.arange(z0, 2.0 + 1e-9, step, dtype=torch.float32)
    lo = torch.as_tensor(grid.origin_m, dtype=torch.float64) - grid.voxel_size_m
    hi = lo + grid.voxel_size_m * (torch.as_tensor(grid.dims, dtype=torch.float64) + 1)
    spans = _lattice_spans(P[:, :3, 3], rays, lo, hi, z0, step, len(zs))
    depth, best = _march_native(native.kernel(), vol, grid, rays, P[:, :3, 3], zs, spans, step, h, w)
    want_d, want_b = _march_reference(vol.numpy(), grid.origin_m, grid.voxel_size_m,
                                      rays.permute(0, 2, 1).reshape(-1, 3).numpy(), P[:, :3, 3].numpy(), h * w,
                                      zs.numpy(), [s[0] for s in spans], [s[1] for s in spans], step)
    np.testing.assert_array_equal(depth.reshape(-1).numpy(), want_d)
    np.testing.assert_array_equal(best.reshape(-1).numpy(), want_b)
    assert int((want_d > 0).sum()) > 40 and int((want_d == 0).sum()) > 5  # rays with and without a depth
