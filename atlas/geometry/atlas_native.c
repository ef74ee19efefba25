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

/* The k interval [*klo, *khi] of column (i, j) that may be in view of a frame, inside the box's k range
 * [kb0, kb1]: M (3 x 4 double, row-major) maps voxel (i, j, k, 1) to (u z, v z, z) in a w x h map. Each frustum
 * half-space is A(i, j) + B k >= 0; the interval is widened by 0.01 pixel, 1 mm of depth and one voxel so that it
 * holds every voxel view_pixel accepts (empty: *klo > *khi). The double arithmetic of
 * atlas.geometry.backproject._column_intervals, term for term. */
static inline void column_interval(const double *M, int64_t i, int64_t j, int64_t kb0, int64_t kb1,
                                   int64_t h, int64_t w, int64_t *klo_out, int64_t *khi_out)
{
    const double di = (double)i, dj = (double)j;
    const double r0 = M[0] * di + M[1] * dj + M[3];
    const double r1 = M[4] * di + M[5] * dj + M[7];
    const double r2 = M[8] * di + M[9] * dj + M[11];
    const double s0 = M[2], s1 = M[6], s2 = M[10];
    const double e = 0.5 + 0.01, fw = ((double)w - 0.5) + 0.01, fh = ((double)h - 0.5) + 0.01;
    const double A[5] = {r0 + e * r2, fw * r2 - r0, r1 + e * r2, fh * r2 - r1, r2 + 1e-3};
    const double B[5] = {s0 + e * s2, fw * s2 - s0, s1 + e * s2, fh * s2 - s1, s2};
    const double k0 = (double)kb0, k1 = (double)kb1;
    double klo = k0, khi = k1;
    for (int q = 0; q < 5; ++q) {
        if (B[q] > 0.0) {
            double t = -A[q] / B[q];
            t = t < k0 - 2.0 ? k0 - 2.0 : (t > k1 + 2.0 ? k1 + 2.0 : t);
            t = ceil(t) - 1.0;
            klo = t > klo ? t : klo;
        } else if (B[q] < 0.0) {
            double t = A[q] / -B[q];
            t = t < k0 - 2.0 ? k0 - 2.0 : (t > k1 + 2.0 ? k1 + 2.0 : t);
            t = floor(t) + 1.0;
            khi = t < khi ? t : khi;
        } else if (!(A[q] >= 0.0)) {
            khi = k0 - 1.0;
        }
    }
    *klo_out = (int64_t)klo;
    *khi_out = (int64_t)khi;
}

/* The voxels in view of T frames, visited for the slabs i = i0, i0 + di, ... < i1 (a thread's share; slabs are
 * distinct voxels, so threads never write the same voxel), frame after frame within a slab (every voxel gets
 * its frames in order, as a frame-by-frame pass gives them). Frame f: M + 12 f its affine (column_interval),
 * box + 6 f its frustum box (lo i, j, k, hi i, j, k; inclusive; skipped when empty on an axis); ti (T, 3, X),
 * tj (T, 3, Y), tk (T, 3, Z) the float32 i, j and k (with the constant) parts of (u z, v z, z), each rounded
 * from double, so that a voxel's terms are (ti + tj) + tk in float32 as in the PyTorch candidates.
 * The statement given runs, with f, vox, pix and z set, for each voxel vox = (i Y + j) Z + k in view (view_pixel) of
 * frame f. Built with OpenMP, the slabs are shared among `threads` threads of the OpenMP runtime PyTorch
 * itself runs on (see _openmp_flags); without, the caller splits them among its own threads (i0, di). */
#define FOR_VOXELS_IN_VIEW(...)                                                                            \
    _Pragma("omp parallel for schedule(dynamic, 1) num_threads(threads) reduction(+:added) if(threads > 1)") \
    for (int64_t i = i0; i < i1; i += di) {                                                                \
        for (int64_t f = 0; f < T; ++f) {                                                                  \
            const int64_t *bx = box + 6 * f;                                                               \
            if (i < bx[0] || i > bx[3] || bx[1] > bx[4] || bx[2] > bx[5])                                  \
                continue;                                                                                  \
            const float *tif = ti + 3 * X * f, *tjf = tj + 3 * Y * f, *tkf = tk + 3 * Z * f;               \
            for (int64_t j = bx[1]; j <= bx[4]; ++j) {                                                     \
                int64_t klo, khi;                                                                          \
                column_interval(M + 12 * f, i, j, bx[2], bx[5], h, w, &klo, &khi);                         \
                const float a0 = tif[i] + tjf[j], a1 = tif[X + i] + tjf[Y + j],                            \
                            a2 = tif[2 * X + i] + tjf[2 * Y + j];                                          \
                const int64_t b = (i * Y + j) * Z;                                                         \
                for (int64_t k = klo; k <= khi; ++k) {                                                     \
                    float z;                                                                               \
                    const int64_t pix = view_pixel(a0, a1, a2, tkf[k], tkf[Z + k], tkf[2 * Z + k], h, w, &z); \
                    if (pix < 0)                                                                           \
                        continue;                                                                          \
                    const int64_t vox = b + k;                                                             \
                    __VA_ARGS__                                                                            \
                }                                                                                          \
            }                                                                                              \
        }                                                                                                  \
    }

/* Nearest-pixel back-projection of T frames into a channels-last sum (the voxels of FOR_VOXELS_IN_VIEW).
 * sum: (X Y Z, C) float32; cnt: (X Y Z,) float32; feat: (T h w, C) float32, row (f h + v) w + u.
 * Returns the number of (frame, voxel) pairs added. */
int64_t atlas_bp_frames_f32(float *restrict sum, float *restrict cnt, const float *restrict feat, int64_t C,
                            int64_t h, int64_t w, int64_t T, const double *restrict M, const int64_t *restrict box,
                            const float *restrict ti, const float *restrict tj, const float *restrict tk,
                            int64_t X, int64_t Y, int64_t Z, int64_t i0, int64_t i1, int64_t di, int threads)
{
    int64_t added = 0;
    FOR_VOXELS_IN_VIEW({
        const float *restrict src = feat + (f * h * w + pix) * C;
        float *restrict dst = sum + vox * C;
        for (int64_t q = 0; q < C; ++q)
            dst[q] += src[q];
        cnt[vox] += 1.0f;
        ++added;
    })
    return added;
}

/* TSDF fusion of T depth maps (depth: (T, h, w) float32) over the voxels of FOR_VOXELS_IN_VIEW: a voxel takes
 * the depth d of its nearest pixel and, where d > 0 and sdf = z - d < trunc, adds clamp(sdf / trunc, -1, 1) to
 * tsum and 1 to wsum, in float32 as atlas.geometry.fusion.fuse_depth_tsdf's PyTorch path.
 * Returns the number of (frame, voxel) updates. */
int64_t atlas_fuse_frames_f32(float *restrict tsum, float *restrict wsum, const float *restrict depth, float trunc,
                              int64_t h, int64_t w, int64_t T, const double *restrict M, const int64_t *restrict box,
                              const float *restrict ti, const float *restrict tj, const float *restrict tk,
                              int64_t X, int64_t Y, int64_t Z, int64_t i0, int64_t i1, int64_t di, int threads)
{
    int64_t added = 0;
    FOR_VOXELS_IN_VIEW({
        const float d = depth[f * h * w + pix];
        const float sdf = z - d;
        if (!(d > 0.0f) || !(sdf < trunc))
            continue;
        float q = sdf / trunc;
        q = q < -1.0f ? -1.0f : (q > 1.0f ? 1.0f : q);
        tsum[vox] += q;
        wsum[vox] += 1.0f;
        ++added;
    })
    return added;
}

/* Narrow [*zlo, *zhi] to the z where a + z b lies in [-1, n) (empty: *zlo > *zhi). */
static inline void ray_slab(double a, double b, double n, double *zlo, double *zhi)
{
    if (b != 0.0) {
        const double t1 = (-1.0 - a) / b, t2 = (n - a) / b;
        const double lo = t1 < t2 ? t1 : t2, hi = t1 < t2 ? t2 : t1;
        *zlo = lo > *zlo ? lo : *zlo;
        *zhi = hi < *zhi ? hi : *zhi;
    } else if (!(a >= -1.0 && a < n)) {
        *zlo = INFINITY;
        *zhi = -INFINITY;
    }
}

/* 1 when built with OpenMP (the kernels share their loops among the threads they are given), else 0. */
int atlas_openmp(void)
{
#ifdef _OPENMP
    return 1;
#else
    return 0;
#endif
}

/* Least-cost depth along rays r0, r0 + dr, ... < r1 of T frames with n rays each (ray r belongs to frame r / n): the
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
                     double step, float *restrict depth, float *restrict best, int64_t r0, int64_t r1,
                     int64_t dr, int threads)
{
    const int64_t sy = Z * 2, sx = Y * Z * 2;
    int64_t found = 0;
    #pragma omp parallel for schedule(dynamic, 64) num_threads(threads) reduction(+:found) if(threads > 1)
    for (int64_t r = r0; r < r1; r += dr) {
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
        /* only the stretch where the sample can have a weight: a sample outside [-1, X) x [-1, Y) x [-1, Z) is
         * not a candidate (cost +inf), and skipping such a prefix or suffix of the ray changes nothing (its
         * minimum, neighbours and depth are the same); two samples of margin each side */
        double zlo = -INFINITY, zhi = INFINITY;
        ray_slab(a0, b0, (double)X, &zlo, &zhi);
        ray_slab(a1, b1, (double)Y, &zlo, &zhi);
        ray_slab(a2, b2, (double)Z, &zlo, &zhi);
        if (!(zlo <= zhi))
            continue;
        int64_t kfirst = ka, klast = kz;
        if (isfinite(zlo)) {
            const double kq = floor((zlo - (double)zs[0]) / step) - 2.0;
            if (kq > (double)kfirst)
                kfirst = kq > (double)kz ? kz + 1 : (int64_t)kq;
        }
        if (isfinite(zhi)) {
            const double kq = ceil((zhi - (double)zs[0]) / step) + 2.0;
            if (kq < (double)klast)
                klast = kq < (double)ka ? ka - 1 : (int64_t)kq;
        }
        for (int64_t k = kfirst; k <= klast; ++k) {
            const double z = (double)zs[k];
            const double px = a0 + z * b0, py = a1 + z * b1, pz = a2 + z * b2;
            const double fx0 = floor(px), fy0 = floor(py), fz0 = floor(pz);
            const double ax = px - fx0, ay = py - fy0, az = pz - fz0;
            const int64_t ix = (int64_t)fx0, iy = (int64_t)fy0, iz = (int64_t)fz0;
            double s0 = 0.0, s1 = 0.0;
            if (ix >= 0 && ix < X - 1 && iy >= 0 && iy < Y - 1 && iz >= 0 && iz < Z - 1) {
                /* all eight corners inside: the loop below unrolled, the same products and sums in its order */
                const float *v = vol + ix * sx + iy * sy + iz * 2;
                const double wx0 = 1.0 - ax, wy0 = 1.0 - ay, wz0 = 1.0 - az;
                double wxy = wx0 * wy0, wgt;
                wgt = wxy * wz0; s0 += wgt * (double)v[0]; s1 += wgt * (double)v[1];
                wgt = wxy * az;  s0 += wgt * (double)v[2]; s1 += wgt * (double)v[3];
                wxy = wx0 * ay;
                wgt = wxy * wz0; s0 += wgt * (double)v[sy]; s1 += wgt * (double)v[sy + 1];
                wgt = wxy * az;  s0 += wgt * (double)v[sy + 2]; s1 += wgt * (double)v[sy + 3];
                wxy = ax * wy0;
                wgt = wxy * wz0; s0 += wgt * (double)v[sx]; s1 += wgt * (double)v[sx + 1];
                wgt = wxy * az;  s0 += wgt * (double)v[sx + 2]; s1 += wgt * (double)v[sx + 3];
                wxy = ax * ay;
                wgt = wxy * wz0; s0 += wgt * (double)v[sx + sy]; s1 += wgt * (double)v[sx + sy + 1];
                wgt = wxy * az;  s0 += wgt * (double)v[sx + sy + 2]; s1 += wgt * (double)v[sx + sy + 3];
            } else if (ix >= -1 && ix < X && iy >= -1 && iy < Y && iz >= -1 && iz < Z) {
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

/* Nearest-neighbour ground truth on a sample grid: the gather of atlas.geometry.resample.resample_gt's PyTorch path,
 * for sample slabs x = x0, x0 + dx, ... < x1 (each X2 slab is Y2 x Z2 voxels).
 *
 * Sample voxel (x, y, z) sits at scene voxel coordinates ((base + x a) + y b) + z c (column vectors a, b, c of
 * step, row-major step[d * 3 + column]), in double precision, summed in that order as the PyTorch path sums
 * them; rounded half to even (nearbyint, torch.round). Inside the X x Y x Z scene grid it takes the tsdf (and
 * label) of that voxel, outside tsdf 1 and label 0. labels / lab_out may be NULL. Returns the number of
 * sample voxels with |tsdf| < 1 (those the PyTorch path interpolates).
 */
int64_t atlas_resample_nearest(const float *restrict tsdf, const uint8_t *restrict labels, int64_t X, int64_t Y,
                               int64_t Z, const double *restrict base, const double *restrict step, int64_t Y2,
                               int64_t Z2, float *restrict out, int64_t *restrict lab_out, int64_t x0, int64_t x1,
                               int64_t dx, int threads)
{
    int64_t near = 0;
    const double xm = (double)(X - 1), ym = (double)(Y - 1), zm = (double)(Z - 1);
    #pragma omp parallel for schedule(static) num_threads(threads) reduction(+:near) if(threads > 1)
    for (int64_t x = x0; x < x1; x += dx) {
        double px[3];
        for (int d = 0; d < 3; ++d)
            px[d] = base[d] + (double)x * step[d * 3 + 0];
        for (int64_t y = 0; y < Y2; ++y) {
            double pxy[3];
            for (int d = 0; d < 3; ++d)
                pxy[d] = px[d] + (double)y * step[d * 3 + 1];
            const int64_t row = (x * Y2 + y) * Z2;
            for (int64_t z = 0; z < Z2; ++z) {
                const double ix = nearbyint(pxy[0] + (double)z * step[0 * 3 + 2]);
                const double iy = nearbyint(pxy[1] + (double)z * step[1 * 3 + 2]);
                const double iz = nearbyint(pxy[2] + (double)z * step[2 * 3 + 2]);
                float v = 1.0f;
                int64_t lab = 0;
                if (ix >= 0.0 && ix <= xm && iy >= 0.0 && iy <= ym && iz >= 0.0 && iz <= zm) {
                    const int64_t flat = ((int64_t)ix * Y + (int64_t)iy) * Z + (int64_t)iz;
                    v = tsdf[flat];
                    if (labels)
                        lab = (int64_t)labels[flat];
                }
                out[row + z] = v;
                if (lab_out)
                    lab_out[row + z] = lab;
                near += fabsf(v) < 1.0f;
            }
        }
    }
    return near;
}
