/* The fan render of a uint8 polar image, compiled (core/perception/fan.py, FanRenderer with
 * native=True): the image cv2.remap draws from the renderer's fixed-point maps with INTER_LINEAR
 * and a constant-0 border, bit for bit, which stays the reference and the fallback.
 *
 * OpenCV's fixed-point bilinear remap of 8-bit images: map1 holds each pixel's integer source
 * (x, y), map2 its fraction (fy * 32 + fx, in 1/32 of a sample); the four weights are
 * (32 - fy)(32 - fx), (32 - fy) fx, fy (32 - fx) and fy fx, times 32 (they sum to 32768 = 1 << 15),
 * and the pixel is (sum of sample * weight + (1 << 14)) >> 15, a sample outside the image being 0.
 * With the weights divided by 32 (0..1024, summing to 1024) the pixel is (sum + 512) >> 10, the
 * same integer. fan.py builds, once per renderer, the runs of in-fan pixels of each row and per
 * such pixel the flat index of its (x, y) sample in the polar image padded by a zero column and a
 * zero row (the caller's work space: the four samples are then read without a bound check; the
 * maps never point past the last sample, so the padding is only ever weighted 0) and its
 * fraction. Pixels outside the fan (mapped far outside the image, all four samples 0) are 0.
 */
#include <stdint.h>
#include <string.h>
#if defined(__SSE2__)
#include <emmintrin.h> /* x86-64's baseline: four pixels a step, their weights by _mm_madd_epi16 */
#endif

#define TAB_BITS 5
#define TAB_SIZE (1 << TAB_BITS)

/* The four samples of a pixel as the bytes of an int32 (s00 lowest). */
static int32_t samples_of(const uint8_t *q, int64_t stride)
{
    return (int32_t)((uint32_t)q[0] | (uint32_t)q[1] << 8 | (uint32_t)q[stride] << 16 | (uint32_t)q[stride + 1] << 24);
}

/* out (height x width uint8) of src (rows x cols uint8), through padded ((rows + 1) x (cols + 1)
 * uint8, the work space): runs (n_runs x 3 int32: row, first column, one past the last) of in-fan
 * pixels, in pixel order; per in-fan pixel, in run order, the flat index of its sample in padded
 * (int32) and its fraction fy * 32 + fx (uint16). */
void ts_fan_render(const uint8_t *src, int64_t rows, int64_t cols, int64_t height, int64_t width, int64_t n_runs,
                   const int32_t *runs, const int32_t *offset, const uint16_t *fraction, uint8_t *padded,
                   uint8_t *out)
{
    int16_t weight[TAB_SIZE * TAB_SIZE][4];
    for (int fy = 0; fy < TAB_SIZE; fy++) {
        for (int fx = 0; fx < TAB_SIZE; fx++) {
            int16_t *w = weight[fy * TAB_SIZE + fx];
            w[0] = (int16_t)((TAB_SIZE - fy) * (TAB_SIZE - fx));
            w[1] = (int16_t)((TAB_SIZE - fy) * fx);
            w[2] = (int16_t)(fy * (TAB_SIZE - fx));
            w[3] = (int16_t)(fy * fx);
        }
    }
    const int64_t stride = cols + 1;
    for (int64_t i = 0; i < rows; i++) {
        memcpy(padded + i * stride, src + i * cols, (size_t)cols);
        padded[i * stride + cols] = 0;
    }
    memset(padded + rows * stride, 0, (size_t)stride);
    memset(out, 0, (size_t)(height * width));
    int64_t p = 0;
    for (int64_t k = 0; k < n_runs; k++) {
        uint8_t *row = out + (int64_t)runs[3 * k] * width;
        int32_t x = runs[3 * k + 1];
        const int32_t x1 = runs[3 * k + 2];
#if defined(__SSE2__)
        const __m128i zero = _mm_setzero_si128();
        const __m128i half = _mm_set1_epi32(1 << 9);
        for (; x + 4 <= x1; x += 4, p += 4) {
            /* per pixel its samples s00, s01, s10, s11 as the bytes of one int32, put together in
             * registers: four 4-byte stores would not forward to a 16-byte load */
            const __m128i samples = _mm_set_epi32(samples_of(padded + offset[p + 3], stride),
                                                  samples_of(padded + offset[p + 2], stride),
                                                  samples_of(padded + offset[p + 1], stride),
                                                  samples_of(padded + offset[p], stride));
            const __m128i s01 = _mm_unpacklo_epi8(samples, zero); /* pixels 0, 1 as int16 */
            const __m128i s23 = _mm_unpackhi_epi8(samples, zero);
            const __m128i w01 = _mm_unpacklo_epi64(_mm_loadl_epi64((const __m128i *)weight[fraction[p]]),
                                                   _mm_loadl_epi64((const __m128i *)weight[fraction[p + 1]]));
            const __m128i w23 = _mm_unpacklo_epi64(_mm_loadl_epi64((const __m128i *)weight[fraction[p + 2]]),
                                                   _mm_loadl_epi64((const __m128i *)weight[fraction[p + 3]]));
            const __m128 m01 = _mm_castsi128_ps(_mm_madd_epi16(s01, w01)); /* (top, bottom) of pixels 0, 1 */
            const __m128 m23 = _mm_castsi128_ps(_mm_madd_epi16(s23, w23));
            const __m128i top = _mm_castps_si128(_mm_shuffle_ps(m01, m23, _MM_SHUFFLE(2, 0, 2, 0)));
            const __m128i bottom = _mm_castps_si128(_mm_shuffle_ps(m01, m23, _MM_SHUFFLE(3, 1, 3, 1)));
            const __m128i v = _mm_srai_epi32(_mm_add_epi32(_mm_add_epi32(top, bottom), half), 10);
            const __m128i bytes = _mm_packus_epi16(_mm_packs_epi32(v, v), zero); /* 0..255: exact */
            const int32_t four = _mm_cvtsi128_si32(bytes);
            memcpy(row + x, &four, 4);
        }
#endif
        for (; x < x1; x++, p++) {
            const uint8_t *s = padded + offset[p];
            const int16_t *w = weight[fraction[p]];
            const int32_t v = s[0] * w[0] + s[1] * w[1] + s[stride] * w[2] + s[stride + 1] * w[3];
            row[x] = (uint8_t)((v + (1 << 9)) >> 10);
        }
    }
}
