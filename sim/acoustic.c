/* The sonar's acoustic model, compiled (sim/sonar.py, SonarRaycaster with native=True): the same
 * images, bit for bit, as the numpy path of that module, which stays the reference and the
 * fallback. Built at first use by core/native.py with -O2 -std=c99: in ISO C mode gcc does not
 * contract a * b + c into a fused multiply-add (-ffp-contract=off), no fast-math, and every float
 * expression below that numpy evaluates in steps is written one operation per statement, in
 * numpy's order, so each rounds as numpy's does:
 *
 * - np.einsum("ij,ij->i") of two (k, 3) float64 arrays sums the three products as
 *   (x0 * y0 + x2 * y2) + x1 * y1 (its two-lane loop takes x2 as a partial vector);
 * - array ** scalar takes numpy's fast paths (-1: 1 / x, 0.5: sqrt, 1: x, 2: x * x), else pow();
 *   numpy calls the same libm pow, as it does for 10.0 ** array;
 * - np.bincount adds its weights in input order: every +density, then every -density;
 * - np.maximum / np.minimum return the first operand when it is NaN or wins a tie;
 * - numpy's float32 log10 is libm's log10f.
 *
 * The steps of one ping (each its own function, called in turn by sonar.py):
 *   ts_sonar_select       the rays whose first hit gives an echo (sel);
 *   ts_sonar_footprints   per selected ray its echo density and range-bin interval [first, stop)
 *                         (the tangent of each ray in W is numpy's matmul, given: BLAS rounds it);
 *   ts_sonar_accumulate   the difference array, its running sum along range, clip and float32;
 *   ts_sonar_speckle      the speckle's product and the floor before cv2.log, in one pass;
 *   ts_sonar_levels       the display mapping after cv2.log: scale, offset, clip, background,
 *                         clip, rint, and the exact pass (log10f) of the pixels near a rounding edge.
 */
#include <math.h>
#include <stdint.h>
#include <string.h>
#if defined(__SSE2__)
#include <emmintrin.h> /* x86-64's baseline: the two image passes take four or eight pixels at a time */
#endif

/* np.maximum(a, b) / np.minimum(a, b) of float64 */
static double np_max(double a, double b) { return (a >= b || isnan(a)) ? a : b; }
static double np_min(double a, double b) { return (a <= b || isnan(a)) ? a : b; }

/* x ** e as numpy computes an array to a scalar power */
static double np_power(double x, double e)
{
    if (e == -1.0) {
        return 1.0 / x;
    }
    if (e == 0.0) {
        return 1.0;
    }
    if (e == 0.5) {
        return sqrt(x);
    }
    if (e == 1.0) {
        return x;
    }
    if (e == 2.0) {
        return x * x;
    }
    return pow(x, e);
}

/* np.einsum("ij,ij->i") of one row of two (k, 3) arrays */
static double np_dot3(const double *a, const double *b)
{
    double p0 = a[0] * b[0];
    double p1 = a[1] * b[1];
    double p2 = a[2] * b[2];
    double s = p0 + p2;
    s = s + p1;
    return s;
}

/* (int64) floor(x) for finite |x| < 2^63, without a libm call (x86-64's baseline has no roundsd) */
static int64_t floor_i64(double x)
{
    int64_t t = (int64_t)x; /* truncation towards zero */
    return (double)t > x ? t - 1 : t;
}

/* floor-mod of a non-negative modulus, as numpy's % of int64 */
static int64_t np_mod(int64_t a, int64_t n)
{
    int64_t m = a % n;
    return m < 0 ? m + n : m;
}

/* The kept first hits: rays with a body (>= 0) that is kept (keep_lut, the last entry standing for
 * every body past the table), a fraction < 1 and a range >= range_min. Writes their indices,
 * ascending, to sel; returns how many. */
int64_t ts_sonar_select(int64_t n_rays, const int64_t *body, const double *frac, double range_max, double range_min,
                        const uint8_t *keep_lut, int64_t lut_last, int64_t *sel)
{
    int64_t k = 0;
    for (int64_t i = 0; i < n_rays; i++) {
        const int64_t b = body[i];
        if (b < 0) {
            continue;
        }
        const double f = frac[i];
        const double r = f * range_max;
        const int64_t idx = b < lut_last ? b : lut_last;
        if (keep_lut[idx] && f < 1.0 && r >= range_min) {
            sel[k++] = i;
        }
    }
    return k;
}

/* SonarRaycaster._footprints for the k rays sel: body (n,), frac (n,), normal and dirs (n, 3) of
 * every ray; tangent (k, 3) the elevation tangents of the selected rays in W; pos (3,) the sonar
 * in W. Tables: refl_lut and tex_lut (lut_last + 1 entries), weights and ray_beam (n,). texture:
 * the rough floor's (cells, cells) grid, or NULL when off (texture_half_m: floor_texture_m / 2).
 * Writes body_idx, density, first, stop, beam (k each); first and stop clipped to 0..n_bins. */
void ts_sonar_footprints(int64_t k, const int64_t *sel, const int64_t *body, const double *frac, const double *normal,
                         const double *dirs, const double *tangent, const double *pos, const double *refl_lut,
                         int64_t lut_last, const double *weights, const int64_t *ray_beam, const uint8_t *tex_lut,
                         const double *texture, int64_t cells, double texture_half_m, double incidence_exponent,
                         double spreading_exponent, double absorption_db_per_m, double range_max, double range_min,
                         double res, double d_elev, double max_slope, int64_t n_bins, int64_t *body_idx,
                         double *density, int64_t *first, int64_t *stop, int64_t *beam)
{
    const double absorption = -0.1 * absorption_db_per_m; /* Python's (-0.1 * a), then * r */
    const double spreading = -spreading_exponent;
    for (int64_t j = 0; j < k; j++) {
        const int64_t i = sel[j];
        const double r = frac[i] * range_max;
        const double *n = normal + 3 * i;
        const double *d = dirs + 3 * i;
        const double cos_d = fabs(np_dot3(n, d));
        const double cos_t = fabs(np_dot3(n, tangent + 3 * j));
        const int64_t b = body[i] < lut_last ? body[i] : lut_last;
        double intensity = refl_lut[b] * weights[i];
        if (texture != NULL && tex_lut[b]) {
            /* _texture_gain: bilinear on the periodic grid at the hit's x, y in W */
            double px = d[0] * r;
            px = pos[0] + px;
            double py = d[1] * r;
            py = pos[1] + py;
            const double ux = px / texture_half_m;
            const double uy = py / texture_half_m;
            int64_t ix0 = floor_i64(ux);
            int64_t iy0 = floor_i64(uy);
            const double fx = ux - (double)ix0;
            const double fy = uy - (double)iy0;
            ix0 = np_mod(ix0, cells);
            iy0 = np_mod(iy0, cells);
            const int64_t ix1 = np_mod(ix0 + 1, cells);
            const int64_t iy1 = np_mod(iy0 + 1, cells);
            const double gx = 1.0 - fx;
            const double gy = 1.0 - fy;
            double a = texture[ix0 * cells + iy0] * gx;
            a = a * gy;
            double c = texture[ix1 * cells + iy0] * fx;
            c = c * gy;
            double e = texture[ix0 * cells + iy1] * gx;
            e = e * fy;
            double g = texture[ix1 * cells + iy1] * fx;
            g = g * fy;
            double gain = a + c;
            gain = gain + e;
            gain = gain + g;
            intensity = intensity * gain;
        }
        if (incidence_exponent != 0.0) {
            intensity = intensity * np_power(cos_d, incidence_exponent);
        }
        if (spreading_exponent != 0.0) {
            intensity = intensity * np_power(np_max(r, res), spreading);
        }
        if (absorption_db_per_m != 0.0) {
            const double x = absorption * r;
            intensity = intensity * pow(10.0, x);
        }
        const double slope = np_min(cos_t / np_max(cos_d, 1e-9), max_slope);
        double half_dr = 0.5 * r;
        half_dr = half_dr * d_elev;
        half_dr = half_dr * slope;
        double lo = r - half_dr;
        lo = lo - range_min;
        lo = lo / res;
        double hi = r + half_dr;
        hi = hi - range_min;
        hi = hi / res;
        int64_t f0 = floor_i64(lo);
        int64_t s0 = floor_i64(hi) + 1;
        density[j] = intensity / (double)(s0 - f0);
        f0 = f0 < 0 ? 0 : (f0 > n_bins ? n_bins : f0);
        s0 = s0 < 0 ? 0 : (s0 > n_bins ? n_bins : s0);
        first[j] = f0;
        stop[j] = s0;
        body_idx[j] = b;
        beam[j] = ray_beam[i];
    }
}

/* SonarRaycaster._echo's accumulation: +density at (first, beam) and -density at (stop, beam) in a
 * difference array, summed along range, clipped at 0 and cast to float32 into echo (n_bins x
 * n_beams). numpy sums from the first row with an echo to the last and copies that one to the rows
 * after it; here every row is summed, which is the same: those rows add 0.0 to a value that is
 * never -0.0 (the sums start at +0.0 and every term is +-density, density >= 0).
 * The rays come beam by beam (sel ascending, ray = beam * elevation_rays + k), so the array is
 * built in blocks of ACC_BLOCK beams in the caller's work space acc ((n_bins + 1) x ACC_BLOCK
 * float64, which stays in cache); within a cell the terms are added in numpy's order: its rays'
 * +density in ray order, then their -density. Returns 0, or -1 (nothing written) when the beams
 * are not non-decreasing in 0..n_beams - 1 or a bin lies outside 0..n_bins. */
#define ACC_BLOCK 16
int64_t ts_sonar_accumulate(int64_t k, const double *density, const int64_t *first, const int64_t *stop,
                            const int64_t *beam, int64_t n_bins, int64_t n_beams, double *acc, float *echo)
{
    for (int64_t j = 0; j < k; j++) {
        if (beam[j] < (j ? beam[j - 1] : 0) || beam[j] >= n_beams || first[j] < 0 || first[j] > stop[j] ||
            stop[j] > n_bins) {
            return -1;
        }
    }
    memset(acc, 0, (size_t)((n_bins + 1) * ACC_BLOCK) * sizeof(double));
    int64_t j0 = 0;
    for (int64_t b0 = 0; b0 < n_beams; b0 += ACC_BLOCK) {
        const int64_t width = n_beams - b0 < ACC_BLOCK ? n_beams - b0 : ACC_BLOCK;
        int64_t j1 = j0;
        while (j1 < k && beam[j1] < b0 + width) {
            j1++;
        }
        if (j1 == j0) { /* no echo in these beams */
            for (int64_t i = 0; i < n_bins; i++) {
                float *dst = echo + i * n_beams + b0;
                if (width == ACC_BLOCK) {
                    memset(dst, 0, ACC_BLOCK * sizeof(float)); /* a constant size: inlined as stores */
                } else {
                    for (int64_t c = 0; c < width; c++) {
                        dst[c] = 0.0f;
                    }
                }
            }
            continue;
        }
        for (int64_t j = j0; j < j1; j++) {
            acc[first[j] * ACC_BLOCK + (beam[j] - b0)] += density[j];
        }
        for (int64_t j = j0; j < j1; j++) {
            acc[stop[j] * ACC_BLOCK + (beam[j] - b0)] += -density[j];
        }
        /* the running sum, clipped and cast row by row; each row is zeroed for the next block */
        double sum[ACC_BLOCK] = {0.0};
        int64_t i = 0;
#if defined(__SSE2__)
        if (width == ACC_BLOCK) {
            const __m128d zero = _mm_setzero_pd();
            __m128d s2[ACC_BLOCK / 2];
            for (int c = 0; c < ACC_BLOCK / 2; c++) {
                s2[c] = zero;
            }
            for (; i < n_bins; i++) {
                double *row = acc + i * ACC_BLOCK;
                float *dst = echo + i * n_beams + b0;
                for (int c = 0; c < ACC_BLOCK / 2; c += 2) {
                    s2[c] = _mm_add_pd(_mm_loadu_pd(row + 2 * c), s2[c]);
                    s2[c + 1] = _mm_add_pd(_mm_loadu_pd(row + 2 * c + 2), s2[c + 1]);
                    _mm_storeu_pd(row + 2 * c, zero);
                    _mm_storeu_pd(row + 2 * c + 2, zero);
                    /* maxpd(0, x) is 0 > x ? 0 : x, i.e. np_max(x, 0.0); cvtpd2ps rounds to nearest
                     * as the scalar cast does */
                    const __m128 lo = _mm_cvtpd_ps(_mm_max_pd(zero, s2[c]));
                    const __m128 hi = _mm_cvtpd_ps(_mm_max_pd(zero, s2[c + 1]));
                    _mm_storeu_ps(dst + 2 * c, _mm_movelh_ps(lo, hi));
                }
            }
        }
#endif
        for (; i < n_bins; i++) {
            double *row = acc + i * ACC_BLOCK;
            float *dst = echo + i * n_beams + b0;
            for (int64_t c = 0; c < width; c++) {
                sum[c] = row[c] + sum[c];
                row[c] = 0.0;
                dst[c] = (float)np_max(sum[c], 0.0);
            }
        }
        for (int c = 0; c < ACC_BLOCK; c++) {
            acc[n_bins * ACC_BLOCK + c] = 0.0; /* the stop == n_bins row */
        }
        j0 = j1;
    }
    return 0;
}

/* SonarRaycaster._echo's speckle and _levels' floor in one pass: echo *= speckle (float32 rows of
 * sp_stride elements), then grey = np.maximum(echo, 1e-30) (a NaN kept; maxps(floor, x) is
 * floor > x ? floor : x). */
void ts_sonar_speckle(int64_t n_bins, int64_t n_beams, float *echo, const float *speckle, int64_t sp_stride, float *grey)
{
    const float floor_value = 1e-30f;
    for (int64_t i = 0; i < n_bins; i++) {
        float *e = echo + i * n_beams;
        const float *sp = speckle + i * sp_stride;
        float *g = grey + i * n_beams;
        int64_t c = 0;
#if defined(__SSE2__)
        const __m128 vfloor = _mm_set1_ps(floor_value);
        for (; c + 4 <= n_beams; c += 4) {
            const __m128 x = _mm_mul_ps(_mm_loadu_ps(e + c), _mm_loadu_ps(sp + c));
            _mm_storeu_ps(e + c, x);
            _mm_storeu_ps(g + c, _mm_max_ps(vfloor, x));
        }
#endif
        for (; c < n_beams; c++) {
            const float x = e[c] * sp[c];
            e[c] = x;
            g[c] = (x >= floor_value || isnan(x)) ? x : floor_value;
        }
    }
}

/* rint of a float32 in 0..255: adding 2^23 rounds it to an integer, half to even (the spacing of
 * floats there is 1), and subtracting it again is exact; no libm call. */
#define RINT_MAGIC 8388608.0f

/* One pixel of ts_sonar_levels (the scalar form of its vector loop). */
static float level_of(float ln, float scale, float offset, const float *bg, float *diff)
{
    float g = ln * scale;
    g = g + offset;
    g = g > 0.0f ? g : 0.0f;
    g = g < 255.0f ? g : 255.0f;
    if (bg != NULL) {
        g = g + *bg;
        g = g > 0.0f ? g : 0.0f;
        g = g < 255.0f ? g : 255.0f;
    }
    float r = g + RINT_MAGIC;
    r = r - RINT_MAGIC;
    *diff = fabsf(g - r);
    return r;
}

#if defined(__SSE2__)
/* clip(g, 0, 255) as level_of takes it: maxps(g, 0) is g > 0 ? g : 0, minps(g, 255) is g < 255 ? g : 255 */
static __m128 clip255(__m128 g) { return _mm_min_ps(_mm_max_ps(g, _mm_setzero_ps()), _mm_set1_ps(255.0f)); }

/* Four pixels of ts_sonar_levels: their rounded grey levels (int32) and a mask of those near an edge. */
static __m128i levels4(const float *ln, const float *bg, __m128 scale, __m128 offset, __m128 threshold, int *edge)
{
    __m128 g = _mm_mul_ps(_mm_loadu_ps(ln), scale);
    g = clip255(_mm_add_ps(g, offset));
    if (bg != NULL) {
        g = clip255(_mm_add_ps(g, _mm_loadu_ps(bg)));
    }
    const __m128i r = _mm_cvtps_epi32(g); /* rounds half to even (the default MXCSR mode), as rintf */
    const __m128 d = _mm_andnot_ps(_mm_set1_ps(-0.0f), _mm_sub_ps(g, _mm_cvtepi32_ps(r)));
    *edge = _mm_movemask_ps(_mm_cmpgt_ps(d, threshold));
    return r;
}
#endif

/* display_grey of one pixel as numpy computes it (np.maximum(echo, 1e-30), float32 log10, which
 * is libm's log10f, times scale10, plus offset, clipped), plus its background and clipped again,
 * rounded: the exact pass of SonarRaycaster._levels. */
static uint8_t exact_level(float echo, float scale10, float offset, const float *bg)
{
    const float x = (echo >= 1e-30f || isnan(echo)) ? echo : 1e-30f;
    float g = log10f(x);
    g = g * scale10;
    g = g + offset;
    g = g > 0.0f ? g : 0.0f;
    g = g < 255.0f ? g : 255.0f;
    if (bg != NULL) {
        g = g + *bg;
        g = g > 0.0f ? g : 0.0f;
        g = g < 255.0f ? g : 255.0f;
    }
    float r = g + RINT_MAGIC;
    r = r - RINT_MAGIC;
    return (uint8_t)r;
}

/* SonarRaycaster._levels after cv2.log: grey = clip(ln * scale + offset, 0, 255), plus background
 * (float32 rows of bg_stride elements; NULL: none) and clipped again, rounded half to even into
 * out (uint8). cv2.log is within ~6e-5 grey levels of log10: a pixel whose grey level lies more
 * than threshold from its rounded value (near a rounding edge) is mapped again from its echo
 * (n_bins x n_beams float32) by exact_level, as _levels' exact pass does. Returns how many were. */
int64_t ts_sonar_levels(int64_t n_bins, int64_t n_beams, const float *ln, float scale, float offset,
                        const float *background, int64_t bg_stride, float threshold, const float *echo,
                        float scale10, uint8_t *out)
{
    int64_t m = 0;
    for (int64_t i = 0; i < n_bins; i++) {
        const float *src = ln + i * n_beams;
        const float *bg = background != NULL ? background + i * bg_stride : NULL;
        const float *e = echo + i * n_beams;
        uint8_t *dst = out + i * n_beams;
        int64_t c = 0;
#if defined(__SSE2__)
        const __m128 vs = _mm_set1_ps(scale), vo = _mm_set1_ps(offset), vt = _mm_set1_ps(threshold);
        for (; c + 16 <= n_beams; c += 16) {
            int edge[4];
            const __m128i r0 = levels4(src + c, bg != NULL ? bg + c : NULL, vs, vo, vt, &edge[0]);
            const __m128i r1 = levels4(src + c + 4, bg != NULL ? bg + c + 4 : NULL, vs, vo, vt, &edge[1]);
            const __m128i r2 = levels4(src + c + 8, bg != NULL ? bg + c + 8 : NULL, vs, vo, vt, &edge[2]);
            const __m128i r3 = levels4(src + c + 12, bg != NULL ? bg + c + 12 : NULL, vs, vo, vt, &edge[3]);
            /* 0..255 in every lane: the saturating packs are exact */
            const __m128i bytes = _mm_packus_epi16(_mm_packs_epi32(r0, r1), _mm_packs_epi32(r2, r3));
            _mm_storeu_si128((__m128i *)(dst + c), bytes);
            if (edge[0] | edge[1] | edge[2] | edge[3]) {
                for (int l = 0; l < 16; l++) {
                    if (edge[l >> 2] & (1 << (l & 3))) {
                        dst[c + l] = exact_level(e[c + l], scale10, offset, bg != NULL ? bg + c + l : NULL);
                        m++;
                    }
                }
            }
        }
#endif
        for (; c < n_beams; c++) {
            float diff;
            const float r = level_of(src[c], scale, offset, bg != NULL ? bg + c : NULL, &diff);
            dst[c] = (uint8_t)r;
            if (diff > threshold) {
                dst[c] = exact_level(e[c], scale10, offset, bg != NULL ? bg + c : NULL);
                m++;
            }
        }
    }
    return m;
}
