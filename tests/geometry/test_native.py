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


@pytest.mark.parametrize("n, parts", [(1, 4), (5, 2), (100, 3), (7, 7), (3, 8)])
def test_parallel_ranges_cover_in_order(n, parts):
    rng = np.random.default_rng(n)
    w = rng.integers(0, 50, n)
    ranges = native.parallel_ranges(torch.tensor(np.cumsum(w)), parts)
    assert ranges[0][0] == 0 and ranges[-1][1] == n
    assert all(a < b for a, b in ranges) and all(r[1] == s[0] for r, s in zip(ranges, ranges[1:]))
    assert len(ranges) <= min(n, parts)
    if n >= parts and w.min() > 0:  # balanced to within one item's weight
        totals = [w[a:b].sum() for a, b in ranges]
        assert max(totals) - min(totals) <= 2 * w.max()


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
