/* The decimal formatting of ipmap/formats/_text_kernels.py (numba) in C, compiled when ipmap
 * is installed; the method is described there and in _decimal.py.
 *
 * Why a second implementation: numba's import and cache loading cost 0.3-0.5 s in every
 * iPlanner-compatible export, more than writing the text maps takes. This code follows the
 * numba kernel operation for operation (Dekker's product needs every multiply and add
 * rounded on its own: -ffp-contract=off), so the bytes written are the same
 * (tests/formats/test_native.py). Called through ctypes (ipmap/formats/_ckernels.py); a
 * plain C library, never imported.
 */
#include <math.h>
#include <stdint.h>

#if defined(__FAST_MATH__) || defined(__ASSOCIATIVE_MATH__) || defined(__RECIPROCAL_MATH__) || \
    (defined(__FINITE_MATH_ONLY__) && __FINITE_MATH_ONLY__)
/* Reassociated or contracted arithmetic breaks Dekker's exact product: the digits would be
 * wrong. Failing here makes the optional build fall back to numba. */
#error "ipmap's text kernels must be built with IEEE arithmetic (no fast or unsafe math)"
#endif

#define MIN_ABS 1e-270
#define MAX_ABS 1e270
#define K_MIN (-290)
static const double SPLIT = 134217729.0; /* 2^27 + 1 */
static const int64_t E16 = 10000000000000000LL;
static const int64_t E17 = 100000000000000000LL;

/* p + e == a * b exactly (Dekker). */
static void two_prod(double a, double b, double *p, double *e) {
    const double pp = a * b;
    double c = SPLIT * a;
    const double ah = c - (c - a);
    const double al = a - ah;
    c = SPLIT * b;
    const double bh = c - (c - b);
    const double bl = b - bh;
    *p = pp;
    *e = ((ah * bh - pp) + ah * bl + al * bh) + al * bl;
}

/* Write x at buf + pos; the new position, or -1 if x needs the caller's fallback. */
static int64_t write_value(double x, uint8_t *buf, int64_t pos, const double *p10_hi,
                           const double *p10_lo) {
    if (x != x) {
        buf[pos] = 'n';
        buf[pos + 1] = 'a';
        buf[pos + 2] = 'n';
        return pos + 3;
    }
    const int neg = x < 0.0 || (x == 0.0 && signbit(x));
    const double a = x < 0.0 ? -x : x;
    if (neg) buf[pos++] = '-';
    if (a == 0.0) {
        buf[pos] = '0';
        buf[pos + 1] = '.';
        buf[pos + 2] = '0';
        return pos + 3;
    }
    if (a == INFINITY) {
        buf[pos] = 'i';
        buf[pos + 1] = 'n';
        buf[pos + 2] = 'f';
        return pos + 3;
    }
    if (a < MIN_ABS || a > MAX_ABS) return -1;
    int bin_exp;
    const double mant = frexp(a, &bin_exp);
    int64_t e10 = (int64_t)floor((double)(bin_exp - 1) * 0.30102999566398120);
    int64_t n = 0, k = 0;
    double hi = 0.0, lo = 0.0;
    int found = 0;
    for (int attempt = 0; attempt < 3; attempt++) {
        k = 16 - e10;
        double p, err;
        two_prod(a, p10_hi[k - K_MIN], &p, &err);
        err += a * p10_lo[k - K_MIN];
        hi = p + err;
        lo = err - (hi - p);
        n = (int64_t)hi + (int64_t)floor(lo + 0.5);
        if (n < E16) {
            e10 -= 1;
        } else if (n >= E17) {
            e10 += 1;
        } else {
            found = 1;
            break;
        }
    }
    if (!found) return -1;
    double h = 0.5 * (nextafter(a, INFINITY) - a) * p10_hi[k - K_MIN];
    if (mant == 0.5) h *= 0.5;
    const int64_t whole = (int64_t)hi;
    int64_t m = (n + 50) / 100 * 100;
    if (fabs((double)(m - whole) - lo) < 0.99 * h) {
        n = m;
    } else {
        m = (n + 5) / 10 * 10;
        if (fabs((double)(m - whole) - lo) < 0.99 * h) n = m;
    }
    if (n >= E17) {
        n /= 10;
        e10 += 1;
    }
    int digits[17];
    for (int i = 16; i >= 0; i--) {
        digits[i] = (int)(n % 10);
        n /= 10;
    }
    int last = 16;
    while (last > 1 && digits[last] == 0) last--;
    buf[pos] = (uint8_t)('0' + digits[0]);
    buf[pos + 1] = '.';
    pos += 2;
    for (int i = 1; i <= last; i++) buf[pos++] = (uint8_t)('0' + digits[i]);
    if (e10 != 0) {
        buf[pos++] = 'e';
        if (e10 < 0) {
            buf[pos++] = '-';
            e10 = -e10;
        }
        if (e10 >= 100) buf[pos++] = (uint8_t)('0' + e10 / 100);
        if (e10 >= 10) buf[pos++] = (uint8_t)('0' + (e10 / 10) % 10);
        buf[pos++] = (uint8_t)('0' + e10 % 10);
    }
    return pos;
}

/* The rows of values (rows x cols) as space-separated lines in buf (room for
 * MAX_VALUE_BYTES per value and a newline per row, see _decimal.py): the byte count, or
 * -1 - (the first row holding a value that needs the fallback). */
int64_t format_rows(const double *values, int64_t rows, int64_t cols, uint8_t *buf,
                    const double *p10_hi, const double *p10_lo) {
    int64_t pos = 0;
    for (int64_t r = 0; r < rows; r++) {
        for (int64_t c = 0; c < cols; c++) {
            if (c) buf[pos++] = ' ';
            pos = write_value(values[r * cols + c], buf, pos, p10_hi, p10_lo);
            if (pos < 0) return -1 - r;
        }
        buf[pos++] = '\n';
    }
    return pos;
}
