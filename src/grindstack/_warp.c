/* grindstack._warp: the exact bilinear affine warp of registration's pass 2.
 *
 * affine_bilinear(src, out, coeffs) resamples the photo cut-out ``src`` (uint8 or uint16,
 * (h, w) or (h, w, c), pixels and channels packed, any row stride; the channels may also be
 * stored in reverse order, channel stride -1, as in a view of a BMP file's BGR pixels in RGB
 * order: the module's REVERSED_CHANNELS says this build reads them) into ``out`` (C-contiguous,
 * same dtype and channels) with the inverse affine map ``coeffs`` = (a0, a1, a2, a3, a4, a5):
 * output pixel (x, y) reads the source at (a0 x' + a1 y' + a2, a3 x' + a4 y' + a5) with
 * x' = x + 0.5, y' = y + 0.5.
 *
 * It reproduces bit for bit what grindstack.register._warp_slice_pillow computes with Pillow
 * (13.0, src/libImaging/Geometry.c: ImagingGenericTransform + affine_transform +
 * bilinear_filter32I, mode "I") on the scaled values v * 256 + 128, shifted back by 8 bits:
 * the same double expressions, evaluated in the same order, per output pixel:
 *
 *   xin = a0 * (x + 0.5) + a1 * (y + 0.5) + a2     (likewise yin with a3, a4, a5)
 *   outside (xin < 0 || xin >= w || yin < 0 || yin >= h): 0
 *   xin -= 0.5; ix = FLOOR(xin); dx = xin - ix      (likewise y)
 *   x0 = XCLIP(ix), x1 = XCLIP(ix + 1); rows YCLIP(iy) and iy + 1 (or the same row again
 *   when iy + 1 is outside: Pillow's v2 = v1 gives the same value)
 *   v1 = a + (b - a) * dx on each row (b - a in integers), v = v1 + (v2 - v1) * dy
 *   out = ((INT32)v) >> 8
 *
 * Only hoisting that leaves every floating-point result unchanged is done: the products
 * a0 * (x + 0.5) and a3 * (x + 0.5) are tabulated per column and a1 * (y + 0.5), a4 * (y + 0.5)
 * computed once per row (the same products, then the same two additions in the same order);
 * the coordinates are never accumulated incrementally. For speed: the coordinates of a row are
 * computed first, two pixels at a time with SSE2 (the same IEEE double operations lane by lane),
 * then sampled; the two row lerps are the two lanes of one SSE2 vector; a uint8 pixel's scaled
 * value comes from a table of the exact doubles; pixels one pixel inside the cut-out skip the
 * clamping (which changes nothing there). Without SSE2 the same arithmetic is plain C. Where
 * the processor has AVX2 (asked at import, so one build runs on any x86-64), the coordinates
 * are computed four pixels at a time and a uint8 3-channel pixel's channels are the lanes of
 * one vector: again the same IEEE double operations lane by lane (registration round 4:
 * 8.4 -> 7.0 ms for a 1000x800 photo into an 812x592 crop). On that path four consecutive
 * output pixels that read the same two source rows at consecutive columns, all inside by a pixel
 * (no clamping), are sampled together: the 15 bytes of their corners on each row in one 16-byte
 * load within the row, each channel's values shuffled into four int32 lanes and scaled in
 * integers ((v << 8) + 128, and (b - a) as the difference of those integers: exact, as are
 * their conversions to double, so the same doubles as the table's and their differences), then
 * the same three lerps lane by lane with the four pixels' own dx, dy, the same truncation and
 * shift. Pixels of a group on two neighbouring pairs of rows (the row changes inside it) take
 * their bytes from their own rows, of three loaded. Any other group of four takes the per-pixel
 * path, up to the first pixel that breaks the pattern. Which pixels take which path changes no
 * value: both evaluate the same expressions on the same doubles. Groups are tried only where
 * the map makes them common (|a3| < 0.4, |a0 - 1| < 0.28: rotations up to about 23 degrees);
 * beyond, every pixel takes the per-pixel path as before (5.2 -> 2.8 ms for a 1000x800 BMP photo
 * into a 900x700 crop at 0.7 degrees, nearly every pixel in a group). AVX2 does not include FMA:
 * no fused forms there either. Build with -ffp-contract=off (no fused multiply-add) and without
 * -ffast-math, as setup.py does.
 *
 * The GIL is released around the pixel loop.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#if defined(__SSE2__)
#include <emmintrin.h>
#endif

/* Per output row: the source coordinates of every output pixel, computed in a loop with no
 * data-dependent memory access (vectorisable), then used by the sampling loop. */
typedef struct {
    double *ax, *ay;  /* per column: a0 * (x + 0.5), a3 * (x + 0.5) */
    double *dx, *dy;  /* per pixel of the row: the fractions */
    int *ix, *iy;     /* per pixel of the row: FLOOR of the shifted coordinates */
    int *ok;          /* per pixel of the row: inside the source */
} Scratch;

static void
row_coordinates(const Scratch *s, Py_ssize_t ow, double b1, double b4, double a2, double a5,
                double xsize, double ysize) {
    /* restrict: the stores must not force reloads of the inputs, so that the loop vectorises */
    const double *restrict ax = s->ax, *restrict ay = s->ay;
    double *restrict dxs = s->dx, *restrict dys = s->dy;
    int *restrict ixs = s->ix, *restrict iys = s->iy;
    int *restrict ok = s->ok;
    Py_ssize_t x = 0;
#if defined(__SSE2__)
    /* two pixels at a time, the same IEEE double operations lane by lane */
    const __m128d vb1 = _mm_set1_pd(b1), vb4 = _mm_set1_pd(b4), va2 = _mm_set1_pd(a2), va5 = _mm_set1_pd(a5);
    const __m128d vxs = _mm_set1_pd(xsize), vys = _mm_set1_pd(ysize), zero = _mm_setzero_pd();
    const __m128d half = _mm_set1_pd(0.5);
    for (; x + 2 <= ow; x += 2) {
        __m128d xin = _mm_add_pd(_mm_add_pd(_mm_loadu_pd(ax + x), vb1), va2);
        __m128d yin = _mm_add_pd(_mm_add_pd(_mm_loadu_pd(ay + x), vb4), va5);
        __m128d in = _mm_and_pd(_mm_and_pd(_mm_cmpge_pd(xin, zero), _mm_cmplt_pd(xin, vxs)),
                                _mm_and_pd(_mm_cmpge_pd(yin, zero), _mm_cmplt_pd(yin, vys)));
        __m128d xs = _mm_and_pd(_mm_sub_pd(xin, half), in);  /* outside: +0.0 */
        __m128d ys = _mm_and_pd(_mm_sub_pd(yin, half), in);
        /* the 64-bit lane masks as two 32-bit integers (-1 or 0) */
        __m128i xneg = _mm_shuffle_epi32(_mm_castpd_si128(_mm_cmplt_pd(xs, zero)), _MM_SHUFFLE(2, 0, 2, 0));
        __m128i yneg = _mm_shuffle_epi32(_mm_castpd_si128(_mm_cmplt_pd(ys, zero)), _MM_SHUFFLE(2, 0, 2, 0));
        __m128i fx = _mm_add_epi32(_mm_cvttpd_epi32(xs), xneg);
        __m128i fy = _mm_add_epi32(_mm_cvttpd_epi32(ys), yneg);
        _mm_storel_epi64((__m128i *)(ixs + x), fx);
        _mm_storel_epi64((__m128i *)(iys + x), fy);
        _mm_storeu_pd(dxs + x, _mm_sub_pd(xs, _mm_cvtepi32_pd(fx)));
        _mm_storeu_pd(dys + x, _mm_sub_pd(ys, _mm_cvtepi32_pd(fy)));
        _mm_storel_epi64((__m128i *)(ok + x),
                         _mm_sub_epi32(_mm_setzero_si128(),
                                       _mm_shuffle_epi32(_mm_castpd_si128(in), _MM_SHUFFLE(2, 0, 2, 0))));
    }
#endif
    for (; x < ow; x++) {
        /* Pillow: xout = a0 * xin + a1 * yin + a2 (left to right); here ax[x] = a0 * xin and
         * b1 = a1 * yin, likewise for y */
        double xin = ax[x] + b1 + a2;
        double yin = ay[x] + b4 + a5;
        /* Pillow's !(xin < 0 || xin >= xsize || ...), which is the same for every number; a NaN
         * (undefined behaviour in Pillow) is outside here */
        int inside = (xin >= 0.0) & (xin < xsize) & (yin >= 0.0) & (yin < ysize);  /* no branch */
        /* outside pixels get a harmless coordinate (never read) so that the conversions
         * below stay in range */
        double xs = xin - 0.5, ys = yin - 0.5;  /* Pillow: xin -= 0.5 */
        xs = inside ? xs : 0.0;
        ys = inside ? ys : 0.0;
        /* FLOOR(v) = v < 0 ? (int)floor(v) : (int)v; here v >= -0.5, so floor(v) = -1 exactly
         * when v < 0 */
        int fx = (int)xs - (xs < 0.0);
        int fy = (int)ys - (ys < 0.0);
        ixs[x] = fx;
        iys[x] = fy;
        dxs[x] = xs - fx;
        dys[x] = ys - fy;
        ok[x] = inside;
    }
}

/* Pillow's three lerps: v1 = a + (b - a) * dx on row 0 and v2 likewise on row 1, then
 * v1 + (v2 - v1) * dy. With SSE2 the two rows are the two lanes of one vector (the same IEEE
 * double operations). */
#if defined(__SSE2__)
static inline double
lerp3(double p00, double p01, double p10, double p11, double dx, double dy) {
    __m128d a = _mm_set_pd(p10, p00), b = _mm_set_pd(p11, p01);
    __m128d v = _mm_add_pd(a, _mm_mul_pd(_mm_sub_pd(b, a), _mm_set1_pd(dx)));
    double v1 = _mm_cvtsd_f64(v), v2 = _mm_cvtsd_f64(_mm_unpackhi_pd(v, v));
    return v1 + (v2 - v1) * dy;
}
#else
static inline double
lerp3(double p00, double p01, double p10, double p11, double dx, double dy) {
    double v1 = p00 + (p01 - p00) * dx;
    double v2 = p10 + (p11 - p10) * dx;
    return v1 + (v2 - v1) * dy;
}
#endif
/* One output row for pixel type T and `nc` channels (a compile-time constant for the common
 * channel counts, so that the channel loop is unrolled). Pillow's INT32 arithmetic on the
 * scaled values: a = v * 256 + 128, (b - a) in integers, lerps in double, truncation. */
#define SAMPLE_ROW(T, NC, SCALED, CS)                                                      \
    do {                                                                                   \
        const int nc_ = (NC);                                                              \
        T *restrict o = (T *)orow;                                                         \
        for (Py_ssize_t x = 0; x < ow; x++, o += nc_) {                                    \
            if (!ok[x]) {                                                                  \
                for (int c = 0; c < nc_; c++) {                                            \
                    o[c] = 0;                                                              \
                }                                                                          \
                continue;                                                                  \
            }                                                                              \
            int fx = ixs[x], fy = iys[x];                                                  \
            double dx = dxs[x], dy = dys[x];                                               \
            const T *r0, *r1;                                                              \
            Py_ssize_t x0, x1;                                                             \
            if ((unsigned)fx < (unsigned)(xs - 1) && (unsigned)fy < (unsigned)(ys - 1)) {  \
                /* inside by a pixel: no clamping */                                       \
                x0 = (Py_ssize_t)fx * nc_;                                                 \
                x1 = x0 + nc_;                                                             \
                r0 = (const T *)(base + (Py_ssize_t)fy * rstride);                         \
                r1 = (const T *)((const char *)r0 + rstride);                              \
            } else {                                                                       \
                /* Pillow's XCLIP, YCLIP, and row y + 1 outside: v2 = v1 (the same row     \
                 * again gives that value) */                                              \
                x0 = (Py_ssize_t)(fx < 0 ? 0 : fx) * nc_;                                  \
                x1 = (Py_ssize_t)(fx + 1 < xs ? fx + 1 : xs - 1) * nc_;                    \
                r0 = (const T *)(base + (Py_ssize_t)(fy < 0 ? 0 : fy) * rstride);          \
                r1 = (const T *)(base + (Py_ssize_t)(fy + 1 < ys ? fy + 1 : ys - 1) * rstride); \
            }                                                                              \
            for (int c = 0; c < nc_; c++) {                                                \
                double v = lerp3(SCALED(r0[x0 + c * (CS)]), SCALED(r0[x1 + c * (CS)]),     \
                                 SCALED(r1[x0 + c * (CS)]), SCALED(r1[x1 + c * (CS)]), dx, dy);  \
                o[c] = (T)(((int32_t)v) >> 8);                                             \
            }                                                                              \
        }                                                                                  \
    } while (0)

/* cs: the step from one channel to the next in the source (1, or -1 for channels stored in
 * reverse order, as in a view of a BMP file's BGR pixels in RGB order) */
#define SAMPLE_ROW_ANY(T, SCALED)                   \
    do {                                            \
        if (cs < 0) {                               \
            if (nc == 3) {                          \
                SAMPLE_ROW(T, 3, SCALED, -1);       \
            } else {                                \
                SAMPLE_ROW(T, nc, SCALED, -1);      \
            }                                       \
            break;                                  \
        }                                           \
        switch (nc) {                               \
            case 1:                                 \
                SAMPLE_ROW(T, 1, SCALED, 1);        \
                break;                              \
            case 3:                                 \
                SAMPLE_ROW(T, 3, SCALED, 1);        \
                break;                              \
            case 4:                                 \
                SAMPLE_ROW(T, 4, SCALED, 1);        \
                break;                              \
            default:                                \
                SAMPLE_ROW(T, nc, SCALED, 1);       \
        }                                           \
    } while (0)

/* Pillow's INT32 pixel v * 256 + 128 as a double (exact: below 2^24); for uint8 a table. The
 * differences (b - a) Pillow takes in integers are then differences of these doubles, which are
 * exact too (integers below 2^25), so every value is Pillow's. */
#define SCALED8_1(v) ((double)(((v) << 8) + 128))
#define SCALED8_4(v) SCALED8_1(v), SCALED8_1(v + 1), SCALED8_1(v + 2), SCALED8_1(v + 3)
#define SCALED8_16(v) SCALED8_4(v), SCALED8_4(v + 4), SCALED8_4(v + 8), SCALED8_4(v + 12)
#define SCALED8_64(v) SCALED8_16(v), SCALED8_16(v + 16), SCALED8_16(v + 32), SCALED8_16(v + 48)
static const double scaled8[256] = {SCALED8_64(0), SCALED8_64(64), SCALED8_64(128), SCALED8_64(192)};
#define SCALED8(v) (scaled8[(v)])
#define SCALED16(v) ((double)(((int32_t)(v) << 8) + 128))

/* uint8, 3 channels, with AVX2 where the processor has it (chosen at import, so the module
 * still runs on any x86-64): a pixel's three channels are three lanes of one vector, the two
 * rows two vectors. Lane by lane the same IEEE double operations on the same values as
 * lerp3 (the scaled values from the same table, (b - a) a difference of exact doubles,
 * v1 = a + (b - a) * dx per row, v = v1 + (v2 - v1) * dy, truncated, >> 8): the same bytes
 * (tests/test_warp_kernel.py compares both paths). */
#if defined(__x86_64__) && defined(__GNUC__) && !defined(GRINDSTACK_NO_AVX2)
#define HAVE_AVX2_PATH 1
#include <immintrin.h>

static int use_avx2 = 0;  /* set at import from __builtin_cpu_supports("avx2") */

/* row_coordinates four pixels at a time with AVX2: lane by lane the same IEEE double
 * operations (the two additions, the ordered comparisons, xin - 0.5), FLOOR as the exact
 * floor (roundpd) of a value >= -0.5, which the conversion then takes exactly, so the
 * fraction xs - floor(xs) is the same subtraction: the same numbers as the SSE2 / C loop. */
__attribute__((target("avx2"))) static void
row_coordinates_avx2(const Scratch *s, Py_ssize_t ow, double b1, double b4, double a2, double a5,
                     double xsize, double ysize) {
    const double *restrict ax = s->ax, *restrict ay = s->ay;
    double *restrict dxs = s->dx, *restrict dys = s->dy;
    int *restrict ixs = s->ix, *restrict iys = s->iy;
    int *restrict ok = s->ok;
    const __m256d vb1 = _mm256_set1_pd(b1), vb4 = _mm256_set1_pd(b4), va2 = _mm256_set1_pd(a2);
    const __m256d va5 = _mm256_set1_pd(a5), vxs = _mm256_set1_pd(xsize), vys = _mm256_set1_pd(ysize);
    const __m256d zero = _mm256_setzero_pd(), half = _mm256_set1_pd(0.5), one = _mm256_set1_pd(1.0);
    Py_ssize_t x = 0;
    for (; x + 4 <= ow; x += 4) {
        __m256d xin = _mm256_add_pd(_mm256_add_pd(_mm256_loadu_pd(ax + x), vb1), va2);
        __m256d yin = _mm256_add_pd(_mm256_add_pd(_mm256_loadu_pd(ay + x), vb4), va5);
        __m256d in = _mm256_and_pd(
            _mm256_and_pd(_mm256_cmp_pd(xin, zero, _CMP_GE_OQ), _mm256_cmp_pd(xin, vxs, _CMP_LT_OQ)),
            _mm256_and_pd(_mm256_cmp_pd(yin, zero, _CMP_GE_OQ), _mm256_cmp_pd(yin, vys, _CMP_LT_OQ)));
        __m256d xs = _mm256_and_pd(_mm256_sub_pd(xin, half), in);  /* outside: +0.0 */
        __m256d ys = _mm256_and_pd(_mm256_sub_pd(yin, half), in);
        __m256d fx = _mm256_floor_pd(xs), fy = _mm256_floor_pd(ys);
        _mm_storeu_si128((__m128i *)(ixs + x), _mm256_cvttpd_epi32(fx));
        _mm_storeu_si128((__m128i *)(iys + x), _mm256_cvttpd_epi32(fy));
        _mm256_storeu_pd(dxs + x, _mm256_sub_pd(xs, fx));
        _mm256_storeu_pd(dys + x, _mm256_sub_pd(ys, fy));
        _mm_storeu_si128((__m128i *)(ok + x), _mm256_cvttpd_epi32(_mm256_and_pd(in, one)));
    }
    if (x < ow) {  /* the last pixels: the portable loop on the rest of the row */
        Scratch rest = {s->ax + x, s->ay + x, s->dx + x, s->dy + x, s->ix + x, s->iy + x, s->ok + x};
        row_coordinates(&rest, ow - x, b1, b4, a2, a5, xsize, ysize);
    }
}

__attribute__((target("avx2"), always_inline)) static inline __m256d
scaled3(const uint8_t *p, int cs) {
    return _mm256_setr_pd(scaled8[p[0]], scaled8[p[cs]], scaled8[p[2 * cs]], 0.0);
}

/* scaled3 for a pixel away from the row's ends: its three channel bytes in one 4-byte load (the
 * fourth byte a neighbour's: that lane is never stored), widened and scaled in integers, then
 * converted: (double)((v << 8) + 128), exactly the table's values. p is channel 0; with the
 * channels in reverse order (cs = -1) the load starts 3 bytes before it, so the pixel must not be
 * its row's first; in order (cs = 1) it reads one byte past the pixel, which must not be the last. */
__attribute__((target("avx2"), always_inline)) static inline __m256d
scaled3_inner(const uint8_t *p, int cs) {
    int32_t w;
    memcpy(&w, cs < 0 ? p - 3 : p, 4);
    __m128i v = _mm_cvtepu8_epi32(_mm_cvtsi32_si128(w));
    if (cs < 0) {
        v = _mm_shuffle_epi32(v, _MM_SHUFFLE(0, 1, 2, 3));  /* bytes c2 c1 c0 at lanes 1..3 -> c0 c1 c2 */
    }
    return _mm256_cvtepi32_pd(_mm_add_epi32(_mm_slli_epi32(v, 8), _mm_set1_epi32(128)));
}

/* One output pixel of sample_row_u8c3_avx2 (the per-pixel path): its three channels are three
 * lanes of one vector, the two rows two vectors. */
__attribute__((target("avx2"), always_inline)) static inline void
sample_px_u8c3_avx2(int cs, const char *base, Py_ssize_t rstride, int xs, int ys, unsigned xinner,
                    int fx, int fy, double dxv, double dyv, uint8_t *restrict o) {
    const uint8_t *r0, *r1;
    Py_ssize_t x0, x1;
    if ((unsigned)fx < (unsigned)(xs - 1) && (unsigned)fy < (unsigned)(ys - 1)) {
        x0 = (Py_ssize_t)fx * 3;
        x1 = x0 + 3;
        r0 = (const uint8_t *)(base + (Py_ssize_t)fy * rstride);
        r1 = r0 + rstride;
    } else {  /* Pillow's XCLIP, YCLIP (as SAMPLE_ROW) */
        x0 = (Py_ssize_t)(fx < 0 ? 0 : fx) * 3;
        x1 = (Py_ssize_t)(fx + 1 < xs ? fx + 1 : xs - 1) * 3;
        r0 = (const uint8_t *)(base + (Py_ssize_t)(fy < 0 ? 0 : fy) * rstride);
        r1 = (const uint8_t *)(base + (Py_ssize_t)(fy + 1 < ys ? fy + 1 : ys - 1) * rstride);
    }
    __m256d dx = _mm256_set1_pd(dxv);
    __m256d a0, b0, a1, b1;
    if ((unsigned)(fx - 1) < xinner && (unsigned)fy < (unsigned)(ys - 1)) {
        /* neither corner pixel is its row's first or last: the 4-byte loads stay in the row */
        a0 = scaled3_inner(r0 + x0, cs), b0 = scaled3_inner(r0 + x1, cs);
        a1 = scaled3_inner(r1 + x0, cs), b1 = scaled3_inner(r1 + x1, cs);
    } else {
        a0 = scaled3(r0 + x0, cs), b0 = scaled3(r0 + x1, cs);
        a1 = scaled3(r1 + x0, cs), b1 = scaled3(r1 + x1, cs);
    }
    __m256d v1 = _mm256_add_pd(a0, _mm256_mul_pd(_mm256_sub_pd(b0, a0), dx));
    __m256d v2 = _mm256_add_pd(a1, _mm256_mul_pd(_mm256_sub_pd(b1, a1), dx));
    __m256d v = _mm256_add_pd(v1, _mm256_mul_pd(_mm256_sub_pd(v2, v1), _mm256_set1_pd(dyv)));
    __m128i q = _mm_srai_epi32(_mm256_cvttpd_epi32(v), 8);
    q = _mm_packus_epi16(_mm_packs_epi32(q, q), q);
    uint32_t w = (uint32_t)_mm_cvtsi128_si32(q);
    o[0] = (uint8_t)w;
    o[1] = (uint8_t)(w >> 8);
    o[2] = (uint8_t)(w >> 16);
}

/* One channel of four output pixels on the fast path of sample_row_u8c3_avx2: from the 16 bytes
 * l0 (row fy) and l1 (row fy + 1), shuffle ma picks the channel's byte of pixels fx + k, mb of
 * pixels fx + k + 1, each into byte 1 of int32 lane k: v << 8. Then Pillow's INT32 values:
 * a = (v << 8) + 128 (the OR sets the low byte, which is 0), b - a = (vb << 8) - (va << 8) in
 * integers, both converted exactly (below 2^24 in magnitude): the same doubles as the table's
 * and their (exact) difference. Lane k then computes pixel x + k's
 * v1 = a0 + (b0 - a0) * dx, v2 = a1 + (b1 - a1) * dx, v = v1 + (v2 - v1) * dy: the same IEEE
 * double operations in the same order as the per-pixel path (and lerp3), then the truncation
 * toward zero, >> 8. */
__attribute__((target("avx2"))) static inline __m128i
lerp4_u8(__m128i la0, __m128i lb0, __m128i la1, __m128i lb1, __m128i ma, __m128i mb, __m256d dx, __m256d dy) {
    const __m128i half = _mm_set1_epi32(128);
    __m128i a0 = _mm_shuffle_epi8(la0, ma), b0 = _mm_shuffle_epi8(lb0, mb);
    __m128i a1 = _mm_shuffle_epi8(la1, ma), b1 = _mm_shuffle_epi8(lb1, mb);
    __m256d v1 = _mm256_add_pd(_mm256_cvtepi32_pd(_mm_or_si128(a0, half)),
                               _mm256_mul_pd(_mm256_cvtepi32_pd(_mm_sub_epi32(b0, a0)), dx));
    __m256d v2 = _mm256_add_pd(_mm256_cvtepi32_pd(_mm_or_si128(a1, half)),
                               _mm256_mul_pd(_mm256_cvtepi32_pd(_mm_sub_epi32(b1, a1)), dx));
    __m256d v = _mm256_add_pd(v1, _mm256_mul_pd(_mm256_sub_pd(v2, v1), dy));
    return _mm_srai_epi32(_mm256_cvttpd_epi32(v), 8);
}

/* The 16 bytes from p, which must be pixel fx's first byte: the 15 of pixels fx .. fx + 4, all in
 * the row, and one more. Where pixel fx + 4 is the row's last (end), from one byte earlier (pixel
 * fx - 1's last, which exists there: fx >= 1), shifted down. */
__attribute__((target("avx2"), always_inline)) static inline __m128i
load16_in_row(const uint8_t *p, int end) {
    return end ? _mm_srli_si128(_mm_loadu_si128((const __m128i *)(p - 1)), 1) : _mm_loadu_si128((const __m128i *)p);
}

/* uint8, 3 channels, AVX2. Fast path: four output pixels x .. x + 3 that are all inside, read
 * consecutive source columns (ix = fx + k) with fx >= 0 and fx + 4 <= xs - 1, and the same source
 * rows fy, fy + 1 (iy equal) with fy + 1 <= ys - 1, or two neighbouring pairs: each pixel's iy is
 * f or f + 1, f + 2 <= ys - 1 (every pixel "inside by a pixel": the per-pixel path would not
 * clamp either). Their corners are pixels fx .. fx + 4 of each row: 15 bytes a row, read in one
 * 16-byte load that stays in the row (load16_in_row). With two pairs of rows the three rows are
 * loaded and each pixel's bytes taken from its own two (a byte blend per lane: its a corners,
 * bytes 3k .. 3k + 2, and its b corners, 3k + 3 .. 3k + 5, are where they are in every row).
 * Lanes of one vector are the four pixels of one channel (lerp4_u8). Any other group takes the
 * per-pixel path up to its first pixel that breaks the first pattern (at least one pixel), then
 * the next group is tried from there. `groups` 0: every pixel on the per-pixel path (see warp). */
__attribute__((target("avx2"), always_inline)) static inline void
sample_row_u8c3_avx2_cs(const Scratch *s, const int cs, Py_ssize_t ow, const char *base, Py_ssize_t rstride,
                        int xs, int ys, int groups, char *orow) {
    const double *restrict dxs = s->dx, *restrict dys = s->dy;
    const int *restrict ixs = s->ix, *restrict iys = s->iy;
    const int *restrict ok = s->ok;
    uint8_t *restrict o = (uint8_t *)orow;
    /* scaled3_inner for pixels fx with 1 <= fx and fx + 1 <= xs - 2: (unsigned)(fx - 1) < xs - 3
     * (none where xs <= 3) */
    const unsigned xinner = xs > 3 ? (unsigned)(xs - 3) : 0u;
    /* the fast path: fx < xs - 4 (none where the row has fewer than 6 pixels) */
    const unsigned xfast = xs >= 6 && ys >= 2 ? (unsigned)(xs - 4) : 0u;
    const unsigned yfast = (unsigned)(ys - 1);
    const unsigned ymixed = ys >= 3 ? (unsigned)(ys - 2) : 0u;  /* f < ys - 2: rows f .. f + 2 */
    /* the byte of channel c of pixel fx + k in the 16 bytes loaded from pixel fx's first byte:
     * 3k + c in order; 3k + 2 - c in reverse order (pixel fx's bytes are channels 2, 1, 0) */
    __m128i ma[3], mb[3];
    for (int c = 0; c < 3; c++) {
        int cb = cs < 0 ? 2 - c : c;
        ma[c] = _mm_setr_epi8(-1, cb, -1, -1, -1, 3 + cb, -1, -1, -1, 6 + cb, -1, -1, -1, 9 + cb, -1, -1);
        mb[c] = _mm_setr_epi8(-1, 3 + cb, -1, -1, -1, 6 + cb, -1, -1, -1, 9 + cb, -1, -1, -1, 12 + cb, -1, -1);
    }
    /* after packing: channel c of pixel k at byte 4c + k; interleaved: at byte 3k + c */
    const __m128i interleave = _mm_setr_epi8(0, 4, 8, 1, 5, 9, 2, 6, 10, 3, 7, 11, -1, -1, -1, -1);
    const __m128i step = _mm_setr_epi32(0, 1, 2, 3), one = _mm_set1_epi32(1);
    /* a lane mask (int32 lanes of -1 or 0) spread over its pixel's bytes 3k .. 3k + 2 (a corners),
     * or 3k + 3 .. 3k + 5 (b corners); the others 0 */
    const __m128i spread_a = _mm_setr_epi8(0, 0, 0, 4, 4, 4, 8, 8, 8, 12, 12, 12, -1, -1, -1, -1);
    const __m128i spread_b = _mm_setr_epi8(-1, -1, -1, 0, 0, 0, 4, 4, 4, 8, 8, 8, 12, 12, 12, -1);
    const Py_ssize_t first = cs < 0 ? -2 : 0;  /* pixel fx's first byte, from its channel 0 */
    Py_ssize_t x = 0;
    while (groups && x + 4 <= ow) {
        int fx = ixs[x], fy = iys[x];
        __m128i vy = _mm_loadu_si128((const __m128i *)(iys + x));
        __m128i cols = _mm_and_si128(_mm_cmpeq_epi32(_mm_loadu_si128((const __m128i *)(ok + x)), one),
                                     _mm_cmpeq_epi32(_mm_loadu_si128((const __m128i *)(ixs + x)),
                                                     _mm_add_epi32(_mm_set1_epi32(fx), step)));
        unsigned m = (unsigned)_mm_movemask_epi8(_mm_and_si128(cols, _mm_cmpeq_epi32(vy, _mm_set1_epi32(fy))));
        /* per lane (pixel k): the 16 bytes its a corners come from (bytes 3k .. 3k + 2) and those its
         * b corners come from (3k + 3 .. 3k + 5), on its rows fy_k and fy_k + 1 */
        __m128i la0 = _mm_setzero_si128(), lb0 = la0, la1 = la0, lb1 = la0;
        int group = 1;
        if (m == 0xFFFF && (unsigned)fx < xfast && (unsigned)fy < yfast) {
            const uint8_t *p0 = (const uint8_t *)(base + (Py_ssize_t)fy * rstride) + (Py_ssize_t)fx * 3 + first;
            la0 = lb0 = load16_in_row(p0, fx + 5 >= xs);
            la1 = lb1 = load16_in_row(p0 + rstride, fx + 5 >= xs);
        } else {
            /* the group's rows f and f + 1 (f the lower of its first and last pixel's: fy is
             * monotonic along a row, but every lane is checked): pixels on row f read rows f, f + 1,
             * those on row f + 1 (lanes `up`) rows f + 1, f + 2, all three rows inside by a pixel */
            int f = fy < iys[x + 3] ? fy : iys[x + 3];
            __m128i up = _mm_cmpeq_epi32(vy, _mm_set1_epi32(f + 1));
            unsigned mm = (unsigned)_mm_movemask_epi8(
                _mm_and_si128(cols, _mm_or_si128(up, _mm_cmpeq_epi32(vy, _mm_set1_epi32(f)))));
            if (mm == 0xFFFF && (unsigned)fx < xfast && (unsigned)f < ymixed) {
                const uint8_t *p0 = (const uint8_t *)(base + (Py_ssize_t)f * rstride) + (Py_ssize_t)fx * 3 + first;
                __m128i l0 = load16_in_row(p0, fx + 5 >= xs), l1 = load16_in_row(p0 + rstride, fx + 5 >= xs);
                __m128i l2 = load16_in_row(p0 + 2 * rstride, fx + 5 >= xs);
                /* lane k's mask over its a bytes, and over its b bytes */
                __m128i sa = _mm_shuffle_epi8(up, spread_a), sb = _mm_shuffle_epi8(up, spread_b);
                la0 = _mm_blendv_epi8(l0, l1, sa);
                lb0 = _mm_blendv_epi8(l0, l1, sb);
                la1 = _mm_blendv_epi8(l1, l2, sa);
                lb1 = _mm_blendv_epi8(l1, l2, sb);
            } else {
                group = 0;
            }
        }
        if (group) {
            __m256d dx = _mm256_loadu_pd(dxs + x), dy = _mm256_loadu_pd(dys + x);
            __m128i q0 = lerp4_u8(la0, lb0, la1, lb1, ma[0], mb[0], dx, dy);
            __m128i q1 = lerp4_u8(la0, lb0, la1, lb1, ma[1], mb[1], dx, dy);
            __m128i q2 = lerp4_u8(la0, lb0, la1, lb1, ma[2], mb[2], dx, dy);
            /* 0 .. 255 each: the saturating packs change nothing */
            __m128i b = _mm_packus_epi16(_mm_packs_epi32(q0, q1), _mm_packs_epi32(q2, q2));
            b = _mm_shuffle_epi8(b, interleave);
            if (x + 6 <= ow) {  /* 16 bytes in the row: the last 4 are pixels x + 4, x + 5's, written next */
                _mm_storeu_si128((__m128i *)o, b);
            } else {
                _mm_storel_epi64((__m128i *)o, b);
                uint32_t w = (uint32_t)_mm_cvtsi128_si32(_mm_srli_si128(b, 8));
                memcpy(o + 8, &w, 4);
            }
            x += 4;
            o += 12;
            continue;
        }
        /* Per pixel up to the first pixel k that breaks the pattern (outside, another row, not
         * the next column): every group starting before it contains it, and fails too. At least
         * one pixel (the first itself outside, or out of the fast path's range). */
        int n = m == 0xFFFF ? 1 : __builtin_ctz(~m) >> 2;
        for (Py_ssize_t e = x + (n ? n : 1); x < e; x++, o += 3) {
            if (!ok[x]) {
                o[0] = o[1] = o[2] = 0;
            } else {
                sample_px_u8c3_avx2(cs, base, rstride, xs, ys, xinner, ixs[x], iys[x], dxs[x], dys[x], o);
            }
        }
    }
    for (; x < ow; x++, o += 3) {
        if (!ok[x]) {
            o[0] = o[1] = o[2] = 0;
        } else {
            sample_px_u8c3_avx2(cs, base, rstride, xs, ys, xinner, ixs[x], iys[x], dxs[x], dys[x], o);
        }
    }
}
/* the channel order a compile-time constant in each copy */
__attribute__((target("avx2"))) static void
sample_row_u8c3_avx2(const Scratch *s, int cs, Py_ssize_t ow, const char *base, Py_ssize_t rstride,
                     int xs, int ys, int groups, char *orow) {
    if (cs < 0) {
        sample_row_u8c3_avx2_cs(s, -1, ow, base, rstride, xs, ys, groups, orow);
    } else {
        sample_row_u8c3_avx2_cs(s, 1, ow, base, rstride, xs, ys, groups, orow);
    }
}
#endif

static void
sample_row(const Scratch *s, int wide, int nc, int cs, Py_ssize_t ow, const char *base,
           Py_ssize_t rstride, int xs, int ys, int groups, char *orow) {
    const double *restrict dxs = s->dx, *restrict dys = s->dy;
    const int *restrict ixs = s->ix, *restrict iys = s->iy;
    const int *restrict ok = s->ok;
    (void)groups;  /* the AVX2 path's only */
#ifdef HAVE_AVX2_PATH
    if (!wide && nc == 3 && use_avx2) {
        sample_row_u8c3_avx2(s, cs, ow, base, rstride, xs, ys, groups, orow);
        return;
    }
#endif
    if (wide) {
        SAMPLE_ROW_ANY(uint16_t, SCALED16);
    } else {
        SAMPLE_ROW_ANY(uint8_t, SCALED8);
    }
}

static void
warp(const double a[6], int wide, int nc, int cs, const char *base, Py_ssize_t rstride, int xs, int ys,
     char *obase, Py_ssize_t ow, Py_ssize_t oh, const Scratch *s) {
    Py_ssize_t ostride = ow * nc * (wide ? 2 : 1);
    /* Whether the AVX2 path tries four-pixel groups (the bytes are the same either way): where
     * the source step along an output row, (a0, a3), is close enough to (1, 0) that many groups
     * of four consecutive output pixels read at most two rows at consecutive columns. A row's
     * source row changes every 1 / |a3| pixels, its column repeats or skips every 1 / |a0 - 1|;
     * with runs too short hardly any group succeeds and the tries only cost. Measured (a
     * 1000x800 photo into a 500x400 crop, rotations): faster up to 22 degrees (1.3 against 1.7 ms
     * at 18), even at 25, 5 % slower at 30, 50 % at 45: |a3| < 0.4 (23.6 degrees). A column that
     * repeats ends a group as a third row would, hence runs of at least about 3.5 pixels there:
     * |a0 - 1| < 0.28. */
    int groups = fabs(a[3]) < 0.4 && fabs(a[0] - 1.0) < 0.28;
    for (Py_ssize_t x = 0; x < ow; x++) {
        double xin = x + 0.5;  /* Pillow: double xin = x + 0.5 */
        s->ax[x] = a[0] * xin;
        s->ay[x] = a[3] * xin;
    }
    for (Py_ssize_t y = 0; y < oh; y++) {
        double yin = y + 0.5;
#ifdef HAVE_AVX2_PATH
        if (use_avx2) {
            row_coordinates_avx2(s, ow, a[1] * yin, a[4] * yin, a[2], a[5], (double)xs, (double)ys);
        } else
#endif
        row_coordinates(s, ow, a[1] * yin, a[4] * yin, a[2], a[5], (double)xs, (double)ys);
        sample_row(s, wide, nc, cs, ow, base, rstride, xs, ys, groups, obase + y * ostride);
    }
}

/* The pixel type of a buffer: 0 uint8, 1 uint16, -1 otherwise. */
static int
pixel_kind(const Py_buffer *b) {
    const char *f = b->format ? b->format : "B";
    if (*f == '@' || *f == '=') {
        f++;
    }
    if (!strcmp(f, "B") && b->itemsize == 1) {
        return 0;
    }
    if (!strcmp(f, "H") && b->itemsize == 2) {
        return 1;
    }
    return -1;
}

static int
read_coeffs(PyObject *obj, double a[6]) {
    PyObject *seq = PySequence_Fast(obj, "coeffs must be a sequence of 6 floats");
    if (!seq) {
        return -1;
    }
    if (PySequence_Fast_GET_SIZE(seq) != 6) {
        PyErr_Format(PyExc_ValueError, "coeffs must have 6 entries, got %zd", PySequence_Fast_GET_SIZE(seq));
        Py_DECREF(seq);
        return -1;
    }
    for (int i = 0; i < 6; i++) {
        a[i] = PyFloat_AsDouble(PySequence_Fast_GET_ITEM(seq, i));
        if (a[i] == -1.0 && PyErr_Occurred()) {
            Py_DECREF(seq);
            return -1;
        }
        if (!isfinite(a[i])) {
            PyErr_SetString(PyExc_ValueError, "coeffs must be finite");
            Py_DECREF(seq);
            return -1;
        }
    }
    Py_DECREF(seq);
    return 0;
}

/* Validate the source and output buffers; on success *nc is the channel count. */
static int
check_buffers(const Py_buffer *src, const Py_buffer *out, int *nc, int *cs) {
    int kind = pixel_kind(src);
    if (kind < 0) {
        PyErr_Format(PyExc_TypeError, "src must be uint8 or uint16 (native byte order), got format '%s'",
                     src->format ? src->format : "B");
        return -1;
    }
    if (pixel_kind(out) != kind) {
        PyErr_Format(PyExc_TypeError, "out must have the dtype of src (format '%s'), got '%s'",
                     src->format ? src->format : "B", out->format ? out->format : "B");
        return -1;
    }
    if (src->ndim != 2 && src->ndim != 3) {
        PyErr_Format(PyExc_ValueError, "src must be (h, w) or (h, w, c), got %d dimensions", src->ndim);
        return -1;
    }
    if (out->ndim != src->ndim) {
        PyErr_Format(PyExc_ValueError, "out must have %d dimensions like src, got %d", src->ndim, out->ndim);
        return -1;
    }
    Py_ssize_t c = src->ndim == 3 ? src->shape[2] : 1;
    if (out->ndim == 3 && out->shape[2] != c) {
        PyErr_Format(PyExc_ValueError, "src and out must have the same number of channels, got %zd and %zd",
                     c, out->ndim == 3 ? out->shape[2] : 1);
        return -1;
    }
    if (src->shape[0] > INT_MAX / 2 || src->shape[1] > INT_MAX / 2) {
        PyErr_SetString(PyExc_ValueError, "src is too large");
        return -1;
    }
    /* channels packed in order, or in reverse order (a BGR file viewed as RGB) */
    *cs = (src->ndim == 3 && c > 1 && src->strides[2] == -src->itemsize) ? -1 : 1;
    if ((src->ndim == 3 && *cs > 0 && src->strides[2] != src->itemsize) || src->strides[1] != c * src->itemsize) {
        PyErr_SetString(PyExc_ValueError, "src must have its pixels and channels packed (each row contiguous, "
                        "the channels in order or in reverse order)");
        return -1;
    }
    if (!PyBuffer_IsContiguous(out, 'C')) {
        PyErr_SetString(PyExc_ValueError, "out must be C-contiguous");
        return -1;
    }
    *nc = (int)c;
    return 0;
}

static int
scratch_alloc(Scratch *s, Py_ssize_t ow) {
    size_t n = (size_t)(ow > 0 ? ow : 1);
    s->ax = malloc(4 * n * sizeof(double));
    s->ix = malloc(3 * n * sizeof(int));
    if (!s->ax || !s->ix) {
        free(s->ax);
        free(s->ix);
        return -1;
    }
    s->ay = s->ax + n;
    s->dx = s->ax + 2 * n;
    s->dy = s->ax + 3 * n;
    s->iy = s->ix + n;
    s->ok = s->ix + 2 * n;
    return 0;
}

/* The read-only source buffer and the writable output buffer of a call; on failure neither is held. */
static int
get_buffers(PyObject *src_obj, Py_buffer *src, PyObject *out_obj, Py_buffer *out) {
    if (PyObject_GetBuffer(src_obj, src, PyBUF_RECORDS_RO) < 0) {
        return -1;
    }
    if (PyObject_GetBuffer(out_obj, out, PyBUF_RECORDS) < 0) {
        PyBuffer_Release(src);
        return -1;
    }
    return 0;
}

PyDoc_STRVAR(affine_bilinear_doc,
"affine_bilinear(src, out, coeffs)\n--\n\n"
"Warp ``src`` (uint8/uint16, (h, w) or (h, w, c), rows with packed pixels, channels in\n"
"order or in reverse order) into ``out``\n"
"(C-contiguous, same dtype and channels) with the inverse affine map ``coeffs`` =\n"
"(a0, a1, a2, a3, a4, a5) (output pixel centre -> source coordinates), bilinear, exactly\n"
"as Pillow's mode \"I\" transform of the values v * 256 + 128, shifted back by 8 bits.\n"
"Pixels reading outside ``src`` are 0. Releases the GIL.");

static PyObject *
affine_bilinear(PyObject *self, PyObject *args) {
    PyObject *src_obj, *out_obj, *coeff_obj;
    if (!PyArg_ParseTuple(args, "OOO:affine_bilinear", &src_obj, &out_obj, &coeff_obj)) {
        return NULL;
    }
    double a[6];
    if (read_coeffs(coeff_obj, a) < 0) {
        return NULL;
    }
    Py_buffer src, out;
    if (get_buffers(src_obj, &src, out_obj, &out) < 0) {
        return NULL;
    }
    PyObject *result = NULL;
    int nc, cs;
    if (check_buffers(&src, &out, &nc, &cs) < 0) {
        goto done;
    }
    Py_ssize_t oh = out.shape[0], ow = out.shape[1];
    int ys = (int)src.shape[0], xs = (int)src.shape[1];
    if (oh > 0 && ow > 0 && (xs == 0 || ys == 0)) {
        memset(out.buf, 0, (size_t)out.len);  /* nothing to read: every pixel is outside */
    } else if (oh > 0 && ow > 0) {
        Scratch s;
        if (scratch_alloc(&s, ow) < 0) {
            PyErr_NoMemory();
            goto done;
        }
        Py_BEGIN_ALLOW_THREADS
        warp(a, pixel_kind(&src), nc, cs, (const char *)src.buf, src.strides[0], xs, ys, (char *)out.buf, ow, oh, &s);
        Py_END_ALLOW_THREADS
        free(s.ax);
        free(s.ix);
    }
    result = Py_NewRef(Py_None);
done:
    PyBuffer_Release(&out);
    PyBuffer_Release(&src);
    return result;
}

/* grey_average_down's row y of any pixel type T and channel count: g[x] = (channel sum) / c */
#define GREY_ROW(T)                                           \
    do {                                                      \
        const T *p = (const T *)img.buf + y * row;            \
        for (Py_ssize_t x = 0; x < n; x++) {                  \
            uint32_t t = 0;                                   \
            for (Py_ssize_t k = 0; k < c; k++) {              \
                t += p[x * c + k];                            \
            }                                                 \
            g[x] = (float)t / nc;                             \
        }                                                     \
    } while (0)

PyDoc_STRVAR(grey_average_down_doc,
"grey_average_down(img, factor, out)\n--\n\n"
"The registered slice's grey average-down for the neighbour shifts, into ``out`` (float32,\n"
"C-contiguous, (h // factor, w // factor)): bit for bit\n"
"``_block_mean_f32(channel_mean(img), factor)`` of grindstack.register (the channels summed\n"
"exactly, converted to float32 and divided by their count in float32; then each block's\n"
"rows summed left to right in float32, those sums added top to bottom, and divided by\n"
"factor * factor in float32), in one pass over ``img`` (uint8 or uint16, (h, w) or (h, w, c),\n"
"C-contiguous, c <= 256) instead of numpy's four. Releases the GIL.");

static PyObject *
grey_average_down(PyObject *self, PyObject *args) {
    PyObject *img_obj, *out_obj;
    int f;
    if (!PyArg_ParseTuple(args, "OiO:grey_average_down", &img_obj, &f, &out_obj)) {
        return NULL;
    }
    Py_buffer img, out;
    if (get_buffers(img_obj, &img, out_obj, &out) < 0) {
        return NULL;
    }
    PyObject *result = NULL;
    int kind = pixel_kind(&img);
    const char *of = out.format ? out.format : "B";
    if (*of == '@' || *of == '=') {
        of++;
    }
    Py_ssize_t c = img.ndim == 3 ? img.shape[2] : 1;
    if (kind < 0 || (img.ndim != 2 && img.ndim != 3) || c < 1 || c > 256 || !PyBuffer_IsContiguous(&img, 'C')) {
        PyErr_SetString(PyExc_ValueError, "img must be C-contiguous uint8 or uint16, (h, w) or (h, w, c <= 256)");
        goto done;
    }
    if (f < 1) {
        PyErr_SetString(PyExc_ValueError, "factor must be at least 1");
        goto done;
    }
    Py_ssize_t h = img.shape[0] / f, w = img.shape[1] / f;
    if (strcmp(of, "f") || out.itemsize != 4 || out.ndim != 2 || out.shape[0] != h || out.shape[1] != w
        || !PyBuffer_IsContiguous(&out, 'C')) {
        PyErr_Format(PyExc_ValueError, "out must be C-contiguous float32 of shape (%zd, %zd)", h, w);
        goto done;
    }
    float *g = malloc((size_t)(w * f > 0 ? w * f : 1) * sizeof(float));
    float *acc = malloc((size_t)(w > 0 ? w : 1) * sizeof(float));
    if (!g || !acc) {
        free(g);
        free(acc);
        PyErr_NoMemory();
        goto done;
    }
    Py_BEGIN_ALLOW_THREADS
    const float nc = (float)c, ff = (float)(f * f);
    float grey3[3 * 255 + 1];  /* (float)t / 3.0f for every sum t of three uint8 channels */
    for (int t = 0; t <= 3 * 255; t++) {
        grey3[t] = (float)t / nc;
    }
    const Py_ssize_t n = w * f, row = img.shape[1] * c;
    for (Py_ssize_t i = 0; i < h; i++) {
        float *o = (float *)out.buf + i * w;
        for (int r = 0; r < f; r++) {
            Py_ssize_t y = i * f + r;
            /* the grey of the row: the channel sum is exact (in integers), one float32 division */
            if (kind == 0 && c == 3) {  /* colour photos: each grey looked up (the same divisions) */
                const uint8_t *p = (const uint8_t *)img.buf + y * row;
                for (Py_ssize_t x = 0; x < n; x++) {
                    g[x] = grey3[p[3 * x] + p[3 * x + 1] + p[3 * x + 2]];
                }
            } else if (kind == 0) {
                GREY_ROW(uint8_t);
            } else {
                GREY_ROW(uint16_t);
            }
            if (f == 4) {  /* SHIFT_FACTOR: the loop unrolled */
                for (Py_ssize_t j = 0; j < w; j++) {
                    float s = ((g[4 * j] + g[4 * j + 1]) + g[4 * j + 2]) + g[4 * j + 3];
                    acc[j] = r == 0 ? s : acc[j] + s;
                }
            } else {
                for (Py_ssize_t j = 0; j < w; j++) {
                    float s = g[j * f];
                    for (int k = 1; k < f; k++) {
                        s += g[j * f + k];
                    }
                    acc[j] = r == 0 ? s : acc[j] + s;
                }
            }
        }
        for (Py_ssize_t j = 0; j < w; j++) {
            o[j] = acc[j] / ff;
        }
    }
    Py_END_ALLOW_THREADS
    free(g);
    free(acc);
    result = Py_NewRef(Py_None);
done:
    PyBuffer_Release(&out);
    PyBuffer_Release(&img);
    return result;
}

PyDoc_STRVAR(use_avx2_doc,
"_use_avx2(flag) -> bool\n--\n\n"
"Whether uint8 3-channel photos are warped on the AVX2 path (on at import where the\n"
"processor has AVX2): turn it off, or on again where the processor has it, for the tests\n"
"that compare both paths. Returns the setting now in force.");

static PyObject *
use_avx2_set(PyObject *self, PyObject *arg) {
    int flag = PyObject_IsTrue(arg);
    if (flag < 0) {
        return NULL;
    }
#ifdef HAVE_AVX2_PATH
    __builtin_cpu_init();
    use_avx2 = flag && __builtin_cpu_supports("avx2");
    return PyBool_FromLong(use_avx2);
#else
    return PyBool_FromLong(0);
#endif
}

static PyMethodDef methods[] = {
    {"affine_bilinear", affine_bilinear, METH_VARARGS, affine_bilinear_doc},
    {"grey_average_down", grey_average_down, METH_VARARGS, grey_average_down_doc},
    {"_use_avx2", use_avx2_set, METH_O, use_avx2_doc},
    {NULL, NULL, 0, NULL},
};

static int
module_exec(PyObject *m) {
    /* warp_slice passes views with the channels in reverse order only to a kernel that says so */
    if (PyModule_AddIntConstant(m, "REVERSED_CHANNELS", 1) < 0) {
        return -1;
    }
#ifdef HAVE_AVX2_PATH
    __builtin_cpu_init();
    use_avx2 = __builtin_cpu_supports("avx2") ? 1 : 0;
#endif
    return 0;
}

static PyModuleDef_Slot slots[] = {
    {Py_mod_exec, module_exec},
#ifdef Py_mod_multiple_interpreters
    {Py_mod_multiple_interpreters, Py_MOD_PER_INTERPRETER_GIL_SUPPORTED},
#endif
#ifdef Py_mod_gil
    {Py_mod_gil, Py_MOD_GIL_NOT_USED},
#endif
    {0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT,
    .m_name = "grindstack._warp",
    .m_doc = "The exact bilinear affine warp of registration's pass 2 (see grindstack.register.warp_slice).",
    .m_size = 0,
    .m_methods = methods,
    .m_slots = slots,
};

PyMODINIT_FUNC
PyInit__warp(void) {
    return PyModuleDef_Init(&module);
}
