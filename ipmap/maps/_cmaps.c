/* The map kernels of ipmap/maps/terrain.py and ipmap/maps/esdf.py in C, compiled when ipmap
 * is installed.
 *
 * Why a second implementation: the numba twins (the *_py functions of those modules) cost
 * 0.4-0.5 s of import and cache loading in every `ipmap build-cost-map`, a fifth of the
 * whole iPlanner job, and 100 MB of memory; this library loads in a millisecond. Each
 * function follows its numba twin operation for operation, in the same order and with the
 * same type conversions (numba promotes int64 with float32 to float64, so does this code),
 * with floating-point contraction off (-ffp-contract=off): the maps come out bit for bit the
 * same (tests/maps/test_native.py). Python calls these through ctypes
 * (ipmap/maps/_ckernels.py), which checks every array before its pointer gets here and
 * releases the GIL for the call, so the ESDF passes run on several threads over disjoint
 * grid lines. A plain C library: it needs no Python headers and is never imported.
 * Arrays are C-contiguous; (nx, ny) grids are indexed i * ny + j.
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>

#if defined(__FAST_MATH__) || defined(__ASSOCIATIVE_MATH__) || defined(__RECIPROCAL_MATH__) || \
    (defined(__FINITE_MATH_ONLY__) && __FINITE_MATH_ONLY__)
/* See _cfusion.c: fast or unsafe math would change results and assume no NaN or inf, which
 * these kernels use as "no sample". Failing here makes the optional build fall back to numba. */
#error "ipmap's map kernels must be built with IEEE arithmetic (no fast or unsafe math)"
#endif

/* ---- terrain ---------------------------------------------------------------------------- */

/* The sort keys of terrain._cell_low_quantile (terrain._cell_keys_py): per point its grid
 * cell's linear index above its height in whole millimetres over z0, rounded half to even
 * as numpy's round does. ij (n, 2) cells, z heights with a stride of z_stride doubles.
 * Returns how many keys are not below the one before (an almost sorted cloud sorts faster
 * with a merge sort), or -1 for a cell outside the nx x ny grid or a height below z0. */
int64_t cell_keys(const int64_t *ij, const double *z, int64_t z_stride, int64_t n, int64_t nx,
                  int64_t ny, double z0, int64_t bits, int64_t *keys) {
    int64_t ordered = 0, prev = INT64_MIN;
    for (int64_t i = 0; i < n; i++) {
        const int64_t ci = ij[2 * i], cj = ij[2 * i + 1];
        if (ci < 0 || ci >= nx || cj < 0 || cj >= ny) return -1;
        const double mm = rint((z[i * z_stride] - z0) * 1000.0);
        if (!(mm >= 0.0) || mm >= (double)((int64_t)1 << bits)) return -1;
        const int64_t key = ((ci * ny + cj) << bits) | (int64_t)mm;
        ordered += i > 0 && key >= prev;
        prev = key;
        keys[i] = key;
    }
    return ordered;
}

/* Per run of sorted keys (one cell; terrain._cell_quantiles_py): the q-quantile height
 * (the key at floor(q (count - 1)) of the run) in out[cell], and with top, the highest
 * height within span millimetres above it in top[cell]; heights in metres, z0 + mm / 1000. */
void cell_quantiles(const int64_t *keys, int64_t n, int64_t bits, double q, double z0,
                    int64_t span, double *out, double *top) {
    const int64_t mask = ((int64_t)1 << bits) - 1;
    int64_t start = 0;
    while (start < n) {
        const int64_t cell = keys[start] >> bits;
        int64_t end = start + 1;
        while (end < n && (keys[end] >> bits) == cell) end++;
        const int64_t pick = start + (int64_t)floor(q * (double)(end - start - 1));
        const int64_t low = keys[pick] & mask;
        out[cell] = (double)low / 1000.0 + z0;
        if (top) {
            const int64_t limit = low + span;
            int64_t best = low;
            for (int64_t k = pick; k < end; k++) {
                const int64_t v = keys[k] & mask;
                if (v > limit) break;
                best = v;
            }
            top[cell] = (double)best / 1000.0 + z0;
        }
        start = end;
    }
}

static int64_t find_root(int64_t *parent, int64_t k) {
    int64_t root = k;
    while (parent[root] != root) root = parent[root];
    while (parent[k] != root) {
        const int64_t nxt = parent[k];
        parent[k] = root;
        k = nxt;
    }
    return root;
}

static void join(int64_t *parent, int64_t k, int64_t other) {
    const int64_t a = find_root(parent, k), b = find_root(parent, other);
    if (a != b) parent[a > b ? a : b] = a < b ? a : b;
}

/* Union-find of linkable 4-neighbours whose heights differ by at most max_step
 * (terrain._link_labels_py); parent (nx * ny) receives every cell's root. */
void link_labels(const double *filled, const uint8_t *linkable, int64_t nx, int64_t ny,
                 double max_step, int64_t *parent) {
    const int64_t n = nx * ny;
    for (int64_t k = 0; k < n; k++) parent[k] = k;
    for (int64_t i = 0; i < nx; i++) {
        for (int64_t j = 0; j < ny; j++) {
            const int64_t k = i * ny + j;
            if (!linkable[k]) continue;
            if (i + 1 < nx && linkable[k + ny] && fabs(filled[k + ny] - filled[k]) <= max_step)
                join(parent, k, k + ny);
            if (j + 1 < ny && linkable[k + 1] && fabs(filled[k + 1] - filled[k]) <= max_step)
                join(parent, k, k + 1);
        }
    }
    for (int64_t k = 0; k < n; k++) parent[k] = find_root(parent, k);
}

/* Plane-fit gradients for nh window half-widths from one set of prefix sums
 * (terrain._plane_fit_py). P: scratch of (nx + 1) * (ny + 1) * 9 doubles; gx, gy: nh * nx * ny,
 * filled with NaN by the caller. */
void plane_fit(const double *ground, const uint8_t *support, int64_t nx, int64_t ny,
               const int64_t *halves, int64_t nh, double *P, int64_t ring, double *gx,
               double *gy) {
    /* Prefix-sum row r (0..nx) is row r - 1's plus the prefix sums along row r - 1 of the
     * grid, added in the order the twin's two passes add them (a + b in either order is the
     * same double), so the window sums are the twin's bit for bit. Only the rows the widest
     * window reaches are kept, in a ring of ring rows (2 max(halves) + 2, or all nx + 1 where
     * that is fewer): half a megabyte for a 13-cell window over a 530-cell row instead of the
     * whole 20 MB table. */
    const int64_t py = ny + 1;
    double z0 = 0.0;
    int64_t n0 = 0;
    for (int64_t k = 0; k < nx * ny; k++) {
        if (support[k]) {
            z0 += ground[k];
            n0++;
        }
    }
    z0 = z0 / (double)(n0 > 0 ? n0 : 1);
    int64_t hmax = 0;
    for (int64_t h = 0; h < nh; h++)
        if (halves[h] > hmax) hmax = halves[h];
    /* prefix-sum row r lives at ring slot r % ring */
#define PROW(r) (P + ((r) % ring) * py * 9)
    for (int64_t k = 0; k < py * 9; k++) PROW(0)[k] = 0.0;
    int64_t done = 0; /* prefix-sum rows 0..done are computed */
    for (int64_t i = 0; i < nx; i++) {
        const int64_t need = i + hmax + 1 < nx ? i + hmax + 1 : nx;
        for (; done < need; done++) {
            const int64_t r = done + 1, gi = done; /* prefix row r from grid row gi */
            const double x = (double)gi;
            const double *prev = PROW(r - 1);
            double *row = PROW(r);
            double run[9] = {0, 0, 0, 0, 0, 0, 0, 0, 0};
            for (int m = 0; m < 9; m++) row[m] = 0.0 + prev[m];
            for (int64_t j = 0; j < ny; j++) {
                double v[9] = {0, 0, 0, 0, 0, 0, 0, 0, 0};
                if (support[gi * ny + j]) {
                    const double y = (double)j;
                    const double z = ground[gi * ny + j] - z0;
                    v[0] = 1.0;
                    v[1] = x;
                    v[2] = y;
                    v[3] = x * x;
                    v[4] = y * y;
                    v[5] = x * y;
                    v[6] = z;
                    v[7] = x * z;
                    v[8] = y * z;
                }
                double *out = row + (j + 1) * 9;
                const double *up = prev + (j + 1) * 9;
                for (int m = 0; m < 9; m++) {
                    run[m] = v[m] + run[m];
                    out[m] = run[m] + up[m];
                }
            }
        }
        for (int64_t h = 0; h < nh; h++) {
            const int64_t half = halves[h];
            const int64_t w = 2 * half + 1;
            const double area = (double)(w * w);
            const double w4 = (double)(w * w * w * w);
            const int64_t i0 = i - half > 0 ? i - half : 0;
            const int64_t i1 = i + half + 1 < nx ? i + half + 1 : nx;
            const double *top = PROW(i0), *bottom = PROW(i1);
            for (int64_t j = 0; j < ny; j++) {
                const int64_t j0 = j - half > 0 ? j - half : 0;
                const int64_t j1 = j + half + 1 < ny ? j + half + 1 : ny;
                double S[9];
                const double *a = bottom + j1 * 9, *b = top + j1 * 9;
                const double *c = bottom + j0 * 9, *d = top + j0 * 9;
                for (int m = 0; m < 9; m++) S[m] = (a[m] - b[m] - c[m] + d[m]) / area;
                const double s0 = S[0];
                if (s0 < 0.25) continue;
                const double cxx = S[3] - S[1] * S[1] / s0;
                const double cyy = S[4] - S[2] * S[2] / s0;
                const double cxy = S[5] - S[1] * S[2] / s0;
                const double cxz = S[7] - S[1] * S[6] / s0;
                const double cyz = S[8] - S[2] * S[6] / s0;
                const double det = cxx * cyy - cxy * cxy;
                if (!(det > 1e-3 * s0 * s0 * w4)) continue;
                gx[(h * nx + i) * ny + j] = (cyy * cxz - cxy * cyz) / det;
                gy[(h * nx + i) * ny + j] = (cxx * cyz - cxy * cxz) / det;
            }
        }
    }
#undef PROW
}

/* Drop-off and riser edges along both grid axes (terrain._edges_py). edge (nx * ny) and off
 * (nx * ny * 2) are updated in place. */
void edges(const double *low, const double *top, const uint8_t *observed,
           const uint8_t *support, const double *limit, const double *gx, const double *gy,
           int64_t nx, int64_t ny, double robot_h, int64_t reach, uint8_t *edge, float *off) {
    for (int axis = 0; axis < 2; axis++) {
        const int64_t n_lines = axis == 0 ? ny : nx;
        const int64_t n = axis == 0 ? nx : ny;
        for (int64_t line = 0; line < n_lines; line++) {
            for (int sgn = 1; sgn >= -1; sgn -= 2) {
                int64_t nxt = -1;
                const int64_t start = sgn > 0 ? n - 1 : 0;
                const int64_t stop = sgn > 0 ? -1 : n;
                for (int64_t q = start; q != stop; q -= sgn) {
                    const int64_t i = axis == 0 ? q : line;
                    const int64_t j = axis == 0 ? line : q;
                    const int64_t k = i * ny + j;
                    if (!observed[k]) continue;
                    const int64_t dist = nxt > q ? nxt - q : q - nxt;
                    if (nxt >= 0 && dist <= reach) {
                        const int64_t b = axis == 0 ? nxt * ny + line : line * ny + nxt;
                        double g = axis == 0 ? gx[k] : gy[k];
                        if (g != g) g = 0.0;
                        const double down = -(double)sgn * g;
                        const double descent = (down > 0.0 ? down : 0.0) * (double)(dist - 1);
                        const double jump = low[k] - low[b] - descent;
                        if (jump > limit[k] && (support[k] || jump < robot_h)) {
                            edge[k] = 1;
                            off[k * 2 + axis] = (float)((double)off[k * 2 + axis] + 0.5 * sgn);
                        } else if (dist == 1) {
                            const double rise = top[k] - low[b];
                            if (rise > limit[k] && rise < robot_h) edge[k] = 1;
                        }
                    }
                    nxt = q;
                }
            }
        }
    }
}

/* ---- exact Euclidean distance (esdf.py) ------------------------------------------------- */

/* 1-D squared distance transform of f (lower envelope of parabolas rooted at its finite
 * samples; esdf._envelope_py): squared distance and source sample, +inf and -1 without any. */
static void envelope(const double *f, int64_t n, double *out_d, int64_t *out_arg, int64_t *v,
                     double *z) {
    int64_t k = -1;
    for (int64_t q = 0; q < n; q++) {
        const double fq = f[q];
        if (fq == INFINITY) continue;
        if (k < 0) {
            k = 0;
            v[0] = q;
            z[0] = -INFINITY;
            z[1] = INFINITY;
            continue;
        }
        double s;
        for (;;) {
            const int64_t p = v[k];
            s = ((fq + (double)(q * q)) - (f[p] + (double)(p * p))) /
                (2.0 * (double)q - 2.0 * (double)p);
            if (s <= z[k]) {
                k -= 1;
                if (k < 0) break;
            } else {
                break;
            }
        }
        if (k < 0) {
            k = 0;
            v[0] = q;
            z[0] = -INFINITY;
            z[1] = INFINITY;
        } else {
            k += 1;
            v[k] = q;
            z[k] = s;
            z[k + 1] = INFINITY;
        }
    }
    if (k < 0) {
        for (int64_t q = 0; q < n; q++) {
            out_d[q] = INFINITY;
            out_arg[q] = -1;
        }
        return;
    }
    k = 0;
    for (int64_t q = 0; q < n; q++) {
        while (z[k + 1] < (double)q) k++;
        const int64_t p = v[k];
        out_d[q] = (double)((q - p) * (q - p)) + f[p];
        out_arg[q] = p;
    }
}

/* Scratch for one grid line of up to n cells; NULL when out of memory. */
typedef struct {
    double *f, *od, *z;
    int64_t *oa, *v;
    int32_t *fe;
} Line;

static int line_alloc(Line *L, int64_t n) {
    L->f = malloc(sizeof(double) * (size_t)n);
    L->od = malloc(sizeof(double) * (size_t)n);
    L->z = malloc(sizeof(double) * (size_t)(n + 1));
    L->oa = malloc(sizeof(int64_t) * (size_t)n);
    L->v = malloc(sizeof(int64_t) * (size_t)n);
    L->fe = malloc(sizeof(int32_t) * (size_t)n);
    return L->f && L->od && L->z && L->oa && L->v && L->fe;
}

static void line_free(Line *L) {
    free(L->f);
    free(L->od);
    free(L->z);
    free(L->oa);
    free(L->v);
    free(L->fe);
}

/* One grid line's pass: the n cells first, first + stride, ... of d and feat, in place. */
static void envelope_line(float *d, int32_t *feat, int64_t first, int64_t stride, int64_t n,
                          Line *L) {
    for (int64_t q = 0; q < n; q++) {
        L->f[q] = (double)d[first + q * stride];
        L->fe[q] = feat[first + q * stride];
    }
    envelope(L->f, n, L->od, L->oa, L->v, L->z);
    for (int64_t q = 0; q < n; q++) {
        d[first + q * stride] = (float)L->od[q];
        feat[first + q * stride] = L->oa[q] >= 0 ? L->fe[L->oa[q]] : -1;
    }
}

/* The first two passes of esdf._feature_transform_py (axes 2 and 1) for planes i0 <= i < i1:
 * each plane is independent, so threads run disjoint ranges. Returns 0, or -1 out of memory. */
int64_t feature_transform_planes(const uint8_t *occ, int64_t nx, int64_t ny, int64_t nz,
                                 int64_t i0, int64_t i1, float *d, int32_t *feat) {
    (void)nx;
    for (int64_t i = i0; i < i1; i++) {
        for (int64_t j = 0; j < ny; j++) {
            const int64_t base = (i * ny + j) * nz;
            int64_t last = -1;
            for (int64_t k = 0; k < nz; k++) {
                if (occ[base + k]) last = k;
                if (last >= 0) {
                    d[base + k] = (float)((k - last) * (k - last));
                    feat[base + k] = (int32_t)(base + last);
                } else {
                    d[base + k] = INFINITY;
                    feat[base + k] = -1;
                }
            }
            last = -1;
            for (int64_t k = nz - 1; k >= 0; k--) {
                if (occ[base + k]) last = k;
                if (last >= 0 && (double)((k - last) * (k - last)) < (double)d[base + k]) {
                    d[base + k] = (float)((k - last) * (k - last));
                    feat[base + k] = (int32_t)(base + last);
                }
            }
        }
    }
    if (ny <= 1) return 0;
    Line L;
    if (!line_alloc(&L, ny)) {
        line_free(&L);
        return -1;
    }
    for (int64_t i = i0; i < i1; i++) {
        for (int64_t k = 0; k < nz; k++) envelope_line(d, feat, i * ny * nz + k, nz, ny, &L);
    }
    line_free(&L);
    return 0;
}

/* The last pass (axis 0) of esdf._feature_transform_py for columns j0 <= j < j1. */
int64_t feature_transform_columns(int64_t nx, int64_t ny, int64_t nz, int64_t j0, int64_t j1,
                                  float *d, int32_t *feat) {
    if (nx <= 1) return 0;
    Line L;
    if (!line_alloc(&L, nx)) {
        line_free(&L);
        return -1;
    }
    for (int64_t j = j0; j < j1; j++) {
        for (int64_t k = 0; k < nz; k++) envelope_line(d, feat, j * nz + k, ny * nz, nx, &L);
    }
    line_free(&L);
    return 0;
}

/* esdf._surface_distance_py for planes i0 <= i < i1: distance (cells) from each cell centre
 * to the surface points sub (nx * ny * nz * 3 offsets) of the occupied cells. */
void surface_distance(const float *d2, const int32_t *feat, const uint8_t *occ, const float *sub,
                      int64_t nx, int64_t ny, int64_t nz, double band2, int64_t i0, int64_t i1,
                      float *out) {
    for (int64_t i = i0; i < i1; i++) {
        for (int64_t j = 0; j < ny; j++) {
            for (int64_t k = 0; k < nz; k++) {
                const int64_t c0 = (i * ny + j) * nz + k;
                const int64_t f = feat[c0];
                if (f < 0) {
                    out[c0] = INFINITY;
                    continue;
                }
                const int64_t fk = f % nz;
                const int64_t fj = (f / nz) % ny;
                const int64_t fi = f / (nz * ny);
                if ((double)d2[c0] > band2) {
                    const float *s = sub + f * 3;
                    const double a = ((double)fi + (double)s[0]) - (double)i;
                    const double b = ((double)fj + (double)s[1]) - (double)j;
                    const double c = ((double)fk + (double)s[2]) - (double)k;
                    out[c0] = (float)sqrt(a * a + b * b + c * c);
                    continue;
                }
                double best = INFINITY;
                for (int64_t di = -1; di < 2; di++) {
                    const int64_t ii = fi + di;
                    if (ii < 0 || ii >= nx) continue;
                    for (int64_t dj = -1; dj < 2; dj++) {
                        const int64_t jj = fj + dj;
                        if (jj < 0 || jj >= ny) continue;
                        for (int64_t dk = -1; dk < 2; dk++) {
                            const int64_t kk = fk + dk;
                            const int64_t cc = (ii * ny + jj) * nz + kk;
                            if (kk < 0 || kk >= nz || !occ[cc]) continue;
                            const float *s = sub + cc * 3;
                            const double a = ((double)ii + (double)s[0]) - (double)i;
                            const double b = ((double)jj + (double)s[1]) - (double)j;
                            const double c = ((double)kk + (double)s[2]) - (double)k;
                            const double e = a * a + b * b + c * c;
                            if (e < best) best = e;
                        }
                    }
                }
                out[c0] = (float)sqrt(best);
            }
        }
    }
}
