/* PNG row unfiltering for 16-bit greyscale depth images, compiled when ipmap is installed.
 *
 * Why ipmap decodes these PNGs itself: decoding is the largest single cost of fusing depth
 * frames, and OpenCV's libpng spends about 40 % of it unfiltering rows byte by byte through
 * its transform machinery, the rest inflating with zlib. ipmap/formats/png16.py checks the
 * file's chunks and CRCs, inflates with libdeflate (the `deflate` package, about twice as
 * fast as zlib) and calls this for the five PNG filters (PNG specification, section 9), which
 * also turns big-endian samples into native uint16. Files it does not take go to OpenCV.
 * Called through ctypes, which releases the GIL for the call; a plain C library, never
 * imported. tests/formats/test_png16.py checks the results against OpenCV pixel for pixel.
 */
#include <stdint.h>
#include <stdlib.h>

#if defined(__FAST_MATH__) || defined(__ASSOCIATIVE_MATH__) || defined(__RECIPROCAL_MATH__) || \
    (defined(__FINITE_MATH_ONLY__) && __FINITE_MATH_ONLY__)
/* No floating point here, but an unsafe-math build links start-up code that flushes
 * subnormal floats to zero for the whole process once this library loads. */
#error "ipmap's PNG kernels must be built with IEEE arithmetic (no fast or unsafe math)"
#endif

static inline uint8_t paeth(int a, int b, int c) {
    const int p = a + b - c;
    const int pa = abs(p - a), pb = abs(p - b), pc = abs(p - c);
    if (pa <= pb && pa <= pc) return (uint8_t)a;
    return (uint8_t)(pb <= pc ? b : c);
}

/* Unfilter `rows` scanlines of `width` 16-bit samples (each scanline: a filter-type byte,
 * then 2 * width big-endian bytes) in `raw`, in place: the image (rows x width, native
 * order) ends up at the start of the buffer, so decoding needs one buffer, not two (half the
 * fresh pages per frame). Row y's samples land y + 1 bytes before its filtered bytes, and
 * each sample is written after its own two bytes are read, so no unread byte is overwritten
 * (the pointers alias: no restrict). Samples are two independent byte lanes: each byte's
 * left neighbour is the byte two back. Returns 0, or 1 + the index of the first row with an
 * unknown filter type (rows before it are done, the rest undefined). */
int64_t unfilter16(uint8_t *raw, int64_t rows, int64_t width) {
    uint16_t *out = (uint16_t *)raw;
    const int64_t stride = 2 * width + 1;
    for (int64_t y = 0; y < rows; y++) {
        const uint8_t type = raw[y * stride];
        const uint8_t *f = raw + y * stride + 1;
        uint16_t *cur = out + y * width;
        const uint16_t *prev = y > 0 ? out + (y - 1) * width : NULL;
        int ah = 0, al = 0; /* left sample's bytes */
        int ch = 0, cl = 0; /* upper-left sample's bytes */
        switch (type) {
        case 0:
            for (int64_t x = 0; x < width; x++) cur[x] = (uint16_t)((f[2 * x] << 8) | f[2 * x + 1]);
            break;
        case 1:
            for (int64_t x = 0; x < width; x++) {
                ah = (f[2 * x] + ah) & 0xff;
                al = (f[2 * x + 1] + al) & 0xff;
                cur[x] = (uint16_t)((ah << 8) | al);
            }
            break;
        case 2:
            if (prev == NULL) {
                for (int64_t x = 0; x < width; x++)
                    cur[x] = (uint16_t)((f[2 * x] << 8) | f[2 * x + 1]);
                break;
            }
            for (int64_t x = 0; x < width; x++) {
                const int bh = prev[x] >> 8, bl = prev[x] & 0xff;
                cur[x] = (uint16_t)((((f[2 * x] + bh) & 0xff) << 8) | ((f[2 * x + 1] + bl) & 0xff));
            }
            break;
        case 3:
            for (int64_t x = 0; x < width; x++) {
                const int bh = prev ? prev[x] >> 8 : 0, bl = prev ? prev[x] & 0xff : 0;
                ah = (f[2 * x] + ((ah + bh) >> 1)) & 0xff;
                al = (f[2 * x + 1] + ((al + bl) >> 1)) & 0xff;
                cur[x] = (uint16_t)((ah << 8) | al);
            }
            break;
        case 4:
            for (int64_t x = 0; x < width; x++) {
                const int bh = prev ? prev[x] >> 8 : 0, bl = prev ? prev[x] & 0xff : 0;
                ah = (f[2 * x] + paeth(ah, bh, ch)) & 0xff;
                al = (f[2 * x + 1] + paeth(al, bl, cl)) & 0xff;
                ch = bh;
                cl = bl;
                cur[x] = (uint16_t)((ah << 8) | al);
            }
            break;
        default:
            return y + 1;
        }
    }
    return 0;
}
