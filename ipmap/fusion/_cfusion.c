/* The fusion kernels of ipmap/fusion/_kernels.py in C, compiled when ipmap is installed.
 *
 * Why a second implementation: numba's import and first call cost 0.25-0.5 s of one core in
 * every `ipmap fuse` (a quarter of the time to decode 1000 depth images), while this library
 * loads in a millisecond. Each function follows its numba twin operation for operation, in
 * the same order, with floating-point contraction off (-ffp-contract=off), so the voxel table
 * comes out bit for bit the same (tests/fusion/test_native.py checks it on real frames).
 * Python calls these through ctypes (ipmap/fusion/_ckernels.py), which releases the GIL for
 * the call, as numba's nogil does. A plain C library: setuptools builds it as an extension
 * module (so that it installs where the package is), but it needs no Python headers and is
 * never imported. The table layout is documented in _kernels.py: one record
 * of five doubles per slot (key bits, sum x, sum y, sum z, count).
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#if defined(__FAST_MATH__) || defined(__ASSOCIATIVE_MATH__) || defined(__RECIPROCAL_MATH__) || \
    (defined(__FINITE_MATH_ONLY__) && __FINITE_MATH_ONLY__)
/* -ffast-math, -funsafe-math-optimizations and their parts (say, in CFLAGS) reorder sums or
 * assume no NaN, so the results would no longer match the numba kernels bit for bit, and
 * the unsafe-math start-up code would flush subnormal floats to zero for the whole process.
 * Failing here makes the optional build fall back to numba. */
#error "ipmap's fusion kernels must be built with IEEE arithmetic (no fast or unsafe math)"
#endif

#define EMPTY ((int64_t)-1)
/* find_slot's answer when the table has no free slot: a corrupt table, never a hang. */
#define NO_SLOT INT64_MIN
#define BITS 21
#define REC 5
static const uint64_t GOLDEN = 0x9E3779B97F4A7C15ULL;
static const double OFFSET = (double)(1 << (BITS - 1));

/* Per-row key pass: the one loop worth compiling for several instruction sets (numba compiles
 * for the machine it runs on; this picks AVX-512, AVX2 or the baseline when loaded). */
#if defined(__x86_64__) && defined(__linux__) && defined(__GNUC__) && !defined(__clang__)
#define CLONES __attribute__((target_clones("arch=x86-64-v4", "arch=x86-64-v3", "default")))
/* How row keys are computed (row_keys_any_T): by the multiplication four pixels at a time
 * where the CPU has AVX2 (the AVX2 and AVX-512 clones), else by the division, which the
 * baseline x86-64 code runs faster than the scalar multiplication (measured on a Zen 3 core:
 * 1.0 ms a frame against 1.7). */
#define VECTOR_KEYS (__GNUC__ >= 9)
#define MULTIPLY_ROWS (VECTOR_KEYS && __builtin_cpu_supports("avx2"))
#else
#define CLONES
/* elsewhere (other compilers and CPUs, not measured with the vector pass) as before: the
 * scalar multiplication, then the division for a row with a coordinate near a voxel face */
#define VECTOR_KEYS 0
#define MULTIPLY_ROWS 1
#endif
#if defined(__GNUC__) || defined(__clang__)
#define INLINE static inline __attribute__((always_inline))
#define RESTRICT __restrict__
#elif defined(_MSC_VER)
#define INLINE static __forceinline
#define RESTRICT __restrict
#else
#define INLINE static inline
#define RESTRICT
#endif

#define PREFETCH 16
#if defined(__GNUC__) || defined(__clang__)
#define PREFETCH_RW(p) __builtin_prefetch((p), 1, 1)
#else
#define PREFETCH_RW(p) ((void)(p))
#endif

INLINE int64_t find_slot(const int64_t *keys, int64_t cap, int64_t key, unsigned shift) {
    const int64_t mask = cap - 1;
    int64_t i = (int64_t)(((uint64_t)key * GOLDEN) >> shift);
    for (int64_t probes = 0; probes < cap; probes++) {
        const int64_t k = keys[i * REC];
        if (k == key) return i;
        if (k == EMPTY) return -1 - i;
        i = (i + 1) & mask;
    }
    return NO_SLOT;
}

/* Keys of one row; invalid pixels (out of [lo, hi], NaN) get EMPTY. Their coordinates are
 * computed from depth 0 so that no NaN or huge value is converted to an integer. */
#define ROW_KEYS(T)                                                                           \
    INLINE void row_keys_##T(const T *RESTRICT row, int64_t w, const double *RESTRICT abt,     \
                             double s, double lo, double hi, int64_t *RESTRICT out) {         \
        const double a0 = abt[0], a1 = abt[1], a2 = abt[2];                                   \
        const double b0 = abt[3], b1 = abt[4], b2 = abt[5];                                   \
        const double t0 = abt[6], t1 = abt[7], t2 = abt[8];                                   \
        for (int64_t u = 0; u < w; u++) {                                                     \
            const double raw = (double)row[u];                                                \
            const int64_t ok = -(int64_t)((raw >= lo) & (raw <= hi));                         \
            const double d = ok ? raw : 0.0;                                                  \
            const double fu = (double)u;                                                      \
            const int64_t ix = (int64_t)(int32_t)((d * (a0 * fu + b0) + t0) / s + OFFSET);    \
            const int64_t iy = (int64_t)(int32_t)((d * (a1 * fu + b1) + t1) / s + OFFSET);    \
            const int64_t iz = (int64_t)(int32_t)((d * (a2 * fu + b2) + t2) / s + OFFSET);    \
            const int64_t key = (ix << (2 * BITS)) | (iy << BITS) | iz;                       \
            out[u] = (key & ok) | ~ok;                                                        \
        }                                                                                     \
    }

ROW_KEYS(uint16_t)
ROW_KEYS(float)

/* The keys of row_keys_T computed with a multiplication by 1/s instead of the division, for
 * the pixels u0 <= u < w. The product differs from the quotient by a few units in the last
 * place (about 1e-9 of a voxel), so the voxel index can differ only for a coordinate that
 * close to a voxel face: this returns nonzero when any valid pixel's coordinate lies within
 * NEAR_FACE of one, and the caller then recomputes the row with row_keys_T (about one row in
 * 250), so the keys are always the division's. */
#define NEAR_FACE 1e-6
#define ROW_KEYS_FAST(T)                                                                      \
    INLINE int64_t row_keys_fast_##T(const T *RESTRICT row, int64_t u0, int64_t w,            \
                                     const double *RESTRICT abt, double inv_s, double lo,     \
                                     double hi, int64_t *RESTRICT out) {                      \
        const double a0 = abt[0], a1 = abt[1], a2 = abt[2];                                   \
        const double b0 = abt[3], b1 = abt[4], b2 = abt[5];                                   \
        const double t0 = abt[6], t1 = abt[7], t2 = abt[8];                                   \
        int64_t near = 0;                                                                     \
        for (int64_t u = u0; u < w; u++) {                                                    \
            const double raw = (double)row[u];                                                \
            const int64_t ok = -(int64_t)((raw >= lo) & (raw <= hi));                         \
            const double d = ok ? raw : 0.0;                                                  \
            const double fu = (double)u;                                                      \
            const double x = (d * (a0 * fu + b0) + t0) * inv_s + OFFSET;                      \
            const double y = (d * (a1 * fu + b1) + t1) * inv_s + OFFSET;                      \
            const double z = (d * (a2 * fu + b2) + t2) * inv_s + OFFSET;                      \
            const int32_t ix = (int32_t)x, iy = (int32_t)y, iz = (int32_t)z;                  \
            const double fx = x - (double)ix, fy = y - (double)iy, fz = z - (double)iz;       \
            near |= ok & -(int64_t)((fx < NEAR_FACE) | (fx > 1.0 - NEAR_FACE) |               \
                                    (fy < NEAR_FACE) | (fy > 1.0 - NEAR_FACE) |               \
                                    (fz < NEAR_FACE) | (fz > 1.0 - NEAR_FACE));               \
            const int64_t key = ((int64_t)ix << (2 * BITS)) | ((int64_t)iy << BITS) | iz;     \
            out[u] = (key & ok) | ~ok;                                                        \
        }                                                                                     \
        return near;                                                                          \
    }

ROW_KEYS_FAST(uint16_t)
ROW_KEYS_FAST(float)

#if VECTOR_KEYS
/* row_keys_fast_T four pixels at a time in GCC's vector types: the same operations in the
 * same order on each lane, so the same keys and the same near-face answer. Scalar code
 * compiles the fast loop badly (its mix of integer masks and doubles is not vectorised,
 * and its compares and conversions made it slower than the division on a Zen 3 core);
 * this runs at 0.8 ms a 640x360 frame there, against 1.7 for the scalar loop and 1.0 for
 * the division. Only where AVX2 is present (MULTIPLY_ROWS): without it the 64-bit lanes are
 * emulated and the division is faster. */
typedef double v4d __attribute__((vector_size(32)));
typedef int64_t v4l __attribute__((vector_size(32)));
typedef int32_t v4i __attribute__((vector_size(16)));
typedef uint16_t v4u16 __attribute__((vector_size(8)));
typedef float v4f __attribute__((vector_size(16)));
#define ROW_KEYS_VEC(T, V)                                                                    \
    INLINE int64_t row_keys_vec_##T(const T *RESTRICT row, int64_t w,                         \
                                    const double *RESTRICT abt, double inv_s, double lo,      \
                                    double hi, int64_t *RESTRICT out) {                       \
        const double a0 = abt[0], a1 = abt[1], a2 = abt[2];                                   \
        const double b0 = abt[3], b1 = abt[4], b2 = abt[5];                                   \
        const double t0 = abt[6], t1 = abt[7], t2 = abt[8];                                   \
        const v4d lane = {0.0, 1.0, 2.0, 3.0};                                                \
        v4l near = {0, 0, 0, 0};                                                              \
        int64_t u = 0;                                                                        \
        for (; u + 4 <= w; u += 4) {                                                          \
            V packed;                                                                         \
            memcpy(&packed, row + u, sizeof packed);                                          \
            const v4d raw = __builtin_convertvector(packed, v4d);                             \
            const v4l ok = (raw >= lo) & (raw <= hi);                                         \
            const v4d d = (v4d)((v4l)raw & ok);                                               \
            const v4d fu = lane + (double)u;                                                  \
            const v4d x = (d * (a0 * fu + b0) + t0) * inv_s + OFFSET;                         \
            const v4d y = (d * (a1 * fu + b1) + t1) * inv_s + OFFSET;                         \
            const v4d z = (d * (a2 * fu + b2) + t2) * inv_s + OFFSET;                         \
            const v4i ix = __builtin_convertvector(x, v4i);                                   \
            const v4i iy = __builtin_convertvector(y, v4i);                                   \
            const v4i iz = __builtin_convertvector(z, v4i);                                   \
            const v4d fx = x - __builtin_convertvector(ix, v4d);                              \
            const v4d fy = y - __builtin_convertvector(iy, v4d);                              \
            const v4d fz = z - __builtin_convertvector(iz, v4d);                              \
            near |= ok & ((fx < NEAR_FACE) | (fx > 1.0 - NEAR_FACE) | (fy < NEAR_FACE) |      \
                          (fy > 1.0 - NEAR_FACE) | (fz < NEAR_FACE) | (fz > 1.0 - NEAR_FACE)); \
            const v4l key = (__builtin_convertvector(ix, v4l) << (2 * BITS)) |                \
                            (__builtin_convertvector(iy, v4l) << BITS) |                      \
                            __builtin_convertvector(iz, v4l);                                 \
            const v4l keys = (key & ok) | ~ok;                                                \
            memcpy(out + u, &keys, sizeof keys);                                              \
        }                                                                                     \
        return (near[0] | near[1] | near[2] | near[3]) |                                     \
               row_keys_fast_##T(row, u, w, abt, inv_s, lo, hi, out);                         \
    }

ROW_KEYS_VEC(uint16_t, v4u16)
ROW_KEYS_VEC(float, v4f)
#else
#define ROW_KEYS_VEC(T)                                                                       \
    INLINE int64_t row_keys_vec_##T(const T *RESTRICT row, int64_t w,                         \
                                    const double *RESTRICT abt, double inv_s, double lo,      \
                                    double hi, int64_t *RESTRICT out) {                       \
        return row_keys_fast_##T(row, 0, w, abt, inv_s, lo, hi, out);                         \
    }
ROW_KEYS_VEC(uint16_t)
ROW_KEYS_VEC(float)
#endif

/* A row's keys as row_keys_T computes them, by the fastest of the passes above on this CPU
 * (row_keys_vec_T is the scalar multiplication where the vector types are not used). */
#define ROW_KEYS_ANY(T)                                                                       \
    INLINE void row_keys_any_##T(const T *RESTRICT row, int64_t w, const double *RESTRICT abt, \
                                 double s, double lo, double hi, int64_t *RESTRICT out) {     \
        if (!MULTIPLY_ROWS || row_keys_vec_##T(row, w, abt, 1.0 / s, lo, hi, out))           \
            row_keys_##T(row, w, abt, s, lo, hi, out);                                        \
    }

ROW_KEYS_ANY(uint16_t)
ROW_KEYS_ANY(float)

/* The slot of key, claimed (and counted in used) if the key is new; NO_SLOT when the table
 * is full. */
INLINE int64_t claim_slot(int64_t *keys, int64_t cap, int64_t key, unsigned shift,
                          int64_t *used) {
    const int64_t slot = find_slot(keys, cap, key, shift);
    if (slot >= 0 || slot == NO_SLOT) return slot;
    keys[(-1 - slot) * REC] = key;
    (*used)++;
    return -1 - slot;
}

/* Row v's coefficients (a_k, b_k(v), t_k for k = x, y, z) as row_keys_T takes them. */
INLINE void row_coefficients(const double *coef, int64_t v, double *abt) {
    const double fv = (double)v;
    abt[0] = coef[0], abt[1] = coef[4], abt[2] = coef[8];
    abt[3] = coef[1] + coef[2] * fv;
    abt[4] = coef[5] + coef[6] * fv;
    abt[5] = coef[9] + coef[10] * fv;
    abt[6] = coef[3], abt[7] = coef[7], abt[8] = coef[11];
}

/* One run's key and point sums, a_k sum(u d) + b_k(v) sum(d) + t_k n, with its count n. */
INLINE void emit_run(int64_t *out_keys, double *out_vals, int64_t r, int64_t key,
                     const double *abt, double sum_ud, double sum_d, double n) {
    double *val = out_vals + r * 4;
    out_keys[r] = key;
    val[0] = abt[0] * sum_ud + abt[3] * sum_d + abt[6] * n;
    val[1] = abt[1] * sum_ud + abt[4] * sum_d + abt[7] * n;
    val[2] = abt[2] * sum_ud + abt[5] * sum_d + abt[8] * n;
    val[3] = n;
}

/* See frame_runs in _kernels.py, for the decoding threads: keys per row, then the frame's
 * runs of equal keys, each as its key and point sum with count (a_k sum(u d) + b_k(v) sum(d)
 * + t_k n, k = x, y, z; n), without touching the table. Returns the number of runs; n_pixels
 * receives the pixels they hold. out_keys and out_vals (4 per run) have room for h * w. */
#define FRAME_RUNS(T)                                                                         \
    CLONES int64_t frame_runs_##T(const T *depth, int64_t h, int64_t w, const double *coef,   \
                                  double s, double lo, double hi, int64_t *row_keys,          \
                                  int64_t *out_keys, double *out_vals, int64_t *n_pixels) {   \
        int64_t n_runs = 0, n_added = 0;                                                      \
        for (int64_t v = 0; v < h; v++) {                                                     \
            double abt[9];                                                                    \
            row_coefficients(coef, v, abt);                                                   \
            const T *row = depth + v * w;                                                     \
            row_keys_any_##T(row, w, abt, s, lo, hi, row_keys);                               \
            int64_t u = 0;                                                                    \
            while (u < w) {                                                                   \
                const int64_t key = row_keys[u];                                              \
                if (key == EMPTY) {                                                           \
                    u++;                                                                      \
                    continue;                                                                 \
                }                                                                             \
                const int64_t u0 = u;                                                         \
                double sum_d = 0.0, sum_ud = 0.0;                                             \
                while (u < w && row_keys[u] == key) {                                         \
                    const double d = (double)row[u];                                          \
                    sum_d += d;                                                               \
                    sum_ud += d * (double)u;                                                  \
                    u++;                                                                      \
                }                                                                             \
                const int64_t n = u - u0;                                                     \
                emit_run(out_keys, out_vals, n_runs++, key, abt, sum_ud, sum_d, (double)n);   \
                n_added += n;                                                                 \
            }                                                                                 \
        }                                                                                     \
        *n_pixels = n_added;                                                                  \
        return n_runs;                                                                        \
    }

FRAME_RUNS(float)

/* The same for 16-bit depth, faster: runs average about three pixels, so the run loop above
 * mispredicts a branch at nearly every run's end. Here each pixel either starts a run or
 * extends the current one without a branch (masks), the run's sums are int64 (exact, so the
 * same values as the double sums above and in the numba twin: every partial sum is an
 * integer below 2^53), and each pixel stores its run's sums so far and its own index as the
 * run's last pixel. Runs cover the whole row (invalid pixels form EMPTY runs, dropped in the
 * second loop), so a run's pixel count is the distance between consecutive last pixels.
 * scratch holds 4 * w values: the row's keys, then per run its last pixel, sum d, sum u d. */
CLONES int64_t frame_runs_uint16_t(const uint16_t *depth, int64_t h, int64_t w,
                                   const double *coef, double s, double lo, double hi,
                                   int64_t *scratch, int64_t *out_keys, double *out_vals,
                                   int64_t *n_pixels) {
    int64_t *RESTRICT keys = scratch;
    int64_t *RESTRICT last = scratch + w;
    int64_t *RESTRICT sum_d = scratch + 2 * w;
    int64_t *RESTRICT sum_ud = scratch + 3 * w;
    int64_t n_runs = 0, n_added = 0;
    for (int64_t v = 0; v < h && w > 0; v++) {
        double abt[9];
        row_coefficients(coef, v, abt);
        const uint16_t *row = depth + v * w;
        row_keys_any_uint16_t(row, w, abt, s, lo, hi, keys);
        int64_t r = -1, prev = ~keys[0], sd = 0, sud = 0;
        for (int64_t u = 0; u < w; u++) {
            const int64_t key = keys[u], d = (int64_t)row[u];
            const int64_t start = key != prev;
            const int64_t keep = start - 1; /* all ones within a run, 0 at its start */
            r += start;
            sd = (sd & keep) + d;
            sud = (sud & keep) + d * u;
            last[r] = u;
            sum_d[r] = sd;
            sum_ud[r] = sud;
            prev = key;
        }
        for (int64_t j = 0, end_before = -1; j <= r; end_before = last[j], j++) {
            const int64_t key = keys[last[j]];
            if (key == EMPTY) continue;
            const int64_t n = last[j] - end_before;
            emit_run(out_keys, out_vals, n_runs++, key, abt, (double)sum_ud[j], (double)sum_d[j],
                     (double)n);
            n_added += n;
        }
    }
    *n_pixels = n_added;
    return n_runs;
}

/* For the thread that owns the table: each run's sums added to its key's slot, in order.
 * 0, or -1 if the table filled up (the caller keeps room). */
int64_t add_runs(double *table, int64_t cap, int64_t *state, const int64_t *run_keys,
                 const double *run_vals, int64_t n) {
    int64_t *keys = (int64_t *)table;
    const unsigned shift = (unsigned)state[1];
    int64_t used = state[0];
    for (int64_t i = 0; i < n; i++) {
        /* The keys are known ahead: ask for the slot PREFETCH runs on now, so that many
         * cache misses are under way at once instead of one after another. */
        if (i + PREFETCH < n) {
            const uint64_t ahead = ((uint64_t)run_keys[i + PREFETCH] * GOLDEN) >> shift;
            PREFETCH_RW(table + ahead * REC);
        }
        const int64_t slot = claim_slot(keys, cap, run_keys[i], shift, &used);
        if (slot == NO_SLOT) {
            state[0] = used;
            return -1;
        }
        double *rec = table + slot * REC;
        for (int k = 0; k < 4; k++) rec[1 + k] += run_vals[i * 4 + k];
    }
    state[0] = used;
    return 0;
}

/* (n, 3) points with their packed keys, one slot per key. 0, or -1 if the table filled up. */
int64_t add_points(double *table, int64_t cap, int64_t *state, const int64_t *point_keys,
                   const double *points, int64_t n) {
    int64_t *keys = (int64_t *)table;
    const unsigned shift = (unsigned)state[1];
    int64_t used = state[0];
    for (int64_t i = 0; i < n; i++) {
        const int64_t slot = claim_slot(keys, cap, point_keys[i], shift, &used);
        if (slot == NO_SLOT) {
            state[0] = used;
            return -1;
        }
        double *rec = table + slot * REC;
        for (int k = 0; k < 3; k++) rec[1 + k] += points[i * 3 + k];
        rec[4] += 1.0;
    }
    state[0] = used;
    return 0;
}

/* Every entry of table into the empty new_table. 0, or -1 for a key found twice or no free
 * slot (a corrupt table: VoxelTable never makes one). */
int64_t rehash(const double *table, int64_t cap, double *new_table, int64_t new_cap,
               int64_t new_shift) {
    const int64_t *keys = (const int64_t *)table;
    const int64_t *new_keys = (const int64_t *)new_table;
    for (int64_t i = 0; i < cap; i++) {
        const int64_t key = keys[i * REC];
        if (key != EMPTY) {
            const int64_t found = find_slot(new_keys, new_cap, key, (unsigned)new_shift);
            if (found >= 0 || found == NO_SLOT) return -1;
            const int64_t slot = -1 - found;
            for (int k = 0; k < REC; k++) new_table[slot * REC + k] = table[i * REC + k];
        }
    }
    return 0;
}

/* The used entries in slot order, at most n of them: keys (n,) and sums with counts (n, 4).
 * Returns how many slots are used (the caller checks that it is n). */
int64_t compact(const double *table, int64_t cap, int64_t n, int64_t *out_keys,
                double *out_vals) {
    const int64_t *keys = (const int64_t *)table;
    int64_t j = 0;
    for (int64_t i = 0; i < cap; i++) {
        if (keys[i * REC] != EMPTY) {
            if (j < n) {
                out_keys[j] = keys[i * REC];
                for (int k = 0; k < 4; k++) out_vals[j * 4 + k] = table[i * REC + 1 + k];
            }
            j++;
        }
    }
    return j;
}

/* How many of the voxels `order` lists hold at least min_points points. */
int64_t count_at_least(const double *vals, const int64_t *order, int64_t n, double min_points) {
    int64_t m = 0;
    for (int64_t i = 0; i < n; i++) m += vals[order[i] * 4 + 3] >= min_points;
    return m;
}

/* Those voxels in that order: centroids (m, 3), counts (m,), voxel coordinates (m, 3). */
void gather_centroids(const int64_t *keys, const double *vals, const int64_t *order, int64_t n,
                      double min_points, double *pts, int64_t *counts, int64_t *vox) {
    const int64_t mask = ((int64_t)1 << BITS) - 1;
    const int64_t off = (int64_t)1 << (BITS - 1);
    int64_t j = 0;
    for (int64_t i = 0; i < n; i++) {
        const int64_t o = order[i];
        const double c = vals[o * 4 + 3];
        if (c >= min_points) {
            for (int k = 0; k < 3; k++) pts[j * 3 + k] = vals[o * 4 + k] / c;
            counts[j] = (int64_t)c;
            const int64_t key = keys[o];
            vox[j * 3 + 0] = ((key >> (2 * BITS)) & mask) - off;
            vox[j * 3 + 1] = ((key >> BITS) & mask) - off;
            vox[j * 3 + 2] = (key & mask) - off;
            j++;
        }
    }
}

/* ---- exact k nearest neighbours on a grid (statistical outlier removal) ------------------
 *
 * The points come sorted by grid cell (cell size h, integer cell coordinates packed like
 * voxel keys); cells lists each occupied cell's key, first point and point count. For each
 * query point the cells are visited ring by ring (Chebyshev distance r from its own cell):
 * once ring r is done and k candidates are held, every point not yet seen lies at least
 * r * h away, so if the k-th smallest squared distance is at most (r h)^2 the k are final.
 * Squared distances are summed in axis order, as scipy's cKDTree does, so the distances are
 * the ones it returns, bit for bit. */

/* Restore the max-heap order of heap[0, size) after its root changed. */
static void sift_down(double *heap, int64_t size) {
    int64_t i = 0;
    for (;;) {
        const int64_t l = 2 * i + 1, r = l + 1;
        int64_t m = i;
        if (l < size && heap[l] > heap[m]) m = l;
        if (r < size && heap[r] > heap[m]) m = r;
        if (m == i) return;
        const double t = heap[m];
        heap[m] = heap[i];
        heap[i] = t;
        i = m;
    }
}

static void heap_push(double *heap, int64_t *size, int64_t k, double d2) {
    /* a max-heap of the k smallest values seen */
    if (*size < k) {
        int64_t i = (*size)++;
        heap[i] = d2;
        while (i > 0) {
            const int64_t parent = (i - 1) / 2;
            if (heap[parent] >= heap[i]) break;
            const double t = heap[parent];
            heap[parent] = heap[i];
            heap[i] = t;
            i = parent;
        }
    } else if (d2 < heap[0]) {
        heap[0] = d2;
        sift_down(heap, k);
    }
}

/* Summed in axis order from 0.0, as cKDTree sums them. */
static inline double squared_distance(const double *p, const double *o) {
    const double d0 = p[0] - o[0], d1 = p[1] - o[1], d2 = p[2] - o[2];
    double s = 0.0;
    s += d0 * d0;
    s += d1 * d1;
    s += d2 * d2;
    return s;
}

/* The heap's k values in ascending order, in place (heapsort's second half). */
static void heap_sort(double *heap, int64_t k) {
    for (int64_t end = k - 1; end > 0; end--) {
        const double top = heap[0];
        heap[0] = heap[end];
        heap[end] = top;
        sift_down(heap, end);
    }
}

/* The cell table: open addressing from cell key to cell index (cap a power of two). */
int64_t knn_cell_table(const int64_t *cell_keys, int64_t n_cells, int64_t *table, int64_t cap,
                       int64_t shift) {
    for (int64_t i = 0; i < cap; i++) table[i] = -1;
    for (int64_t c = 0; c < n_cells; c++) {
        int64_t i = (int64_t)(((uint64_t)cell_keys[c] * GOLDEN) >> shift);
        int64_t probes = 0;
        while (table[i] >= 0) {
            i = (i + 1) & (cap - 1);
            if (++probes >= cap) return -1;
        }
        table[i] = c;
    }
    return 0;
}

static int64_t knn_find_cell(const int64_t *table, int64_t cap, int64_t shift,
                             const int64_t *cell_keys, int64_t key) {
    int64_t i = (int64_t)(((uint64_t)key * GOLDEN) >> shift);
    for (int64_t probes = 0; probes < cap; probes++) {
        const int64_t c = table[i];
        if (c < 0) return -1;
        if (cell_keys[c] == key) return c;
        i = (i + 1) & (cap - 1);
    }
    return -1;
}

/* The k smallest of v[0, n) moved to v[0, k) (in no order), by quickselect with a median
 * of three pivot: linear in n, where pushing every candidate through a heap of k cost a
 * sift-down for most of the ones kept (two thirds of the search's time for k = 50). */
static void select_smallest(double *v, int64_t n, int64_t k) {
    int64_t lo = 0, hi = n - 1;
    while (hi > lo) {
        const int64_t mid = lo + (hi - lo) / 2;
        /* order v[lo], v[mid], v[hi]; the median goes to mid */
        if (v[mid] < v[lo]) { const double t = v[mid]; v[mid] = v[lo]; v[lo] = t; }
        if (v[hi] < v[lo]) { const double t = v[hi]; v[hi] = v[lo]; v[lo] = t; }
        if (v[hi] < v[mid]) { const double t = v[hi]; v[hi] = v[mid]; v[mid] = t; }
        const double pivot = v[mid];
        int64_t i = lo, j = hi;
        while (i <= j) {
            while (v[i] < pivot) i++;
            while (v[j] > pivot) j--;
            if (i <= j) {
                const double t = v[i];
                v[i] = v[j];
                v[j] = t;
                i++;
                j--;
            }
        }
        /* now v[lo..j] <= pivot <= v[i..hi], and v(j, i) == pivot */
        if (k - 1 <= j) hi = j;
        else if (k - 1 >= i) lo = i;
        else return;
    }
}

/* v[0, n) ascending (n is k: a few dozen). */
static void insertion_sort(double *v, int64_t n) {
    for (int64_t i = 1; i < n; i++) {
        const double x = v[i];
        int64_t j = i - 1;
        while (j >= 0 && v[j] > x) {
            v[j + 1] = v[j];
            j--;
        }
        v[j + 1] = x;
    }
}

/* For the query points q0 <= q < q1 (indices into pts): their k smallest distances to pts,
 * ascending, in out (k per query). pts (N, 3) sorted by cell; cell (N, 3) their integer
 * cells; cell_keys, cell_start, cell_count per occupied cell; the cell table from
 * knn_cell_table. A query whose k nearest are not all within max_ring rings gets NaN (the
 * caller answers it otherwise). Returns 0, or -2 out of memory. The candidates' squared
 * distances are collected ring by ring and the k smallest selected after each ring: the
 * same k values as knn_brute's heap, so the same distances. */
int64_t knn_distances(const double *pts, const int64_t *cell, int64_t k, double h,
                      const int64_t *cell_keys, const int64_t *cell_start,
                      const int64_t *cell_count, const int64_t *table, int64_t cap,
                      int64_t shift, int64_t max_ring, int64_t q0, int64_t q1, double *out) {
    /* the squared distances of the candidates so far (after each ring only the k smallest
     * are kept), grown as needed */
    int64_t room = 4096 > 2 * k ? 4096 : 2 * k;
    double *cand = malloc(sizeof(double) * (size_t)room);
    if (!cand) return -2;
    const int64_t mask = ((int64_t)1 << BITS) - 1;
    for (int64_t q = q0; q < q1; q++) {
        const double *p = pts + q * 3;
        const int64_t cx = cell[q * 3], cy = cell[q * 3 + 1], cz = cell[q * 3 + 2];
        int64_t size = 0;
        int done = 0;
        for (int64_t r = 0; r <= max_ring && !done; r++) {
            for (int64_t dx = -r; dx <= r; dx++) {
                for (int64_t dy = -r; dy <= r; dy++) {
                    const int64_t on_shell = dx == -r || dx == r || dy == -r || dy == r;
                    for (int64_t dz = -r; dz <= r; dz += (on_shell || r == 0) ? 1 : 2 * r) {
                        const int64_t key = (((cx + dx) & mask) << (2 * BITS)) |
                                            (((cy + dy) & mask) << BITS) | ((cz + dz) & mask);
                        const int64_t c = knn_find_cell(table, cap, shift, cell_keys, key);
                        if (c < 0) continue;
                        const int64_t start = cell_start[c], count = cell_count[c];
                        if (size + count > room) {
                            int64_t grown = 2 * room;
                            while (size + count > grown) grown *= 2;
                            double *more = realloc(cand, sizeof(double) * (size_t)grown);
                            if (!more) {
                                free(cand);
                                return -2;
                            }
                            cand = more, room = grown;
                        }
                        for (int64_t j = 0; j < count; j++)
                            cand[size + j] = squared_distance(p, pts + (start + j) * 3);
                        size += count;
                    }
                }
            }
            if (size < k) continue;
            /* the k nearest so far, and the k-th of them: the heap's top in knn_brute */
            select_smallest(cand, size, k);
            size = k;
            double kth = cand[0];
            for (int64_t i = 1; i < k; i++)
                if (cand[i] > kth) kth = cand[i];
            /* every point not seen yet lies at least r h away (a margin for the rounding of
             * the squared distances) */
            const double reach = (double)r * h;
            if (kth < reach * reach * (1.0 - 1e-9)) done = 1;
        }
        if (!done) { /* isolated beyond max_ring cells: left to the caller (NaN) */
            for (int64_t i = 0; i < k; i++) out[(q - q0) * k + i] = NAN;
            continue;
        }
        insertion_sort(cand, k);
        for (int64_t i = 0; i < k; i++) out[(q - q0) * k + i] = sqrt(cand[i]);
    }
    free(cand);
    return 0;
}

/* The k nearest distances of the points queries[0, nq) among all n points, by looking at
 * every point: for the few points that knn_distances leaves isolated (far from the rest,
 * beyond its rings), with the same sums and heap, so the same values. */
int64_t knn_brute(const double *pts, int64_t n, int64_t k, const int64_t *queries, int64_t nq,
                  double *out) {
    double *heap = malloc(sizeof(double) * (size_t)(k > 0 ? k : 1));
    if (!heap) return -2;
    for (int64_t q = 0; q < nq; q++) {
        const double *p = pts + queries[q] * 3;
        int64_t size = 0;
        for (int64_t j = 0; j < n; j++) heap_push(heap, &size, k, squared_distance(p, pts + j * 3));
        heap_sort(heap, k);
        for (int64_t i = 0; i < k; i++) out[q * k + i] = sqrt(heap[i]);
    }
    free(heap);
    return 0;
}
