"""Small compiled kernels for CPU hot loops: the back-projection and the ray march (optional, built on first use).

Nearest-pixel back-projection without autograd is one pass over the voxels in
view: project, test, add ``C`` floats. In PyTorch that pass is a dozen
full-size temporaries (candidates, pixel indices, a gathered feature buffer)
and several passes over memory per frame; in C it is one loop that reads and
writes each in-view voxel's sum once, which is what the memory-traffic bound
of ``benchmarks/backproject.py`` counts.

The kernel is plain C99 (no PyTorch headers, no build step at install time):
on first use it is compiled with the system C compiler (``$CC``, else ``cc``
or ``gcc``) into a per-user cache directory and loaded with :mod:`ctypes`;
calls release the GIL, so frames are split across ``torch.get_num_threads()``
Python threads. The arithmetic is the same float32 sequence as the PyTorch
path (``-ffp-contract=off``, no fast-math), so both give bit-identical sums,
counts and in-view sets (tested).

When there is no compiler, the compile fails, or ``ATLAS_NATIVE=0`` is set,
:func:`kernel` returns ``None`` once with a warning and the PyTorch path runs
instead. The cache is ``$ATLAS_CACHE_DIR``, else ``$XDG_CACHE_HOME/atlas``,
else ``~/.cache/atlas``; the shared object's name holds a hash of the source,
the flags, the compiler and the CPU's feature flags (``-march=native`` code is
never loaded on a machine it was not built for). It is written to a temporary
name and renamed into place, so concurrent first uses (DDP ranks, loader
workers) cannot load a half-written file.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import threading
import warnings
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import List, Optional

import torch

__all__ = ["kernel", "choose", "cache_dir", "parallel_ranges", "run_parallel"]

_SOURCE = r"""
#include <stdint.h>
#include <math.h>

/* The voxel of column term (a0, a1, a2) and k term (t0, t1, t2) in a w x h map: its depth *z and the index
 * v * w + u of its nearest pixel, or -1 when it is not in view. In view: z > 0 and the nearest pixel inside
 * the map, -0.5 <= u < w - 0.5 and -0.5 <= v < h - 0.5, with u = (a0 + t0) / z in float32. The pixel is
 * clamped as the PyTorch path clamps it (never out of the map, whatever the rounding). */
static inline int64_t view_pixel(float a0, float a1, float a2, float t0, float t1, float t2,
                                 int64_t h, int64_t w, float *z_out)
{
    const float z = a2 + t2;
    const float u = (a0 + t0) / z;
    const float v = (a1 + t1) / z;
    if (!(z > 0.0f) || !(u >= -0.5f) || !(u < (float)w - 0.5f) || !(v >= -0.5f) || !(v < (float)h - 0.5f))
        return -1;
    int64_t pu = (int64_t)floorf(u + 0.5f);
    int64_t pv = (int64_t)floorf(v + 0.5f);
    pu = pu < 0 ? 0 : (pu > w - 1 ? w - 1 : pu);
    pv = pv < 0 ? 0 : (pv > h - 1 ? h - 1 : pv);
    *z_out = z;
    return pv * w + pu;
}

/* Nearest-pixel back-projection of one frame into a channels-last sum, for the columns [c0, c1).
 *
 * sum: (voxels, C) float32; cnt: (voxels,) float32; feat: (h * w, C) float32, row = v * w + u.
 * Column c holds the voxels base[c] + k for k in klo[c]..khi[c] (inclusive, absolute k).
 * ct: (3, ncols) float32, the i + j part of (u z, v z, z) of each column;
 * tk: (3, nk) float32, the k part (with the constant), indexed by k - kbox0.
 * The voxels in view and their pixels: view_pixel.
 * Returns the number of voxels added.
 */
int64_t atlas_bp_nearest_f32(float *restrict sum, float *restrict cnt, const float *restrict feat,
                             int64_t C, int64_t h, int64_t w,
                             const int64_t *restrict base, const int64_t *restrict klo,
                             const int64_t *restrict khi, const float *restrict ct, int64_t ncols,
                             const float *restrict tk, int64_t nk, int64_t kbox0,
                             int64_t c0, int64_t c1)
{
    const float *restrict tk0 = tk, *restrict tk1 = tk + nk, *restrict tk2 = tk + 2 * nk;
    int64_t added = 0;
    for (int64_t c = c0; c < c1; ++c) {
        const float a0 = ct[c], a1 = ct[ncols + c], a2 = ct[2 * ncols + c];
        const int64_t b = base[c];
        for (int64_t k = klo[c]; k <= khi[c]; ++k) {
            const int64_t r = k - kbox0;
            float z;
            const int64_t pix = view_pixel(a0, a1, a2, tk0[r], tk1[r], tk2[r], h, w, &z);
            if (pix < 0)
                continue;
            const float *restrict src = feat + pix * C;
            float *restrict dst = sum + (b + k) * C;
            for (int64_t q = 0; q < C; ++q)
                dst[q] += src[q];
            cnt[b + k] += 1.0f;
            ++added;
        }
    }
    return added;
}

/* TSDF fusion of one depth map for the columns [c0, c1): the voxels in view are those of
 * atlas_bp_nearest_f32 (same columns, same float32 projection and inside test); a voxel takes the
 * depth d of its nearest pixel and, where d > 0 and sdf = z - d < trunc, adds clamp(sdf / trunc, -1, 1)
 * to tsum and 1 to wsum, all in float32 as atlas.geometry.fusion.fuse_depth_tsdf's PyTorch path.
 * Returns the number of voxels updated.
 */
int64_t atlas_fuse_nearest_f32(float *restrict tsum, float *restrict wsum, const float *restrict depth,
                               int64_t h, int64_t w, float trunc,
                               const int64_t *restrict base, const int64_t *restrict klo,
                               const int64_t *restrict khi, const float *restrict ct, int64_t ncols,
                               const float *restrict tk, int64_t nk, int64_t kbox0,
                               int64_t c0, int64_t c1)
{
    const float *restrict tk0 = tk, *restrict tk1 = tk + nk, *restrict tk2 = tk + 2 * nk;
    int64_t added = 0;
    for (int64_t c = c0; c < c1; ++c) {
        const float a0 = ct[c], a1 = ct[ncols + c], a2 = ct[2 * ncols + c];
        const int64_t b = base[c];
        for (int64_t k = klo[c]; k <= khi[c]; ++k) {
            const int64_t r = k - kbox0;
            float z;
            const int64_t pix = view_pixel(a0, a1, a2, tk0[r], tk1[r], tk2[r], h, w, &z);
            if (pix < 0)
                continue;
            const float d = depth[pix];
            const float sdf = z - d;
            if (!(d > 0.0f) || !(sdf < trunc))
                continue;
            float q = sdf / trunc;
            q = q < -1.0f ? -1.0f : (q > 1.0f ? 1.0f : q);
            tsum[b + k] += q;
            wsum[b + k] += 1.0f;
            ++added;
        }
    }
    return added;
}

/* Least-cost depth along rays [r0, r1) of T frames with n rays each (ray r belongs to frame r / n): the
 * march of atlas.geometry.ray_cost.ray_argmin_depth, one ray at a time, in double precision.
 *
 * vol: (X, Y, Z, 2) float32, per voxel (cost * candidate, candidate), sampled trilinearly with voxel
 * centres at origin + vox * (i, j, k) and zero outside the grid; a sample is a candidate where the
 * candidate weight is >= 0.5, its cost then the renormalised s0 / max(s1, 0.5), else +inf.
 * rays: (T * n, 3) double, world direction per unit depth; cent: (T, 3) double, camera centres.
 * zs: the lattice depths (float32); frame t samples zs[k0[t]..k1[t]] (fewer than 3: no depth).
 * The least cost's sample k (the first of equals) with finite neighbours and not the first or last
 * sample is refined by the parabola through its neighbours (offset clamped to half a step):
 * depth = zs[k0] + step * (k - k0 + offset), best = the least cost; else depth 0 and best +inf.
 * Returns the number of rays given a depth.
 */
int64_t atlas_ray_march(const float *restrict vol, int64_t X, int64_t Y, int64_t Z,
                     const double *restrict origin, double vox,
                     const double *restrict rays, const double *restrict cent, int64_t n,
                     const float *restrict zs, const int64_t *restrict k0, const int64_t *restrict k1,
                     double step, float *restrict depth, float *restrict best, int64_t r0, int64_t r1)
{
    const int64_t sy = Z * 2, sx = Y * Z * 2;
    int64_t found = 0;
    for (int64_t r = r0; r < r1; ++r) {
        const int64_t t = r / n;
        const double *ray = rays + 3 * r, *c = cent + 3 * t;
        depth[r] = 0.0f;
        best[r] = INFINITY;
        const int64_t ka = k0[t], kz = k1[t];
        if (kz - ka < 2)
            continue;
        double bmin = INFINITY, before = INFINITY, after = INFINITY, prev = INFINITY;
        int64_t kb = -1;
        int want_after = 0;
        /* the sample at depth z is at a + z b in voxel units */
        const double a0 = (c[0] - origin[0]) / vox, a1 = (c[1] - origin[1]) / vox, a2 = (c[2] - origin[2]) / vox;
        const double b0 = ray[0] / vox, b1 = ray[1] / vox, b2 = ray[2] / vox;
        for (int64_t k = ka; k <= kz; ++k) {
            const double z = (double)zs[k];
            const double px = a0 + z * b0, py = a1 + z * b1, pz = a2 + z * b2;
            const double fx0 = floor(px), fy0 = floor(py), fz0 = floor(pz);
            const double ax = px - fx0, ay = py - fy0, az = pz - fz0;
            const int64_t ix = (int64_t)fx0, iy = (int64_t)fy0, iz = (int64_t)fz0;
            double s0 = 0.0, s1 = 0.0;
            if (ix >= -1 && ix < X && iy >= -1 && iy < Y && iz >= -1 && iz < Z) {
                for (int dx = 0; dx < 2; ++dx) {
                    const int64_t xi = ix + dx;
                    if (xi < 0 || xi >= X) continue;
                    const double wx = dx ? ax : 1.0 - ax;
                    for (int dy = 0; dy < 2; ++dy) {
                        const int64_t yi = iy + dy;
                        if (yi < 0 || yi >= Y) continue;
                        const double wxy = wx * (dy ? ay : 1.0 - ay);
                        for (int dz = 0; dz < 2; ++dz) {
                            const int64_t zi = iz + dz;
                            if (zi < 0 || zi >= Z) continue;
                            const double wgt = wxy * (dz ? az : 1.0 - az);
                            const float *v = vol + xi * sx + yi * sy + zi * 2;
                            s0 += wgt * (double)v[0];
                            s1 += wgt * (double)v[1];
                        }
                    }
                }
            }
            const double cost = s1 >= 0.5 ? s0 / (s1 > 0.5 ? s1 : 0.5) : INFINITY;
            if (want_after) {
                after = cost;
                want_after = 0;
            }
            if (cost < bmin) {
                bmin = cost;
                kb = k;
                before = prev;
                after = INFINITY;
                want_after = 1;
            }
            prev = cost;
        }
        const int64_t kl = kb - ka, D = kz - ka + 1;
        if (kb < 0 || kl < 1 || kl > D - 2 || !isfinite(before) || !isfinite(after))
            continue;
        const double den = before - 2.0 * bmin + after;
        double off = 0.0;
        if (den > 1e-12) {
            off = 0.5 * (before - after) / den;
            off = off < -0.5 ? -0.5 : (off > 0.5 ? 0.5 : off);
        }
        depth[r] = (float)((double)zs[ka] + step * ((double)kl + off));
        best[r] = (float)bmin;
        ++found;
    }
    return found;
}
"""

_FLAGS = ["-O3", "-std=c99", "-ffp-contract=off", "-fPIC", "-shared"]
_ARCH_FLAGS = ["-march=native"]

_lock = threading.Lock()
_state: dict = {}


def cache_dir() -> Path:
    """Where compiled kernels are kept (see the module docstring)."""
    env = os.environ.get("ATLAS_CACHE_DIR")
    if env:
        return Path(env).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg).expanduser() if xdg else Path.home() / ".cache") / "atlas"


def _compiler() -> Optional[str]:
    for name in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


def _cpu_flags() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith(("flags", "Features")):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def _compiler_version(cc: str) -> str:
    try:
        return subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=30).stdout
    except (OSError, subprocess.SubprocessError):
        return ""


def _build(cc: str, directory: Path) -> Path:
    key = hashlib.sha256("\0".join([_SOURCE, " ".join(_FLAGS + _ARCH_FLAGS), _compiler_version(cc),
                                    platform.machine(), _cpu_flags()]).encode()).hexdigest()[:16]
    target = directory / f"atlas_native_{key}.so"
    if target.exists():
        return target
    directory.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=directory, prefix=".build-") as tmp:
        src = Path(tmp) / "atlas_native.c"
        src.write_text(_SOURCE)
        out = Path(tmp) / target.name
        errors = []
        for arch in (_ARCH_FLAGS, []):  # -march=native is not known to every compiler
            cmd = [cc, *_FLAGS, *arch, str(src), "-o", str(out), "-lm"]
            res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
            if res.returncode == 0:
                break
            errors.append(f"{' '.join(cmd)}: {res.stderr.strip()[-500:]}")
        else:
            raise RuntimeError("; ".join(errors))
        os.replace(out, target)  # atomic: a concurrent loader sees no file or the whole file
    return target


def _load() -> Optional[ctypes.CDLL]:
    if os.environ.get("ATLAS_NATIVE", "1").strip().lower() in ("0", "false", "no", "off"):
        return None
    cc = _compiler()
    if cc is None:
        warnings.warn("atlas: no C compiler found (set $CC); the CPU back-projection uses the PyTorch path",
                      RuntimeWarning, stacklevel=3)
        return None
    try:
        try:
            path = _build(cc, cache_dir())
        except OSError:  # cache not writable: build in a private temporary directory
            path = _build(cc, Path(tempfile.mkdtemp(prefix="atlas-native-")))
        try:
            lib = ctypes.CDLL(str(path))
        except OSError:  # a cached file that does not load here (damaged, other libc): rebuild it once
            path.unlink(missing_ok=True)
            path = _build(cc, path.parent)
            lib = ctypes.CDLL(str(path))
    except (OSError, RuntimeError, subprocess.SubprocessError) as e:
        warnings.warn(f"atlas: building the native back-projection kernel failed ({e}); "
                      "the CPU back-projection uses the PyTorch path", RuntimeWarning, stacklevel=3)
        return None
    fn = lib.atlas_bp_nearest_f32
    i64, ptr = ctypes.c_int64, ctypes.c_void_p
    fn.argtypes = [ptr, ptr, ptr, i64, i64, i64, ptr, ptr, ptr, ptr, i64, ptr, i64, i64, i64, i64]
    fn.restype = i64
    fuse = lib.atlas_fuse_nearest_f32
    fuse.argtypes = [ptr, ptr, ptr, i64, i64, ctypes.c_float, ptr, ptr, ptr, ptr, i64, ptr, i64, i64, i64, i64]
    fuse.restype = i64
    march = lib.atlas_ray_march
    f64 = ctypes.c_double
    march.argtypes = [ptr, i64, i64, i64, ptr, f64, ptr, ptr, i64, ptr, ptr, ptr, f64, ptr, ptr, i64, i64]
    march.restype = i64
    return lib


def kernel() -> Optional[ctypes.CDLL]:
    """The loaded kernel library, or ``None`` when unavailable (built and loaded once per process)."""
    if "lib" not in _state:
        with _lock:
            if "lib" not in _state:
                _state["lib"] = _load()
    return _state["lib"]


def choose(use_native: Optional[bool], device, what: str) -> Optional[ctypes.CDLL]:
    """The kernel library for a function's ``use_native`` argument: ``None`` -- the kernel when ``device`` is the
    CPU and the kernel is available, else ``None`` (the PyTorch path); ``False`` -- ``None``; ``True`` -- the
    kernel, or a RuntimeError naming ``what`` when it is not available."""
    if use_native is False:
        return None
    lib = kernel() if torch.device(device).type == "cpu" else None
    if use_native and lib is None:
        raise RuntimeError(f"{what}(use_native=True): the compiled kernel is not available "
                           "(no C compiler, ATLAS_NATIVE=0, or not on the CPU)")
    return lib


def parallel_ranges(weights_cumsum, parts: int) -> List[tuple]:
    """Split items ``0..n`` into at most ``parts`` contiguous ranges of about equal total weight.

    ``weights_cumsum``: the inclusive running total of the items' (non-negative) weights, a 1-D
    tensor or sequence. Returns ``[(start, end), ...]`` covering ``0..n`` in order, none empty.
    """
    cs = torch.as_tensor(weights_cumsum, dtype=torch.float64).reshape(-1)
    n = cs.numel()
    if n == 0:
        return []
    parts = max(1, min(int(parts), n))
    goals = float(cs[-1]) * torch.arange(1, parts, dtype=torch.float64) / parts
    inner = torch.searchsorted(cs, goals).clamp_(0, n).tolist()  # first item reaching each goal
    cuts = [0] + [int(c) for c in inner] + [n]
    return [(a, b) for a, b in zip(cuts[:-1], cuts[1:]) if b > a]


def _pool(workers: int) -> ThreadPoolExecutor:
    pid = os.getpid()
    pool = _state.get("pool")
    if pool is None or _state.get("pool_pid") != pid or _state.get("pool_workers") != workers:
        if pool is not None and _state.get("pool_pid") == pid:
            pool.shutdown(wait=False)  # idle threads of the old size exit
        pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="atlas-native")
        _state.update(pool=pool, pool_pid=pid, pool_workers=workers)  # a forked child makes its own
    return pool


def run_parallel(calls: List[tuple]) -> int:
    """Run ``fn(*args)`` for each ``(fn, args)`` on worker threads (ctypes drops the GIL); sum of results."""
    if len(calls) == 1:
        fn, args = calls[0]
        return int(fn(*args))
    futures = [_pool(len(calls)).submit(fn, *args) for fn, args in calls]
    return sum(int(f.result()) for f in futures)
