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
