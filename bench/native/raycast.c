/*
 * raycast.c -- native C baseline of lscem's ray caster (benchmarks only).
 *
 * The same ray geometry and arithmetic as kernels/include/{ray,sample,composite}.h, in
 * float32 without contraction (build with -ffp-contract=off):
 *
 *   sample 0 of pixel (px, py)   P = (p00 + px*du) + py*dv        (float32, kernel order)
 *   admissible n per axis        the n_range_axis rule of ray.h (whole volume, closed)
 *   march                        pos = P + n0*dstep, then pos += dstep per sample
 *   fetch                        clamp, cell (i, j, k) = min((int)x, n-2), eight corners of
 *                                the *linear* layout, trilinear with a*(1-t) + b*t
 *   mip                          acc = v > acc ? v : acc   (plain comparisons, no fmaxf)
 *   alpha                        1-D RGBA table lookup of composite.h, front to back,
 *                                stop when A >= ert
 *
 * Output: the partial form of composite.h, width*height float4 (mip: max, count; alpha:
 * premultiplied RGBA).
 *
 * Two schedules, both OpenMP over image rows (dynamic, one row at a time):
 *   scalar      one ray after the other, the kernel's per-ray loop
 *   vector      LANES adjacent rays of a row in lockstep.  With AVX2 (compiled with
 *               -march=native on a CPU that has it): 8 rays per group, corners fetched by
 *               AVX2 gathers (uint8/uint16: one 32-bit gather yields the x and x+1
 *               corners, so four gathers per sample), masked updates, the group ends when
 *               every lane has finished (count reached or opaque).  With AVX-512F (the
 *               same -march=native on a CPU that has it): 16 rays per group, the same
 *               gathers on 512-bit vectors, lanes masked with mask registers; the AVX2
 *               path stays compiled beside it (lscem_native_isa names the one used).
 *               Without AVX2: the same lockstep over arrays of LANES, left to the
 *               compiler's vectoriser.
 *
 * The volume buffer must have at least 4 readable bytes after its last voxel (the
 * 32-bit gathers read past the x+1 corner); the Python side pads it.
 */
#include <math.h>
#include <stdint.h>
#include <string.h>
#include <omp.h>
#if defined(__AVX2__) && defined(__FMA__)
#include <immintrin.h>
#define LSCEM_AVX2 1
#if defined(__AVX512F__)
#define LSCEM_AVX512 1
#endif
#endif

#define NBIG 1.0e9f
enum { VT_U8 = 0, VT_U16 = 1, VT_F32 = 2 };
enum { M_MIP = 0, M_ALPHA = 1 };

typedef struct {
    float p00[3], du[3], dv[3], ds[3];
} geom_t;

const char* lscem_native_isa(void)
{
#if defined(LSCEM_AVX512)
    return "avx512-gather-16";
#elif defined(LSCEM_AVX2)
    return "avx2-gather-8";
#else
    return "generic-8";
#endif
}

static inline float clampf(float x, float lo, float hi)
{
    x = x < lo ? lo : x;
    return x > hi ? hi : x;
}

static inline void n_range_axis(float p, float d, float lo, float hi, float* nmin, float* nmax)
{
    float a, b, mn, mx;
    if (d > 0.0f) {
        a = (lo - p) / d; b = (hi - p) / d;
        mn = ceilf(a); mx = floorf(b);
    } else if (d < 0.0f) {
        a = (lo - p) / d; b = (hi - p) / d;
        mx = floorf(a); mn = ceilf(b);
    } else {
        int inside = (p >= lo) && (p <= hi);
        mn = inside ? -NBIG : NBIG;
        mx = inside ? NBIG : -NBIG;
    }
    *nmin = clampf(mn, -NBIG, NBIG);
    *nmax = clampf(mx, -NBIG, NBIG);
}

/* Ray set-up of ray.h: origin of sample n0 and the sample count. */
static inline int ray_setup(const geom_t* g, int px, int py, const int* n, float pos[3])
{
    float p[3], lo[3], hi[3];
    for (int a = 0; a < 3; a++) {
        float t = g->p00[a] + (float)px * g->du[a];
        p[a] = t + (float)py * g->dv[a];
    }
    float nmin = -INFINITY, nmax = INFINITY;
    for (int a = 0; a < 3; a++) {
        n_range_axis(p[a], g->ds[a], 0.0f, (float)(n[a] - 1), &lo[a], &hi[a]);
    }
    nmin = lo[0] > lo[1] ? lo[0] : lo[1];
    nmin = nmin > lo[2] ? nmin : lo[2];
    nmax = hi[0] < hi[1] ? hi[0] : hi[1];
    nmax = nmax < hi[2] ? nmax : hi[2];
    int n0 = (int)nmin;
    int count = nmax >= nmin ? (int)nmax - n0 + 1 : 0;
    for (int a = 0; a < 3; a++)
        pos[a] = p[a] + (float)n0 * g->ds[a];
    return count;
}

static inline float lerp1(float a, float b, float t) { return a * (1.0f - t) + b * t; }

static inline void tf_lookup(const float* tf, int tfn, float v, float lo, float scale, float c[4])
{
    float u = clampf((v - lo) * scale, 0.0f, 1.0f) * (float)(tfn - 1);
    int i = (int)u;
    i = i < tfn - 2 ? i : tfn - 2;
    float f = u - (float)i;
    const float* a = tf + 4 * i;
    const float* b = a + 4;
    for (int k = 0; k < 4; k++)
        c[k] = a[k] + f * (b[k] - a[k]);
}

/* ------------------------------------------------------------------- scalar */
#define DEFINE_SCALAR(NAME, T)                                                              \
static void NAME(const T* vol, const int* n, const geom_t* g, int w, int h, int mode,       \
                 const float* cp, const float* tf, int tfn, float* out, int nth)          \
{                                                                                          \
    const long sy = n[0], sz = (long)n[0] * n[1];                                          \
    const float hx = (float)(n[0] - 1), hy = (float)(n[1] - 1), hz = (float)(n[2] - 1);    \
    _Pragma("omp parallel for schedule(dynamic, 1) num_threads(nth)")                      \
    for (int py = 0; py < h; py++) {                                                       \
        for (int px = 0; px < w; px++) {                                                   \
            float pos[3];                                                                  \
            int cnt = ray_setup(g, px, py, n, pos);                                        \
            float acc[4] = {mode == M_MIP ? -INFINITY : 0.0f, 0.0f, 0.0f, 0.0f};            \
            int c = 0;                                                                     \
            for (int s = 0; s < cnt; s++) {                                                \
                float x = clampf(pos[0], 0.0f, hx), y = clampf(pos[1], 0.0f, hy);          \
                float z = clampf(pos[2], 0.0f, hz);                                        \
                int i = (int)x, j = (int)y, k = (int)z;                                    \
                i = i < n[0] - 2 ? i : n[0] - 2;                                           \
                j = j < n[1] - 2 ? j : n[1] - 2;                                           \
                k = k < n[2] - 2 ? k : n[2] - 2;                                           \
                float fx = x - (float)i, fy = y - (float)j, fz = z - (float)k;             \
                const T* b = vol + (long)k * sz + (long)j * sy + i;                        \
                float c00 = lerp1((float)b[0], (float)b[1], fx);                           \
                float c01 = lerp1((float)b[sy], (float)b[sy + 1], fx);                     \
                float c10 = lerp1((float)b[sz], (float)b[sz + 1], fx);                     \
                float c11 = lerp1((float)b[sz + sy], (float)b[sz + sy + 1], fx);           \
                float v = lerp1(lerp1(c00, c01, fy), lerp1(c10, c11, fy), fz);             \
                c++;                                                                       \
                if (mode == M_MIP) {                                                       \
                    acc[0] = v > acc[0] ? v : acc[0];                                      \
                } else {                                                                   \
                    float col[4];                                                          \
                    tf_lookup(tf, tfn, v, cp[0], cp[1], col);                              \
                    float wgt = (1.0f - acc[3]) * col[3];                                  \
                    acc[0] += wgt * col[0]; acc[1] += wgt * col[1];                        \
                    acc[2] += wgt * col[2]; acc[3] += wgt;                                 \
                    if (acc[3] >= cp[3]) break;                                            \
                }                                                                          \
                pos[0] += g->ds[0]; pos[1] += g->ds[1]; pos[2] += g->ds[2];                \
            }                                                                              \
            float* o = out + 4 * ((long)py * w + px);                                      \
            if (mode == M_MIP) { o[0] = acc[0]; o[1] = (float)c; o[2] = 0.0f; o[3] = 0.0f; } \
            else { o[0] = acc[0]; o[1] = acc[1]; o[2] = acc[2]; o[3] = acc[3]; }           \
        }                                                                                  \
    }                                                                                      \
}

DEFINE_SCALAR(scalar_u8, uint8_t)
DEFINE_SCALAR(scalar_u16, uint16_t)
DEFINE_SCALAR(scalar_f32, float)

/* ------------------------------------------------------------------- vector */
#if defined(LSCEM_AVX2)

static inline __m256 v_clamp(__m256 x, __m256 lo, __m256 hi)
{
    /* x < lo ? lo : x, then x > hi ? hi : x, as blends of ordered compares */
    x = _mm256_blendv_ps(x, lo, _mm256_cmp_ps(x, lo, _CMP_LT_OQ));
    return _mm256_blendv_ps(x, hi, _mm256_cmp_ps(x, hi, _CMP_GT_OQ));
}

static inline __m256 v_lerp(__m256 a, __m256 b, __m256 t, __m256 one)
{
    return _mm256_add_ps(_mm256_mul_ps(a, _mm256_sub_ps(one, t)), _mm256_mul_ps(b, t));
}

/* Corners (x, x+1) at element index idx: lo and hi as floats. */
#define PAIR_U8(vol, idx, lo, hi) do {                                                      \
        __m256i q_ = _mm256_i32gather_epi32((const int*)(vol), (idx), 1);                   \
        lo = _mm256_cvtepi32_ps(_mm256_and_si256(q_, m8));                                  \
        hi = _mm256_cvtepi32_ps(_mm256_and_si256(_mm256_srli_epi32(q_, 8), m8));            \
    } while (0)
#define PAIR_U16(vol, idx, lo, hi) do {                                                     \
        __m256i q_ = _mm256_i32gather_epi32((const int*)(vol), (idx), 2);                   \
        lo = _mm256_cvtepi32_ps(_mm256_and_si256(q_, m16));                                 \
        hi = _mm256_cvtepi32_ps(_mm256_srli_epi32(q_, 16));                                 \
    } while (0)
#define PAIR_F32(vol, idx, lo, hi) do {                                                     \
        lo = _mm256_i32gather_ps((const float*)(vol), (idx), 4);                            \
        hi = _mm256_i32gather_ps((const float*)(vol) + 1, (idx), 4);                        \
    } while (0)

#define DEFINE_VECTOR(NAME, T, PAIR)                                                        \
static void NAME(const T* vol, const int* n, const geom_t* g, int w, int h, int mode,       \
                 const float* cp, const float* tf, int tfn, float* out, int nth)          \
{                                                                                          \
    const int sy = n[0], sz = n[0] * n[1];                                                 \
    const __m256 one = _mm256_set1_ps(1.0f), zero = _mm256_setzero_ps();                   \
    const __m256 hx = _mm256_set1_ps((float)(n[0] - 1)), hy = _mm256_set1_ps((float)(n[1] - 1)); \
    const __m256 hz = _mm256_set1_ps((float)(n[2] - 1));                                   \
    const __m256i ix = _mm256_set1_epi32(n[0] - 2), iy = _mm256_set1_epi32(n[1] - 2);      \
    const __m256i iz = _mm256_set1_epi32(n[2] - 2);                                        \
    const __m256i vsy = _mm256_set1_epi32(sy), vsz = _mm256_set1_epi32(sz);                \
    const __m256i m8 = _mm256_set1_epi32(0xff), m16 = _mm256_set1_epi32(0xffff);           \
    const __m256 dx = _mm256_set1_ps(g->ds[0]), dy = _mm256_set1_ps(g->ds[1]);             \
    const __m256 dz = _mm256_set1_ps(g->ds[2]);                                            \
    const __m256 tlo = _mm256_set1_ps(cp[0]), tsc = _mm256_set1_ps(cp[1]);                 \
    const __m256 ert = _mm256_set1_ps(cp[3]), tfm = _mm256_set1_ps((float)(tfn - 1));      \
    const __m256i tfi = _mm256_set1_epi32(tfn - 2);                                        \
    const __m256i lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);                        \
    (void)m8; (void)m16;                                                                   \
    _Pragma("omp parallel for schedule(dynamic, 1) num_threads(nth)")                      \
    for (int py = 0; py < h; py++) {                                                       \
        for (int px0 = 0; px0 < w; px0 += 8) {                                             \
            float sx[8], sy_[8], sz_[8];                                                   \
            int cnt[8], maxc = 0;                                                          \
            for (int l = 0; l < 8; l++) {                                                  \
                float pos[3];                                                              \
                int px = px0 + l < w ? px0 + l : w - 1;                                    \
                cnt[l] = px0 + l < w ? ray_setup(g, px, py, n, pos) : 0;                   \
                if (px0 + l >= w) ray_setup(g, px, py, n, pos);                            \
                sx[l] = pos[0]; sy_[l] = pos[1]; sz_[l] = pos[2];                          \
                maxc = cnt[l] > maxc ? cnt[l] : maxc;                                      \
            }                                                                              \
            __m256 x0 = _mm256_loadu_ps(sx), y0 = _mm256_loadu_ps(sy_), z0 = _mm256_loadu_ps(sz_); \
            __m256i vc = _mm256_loadu_si256((const __m256i*)cnt);                          \
            __m256 a0 = mode == M_MIP ? _mm256_set1_ps(-INFINITY) : zero;                  \
            __m256 a1 = zero, a2 = zero, a3 = zero;                                        \
            __m256 live = _mm256_castsi256_ps(_mm256_cmpgt_epi32(vc, _mm256_setzero_si256())); \
            for (int s = 0; s < maxc; s++) {                                               \
                __m256 act = _mm256_and_ps(live, _mm256_castsi256_ps(                      \
                    _mm256_cmpgt_epi32(vc, _mm256_set1_epi32(s))));                        \
                if (_mm256_movemask_ps(act) == 0) break;                                   \
                __m256 x = v_clamp(x0, zero, hx), y = v_clamp(y0, zero, hy);               \
                __m256 z = v_clamp(z0, zero, hz);                                          \
                __m256i i = _mm256_min_epi32(_mm256_cvttps_epi32(x), ix);                  \
                __m256i j = _mm256_min_epi32(_mm256_cvttps_epi32(y), iy);                  \
                __m256i k = _mm256_min_epi32(_mm256_cvttps_epi32(z), iz);                  \
                __m256 fx = _mm256_sub_ps(x, _mm256_cvtepi32_ps(i));                       \
                __m256 fy = _mm256_sub_ps(y, _mm256_cvtepi32_ps(j));                       \
                __m256 fz = _mm256_sub_ps(z, _mm256_cvtepi32_ps(k));                       \
                __m256i b = _mm256_add_epi32(_mm256_add_epi32(_mm256_mullo_epi32(k, vsz),  \
                                             _mm256_mullo_epi32(j, vsy)), i);              \
                __m256 c0, c1, c2, c3, c4, c5, c6, c7;                                     \
                PAIR(vol, b, c0, c1);                                                      \
                PAIR(vol, _mm256_add_epi32(b, vsy), c2, c3);                               \
                PAIR(vol, _mm256_add_epi32(b, vsz), c4, c5);                               \
                PAIR(vol, _mm256_add_epi32(_mm256_add_epi32(b, vsz), vsy), c6, c7);        \
                __m256 c00 = v_lerp(c0, c1, fx, one), c01 = v_lerp(c2, c3, fx, one);       \
                __m256 c10 = v_lerp(c4, c5, fx, one), c11 = v_lerp(c6, c7, fx, one);       \
                __m256 v = v_lerp(v_lerp(c00, c01, fy, one), v_lerp(c10, c11, fy, one), fz, one); \
                if (mode == M_MIP) {                                                       \
                    __m256 up = _mm256_and_ps(act, _mm256_cmp_ps(v, a0, _CMP_GT_OQ));      \
                    a0 = _mm256_blendv_ps(a0, v, up);                                      \
                } else {                                                                   \
                    __m256 u = _mm256_mul_ps(v_clamp(_mm256_mul_ps(_mm256_sub_ps(v, tlo), tsc), \
                                                     zero, one), tfm);                     \
                    __m256i ti = _mm256_min_epi32(_mm256_cvttps_epi32(u), tfi);            \
                    __m256 f = _mm256_sub_ps(u, _mm256_cvtepi32_ps(ti));                   \
                    __m256i t4 = _mm256_slli_epi32(ti, 2);                                 \
                    __m256 col[4];                                                         \
                    for (int q = 0; q < 4; q++) {                                          \
                        __m256 lo_ = _mm256_i32gather_ps(tf + q, t4, 4);                   \
                        __m256 hi_ = _mm256_i32gather_ps(tf + 4 + q, t4, 4);               \
                        col[q] = _mm256_add_ps(lo_, _mm256_mul_ps(f, _mm256_sub_ps(hi_, lo_))); \
                    }                                                                      \
                    __m256 wgt = _mm256_and_ps(act, _mm256_mul_ps(_mm256_sub_ps(one, a3), col[3])); \
                    a0 = _mm256_add_ps(a0, _mm256_mul_ps(wgt, col[0]));                    \
                    a1 = _mm256_add_ps(a1, _mm256_mul_ps(wgt, col[1]));                    \
                    a2 = _mm256_add_ps(a2, _mm256_mul_ps(wgt, col[2]));                    \
                    a3 = _mm256_add_ps(a3, wgt);                                           \
                    live = _mm256_andnot_ps(_mm256_and_ps(act, _mm256_cmp_ps(a3, ert, _CMP_GE_OQ)), live); \
                }                                                                          \
                x0 = _mm256_add_ps(x0, dx); y0 = _mm256_add_ps(y0, dy);                    \
                z0 = _mm256_add_ps(z0, dz);                                                \
            }                                                                              \
            float r0[8], r1[8], r2[8], r3[8];                                              \
            _mm256_storeu_ps(r0, a0); _mm256_storeu_ps(r1, a1);                            \
            _mm256_storeu_ps(r2, a2); _mm256_storeu_ps(r3, a3);                            \
            (void)lane;                                                                    \
            for (int l = 0; l < 8 && px0 + l < w; l++) {                                   \
                float* o = out + 4 * ((long)py * w + px0 + l);                             \
                if (mode == M_MIP) { o[0] = r0[l]; o[1] = (float)cnt[l]; o[2] = 0.0f; o[3] = 0.0f; } \
                else { o[0] = r0[l]; o[1] = r1[l]; o[2] = r2[l]; o[3] = r3[l]; }           \
            }                                                                              \
        }                                                                                  \
    }                                                                                      \
}

DEFINE_VECTOR(vector_u8, uint8_t, PAIR_U8)
DEFINE_VECTOR(vector_u16, uint16_t, PAIR_U16)
DEFINE_VECTOR(vector_f32, float, PAIR_F32)

#if defined(LSCEM_AVX512)
/* ------------------------------------------------------------- vector, AVX-512 */
static inline __m512 w_clamp(__m512 x, __m512 lo, __m512 hi)
{
    x = _mm512_mask_blend_ps(_mm512_cmp_ps_mask(x, lo, _CMP_LT_OQ), x, lo);
    return _mm512_mask_blend_ps(_mm512_cmp_ps_mask(x, hi, _CMP_GT_OQ), x, hi);
}

static inline __m512 w_lerp(__m512 a, __m512 b, __m512 t, __m512 one)
{
    return _mm512_add_ps(_mm512_mul_ps(a, _mm512_sub_ps(one, t)), _mm512_mul_ps(b, t));
}

#define WPAIR_U8(vol, idx, lo, hi) do {                                                     \
        __m512i q_ = _mm512_i32gather_epi32((idx), (const int*)(vol), 1);                   \
        lo = _mm512_cvtepi32_ps(_mm512_and_si512(q_, m8));                                  \
        hi = _mm512_cvtepi32_ps(_mm512_and_si512(_mm512_srli_epi32(q_, 8), m8));            \
    } while (0)
#define WPAIR_U16(vol, idx, lo, hi) do {                                                    \
        __m512i q_ = _mm512_i32gather_epi32((idx), (const int*)(vol), 2);                   \
        lo = _mm512_cvtepi32_ps(_mm512_and_si512(q_, m16));                                 \
        hi = _mm512_cvtepi32_ps(_mm512_srli_epi32(q_, 16));                                 \
    } while (0)
#define WPAIR_F32(vol, idx, lo, hi) do {                                                    \
        lo = _mm512_i32gather_ps((idx), (const float*)(vol), 4);                            \
        hi = _mm512_i32gather_ps((idx), (const float*)(vol) + 1, 4);                        \
    } while (0)

#define DEFINE_VECTOR512(NAME, T, PAIR)                                                     \
static void NAME(const T* vol, const int* n, const geom_t* g, int w, int h, int mode,       \
                 const float* cp, const float* tf, int tfn, float* out, int nth)          \
{                                                                                          \
    const int sy = n[0], sz = n[0] * n[1];                                                 \
    const __m512 one = _mm512_set1_ps(1.0f), zero = _mm512_setzero_ps();                   \
    const __m512 hx = _mm512_set1_ps((float)(n[0] - 1)), hy = _mm512_set1_ps((float)(n[1] - 1)); \
    const __m512 hz = _mm512_set1_ps((float)(n[2] - 1));                                   \
    const __m512i ix = _mm512_set1_epi32(n[0] - 2), iy = _mm512_set1_epi32(n[1] - 2);      \
    const __m512i iz = _mm512_set1_epi32(n[2] - 2);                                        \
    const __m512i vsy = _mm512_set1_epi32(sy), vsz = _mm512_set1_epi32(sz);                \
    const __m512i m8 = _mm512_set1_epi32(0xff), m16 = _mm512_set1_epi32(0xffff);           \
    const __m512 dx = _mm512_set1_ps(g->ds[0]), dy = _mm512_set1_ps(g->ds[1]);             \
    const __m512 dz = _mm512_set1_ps(g->ds[2]);                                            \
    const __m512 tlo = _mm512_set1_ps(cp[0]), tsc = _mm512_set1_ps(cp[1]);                 \
    const __m512 ert = _mm512_set1_ps(cp[3]), tfm = _mm512_set1_ps((float)(tfn - 1));      \
    const __m512i tfi = _mm512_set1_epi32(tfn - 2);                                        \
    (void)m8; (void)m16;                                                                   \
    _Pragma("omp parallel for schedule(dynamic, 1) num_threads(nth)")                      \
    for (int py = 0; py < h; py++) {                                                       \
        for (int px0 = 0; px0 < w; px0 += 16) {                                            \
            float sx[16], sy_[16], sz_[16];                                                \
            int cnt[16], maxc = 0;                                                         \
            for (int l = 0; l < 16; l++) {                                                 \
                float pos[3];                                                              \
                int px = px0 + l < w ? px0 + l : w - 1;                                    \
                int c = ray_setup(g, px, py, n, pos);                                      \
                cnt[l] = px0 + l < w ? c : 0;                                              \
                sx[l] = pos[0]; sy_[l] = pos[1]; sz_[l] = pos[2];                          \
                maxc = cnt[l] > maxc ? cnt[l] : maxc;                                      \
            }                                                                              \
            __m512 x0 = _mm512_loadu_ps(sx), y0 = _mm512_loadu_ps(sy_), z0 = _mm512_loadu_ps(sz_); \
            __m512i vc = _mm512_loadu_si512((const void*)cnt);                             \
            __m512 a0 = mode == M_MIP ? _mm512_set1_ps(-INFINITY) : zero;                  \
            __m512 a1 = zero, a2 = zero, a3 = zero;                                        \
            __mmask16 live = _mm512_cmpgt_epi32_mask(vc, _mm512_setzero_si512());          \
            for (int s = 0; s < maxc; s++) {                                               \
                __mmask16 act = live & _mm512_cmpgt_epi32_mask(vc, _mm512_set1_epi32(s));  \
                if (act == 0) break;                                                       \
                __m512 x = w_clamp(x0, zero, hx), y = w_clamp(y0, zero, hy);               \
                __m512 z = w_clamp(z0, zero, hz);                                          \
                __m512i i = _mm512_min_epi32(_mm512_cvttps_epi32(x), ix);                  \
                __m512i j = _mm512_min_epi32(_mm512_cvttps_epi32(y), iy);                  \
                __m512i k = _mm512_min_epi32(_mm512_cvttps_epi32(z), iz);                  \
                __m512 fx = _mm512_sub_ps(x, _mm512_cvtepi32_ps(i));                       \
                __m512 fy = _mm512_sub_ps(y, _mm512_cvtepi32_ps(j));                       \
                __m512 fz = _mm512_sub_ps(z, _mm512_cvtepi32_ps(k));                       \
                __m512i b = _mm512_add_epi32(_mm512_add_epi32(_mm512_mullo_epi32(k, vsz),  \
                                             _mm512_mullo_epi32(j, vsy)), i);              \
                __m512 c0, c1, c2, c3, c4, c5, c6, c7;                                     \
                PAIR(vol, b, c0, c1);                                                      \
                PAIR(vol, _mm512_add_epi32(b, vsy), c2, c3);                               \
                PAIR(vol, _mm512_add_epi32(b, vsz), c4, c5);                               \
                PAIR(vol, _mm512_add_epi32(_mm512_add_epi32(b, vsz), vsy), c6, c7);        \
                __m512 c00 = w_lerp(c0, c1, fx, one), c01 = w_lerp(c2, c3, fx, one);       \
                __m512 c10 = w_lerp(c4, c5, fx, one), c11 = w_lerp(c6, c7, fx, one);       \
                __m512 v = w_lerp(w_lerp(c00, c01, fy, one), w_lerp(c10, c11, fy, one), fz, one); \
                if (mode == M_MIP) {                                                       \
                    __mmask16 up = act & _mm512_cmp_ps_mask(v, a0, _CMP_GT_OQ);            \
                    a0 = _mm512_mask_blend_ps(up, a0, v);                                  \
                } else {                                                                   \
                    __m512 u = _mm512_mul_ps(w_clamp(_mm512_mul_ps(_mm512_sub_ps(v, tlo), tsc), \
                                                     zero, one), tfm);                     \
                    __m512i ti = _mm512_min_epi32(_mm512_cvttps_epi32(u), tfi);            \
                    __m512 f = _mm512_sub_ps(u, _mm512_cvtepi32_ps(ti));                   \
                    __m512i t4 = _mm512_slli_epi32(ti, 2);                                 \
                    __m512 col[4];                                                         \
                    for (int q = 0; q < 4; q++) {                                          \
                        __m512 lo_ = _mm512_i32gather_ps(t4, tf + q, 4);                   \
                        __m512 hi_ = _mm512_i32gather_ps(t4, tf + 4 + q, 4);               \
                        col[q] = _mm512_add_ps(lo_, _mm512_mul_ps(f, _mm512_sub_ps(hi_, lo_))); \
                    }                                                                      \
                    __m512 wgt = _mm512_maskz_mov_ps(act, _mm512_mul_ps(_mm512_sub_ps(one, a3), col[3])); \
                    a0 = _mm512_add_ps(a0, _mm512_mul_ps(wgt, col[0]));                    \
                    a1 = _mm512_add_ps(a1, _mm512_mul_ps(wgt, col[1]));                    \
                    a2 = _mm512_add_ps(a2, _mm512_mul_ps(wgt, col[2]));                    \
                    a3 = _mm512_add_ps(a3, wgt);                                           \
                    live &= (__mmask16)~(act & _mm512_cmp_ps_mask(a3, ert, _CMP_GE_OQ));   \
                }                                                                          \
                x0 = _mm512_add_ps(x0, dx); y0 = _mm512_add_ps(y0, dy);                    \
                z0 = _mm512_add_ps(z0, dz);                                                \
            }                                                                              \
            float r0[16], r1[16], r2[16], r3[16];                                          \
            _mm512_storeu_ps(r0, a0); _mm512_storeu_ps(r1, a1);                            \
            _mm512_storeu_ps(r2, a2); _mm512_storeu_ps(r3, a3);                            \
            for (int l = 0; l < 16 && px0 + l < w; l++) {                                  \
                float* o = out + 4 * ((long)py * w + px0 + l);                             \
                if (mode == M_MIP) { o[0] = r0[l]; o[1] = (float)cnt[l]; o[2] = 0.0f; o[3] = 0.0f; } \
                else { o[0] = r0[l]; o[1] = r1[l]; o[2] = r2[l]; o[3] = r3[l]; }           \
            }                                                                              \
        }                                                                                  \
    }                                                                                      \
}

DEFINE_VECTOR512(vector512_u8, uint8_t, WPAIR_U8)
DEFINE_VECTOR512(vector512_u16, uint16_t, WPAIR_U16)
DEFINE_VECTOR512(vector512_f32, float, WPAIR_F32)
#endif

#else /* generic lockstep over LANES rays, for the compiler's vectoriser */

#define LANES 8
#define DEFINE_VECTOR(NAME, T)                                                              \
static void NAME(const T* vol, const int* n, const geom_t* g, int w, int h, int mode,       \
                 const float* cp, const float* tf, int tfn, float* out, int nth)          \
{                                                                                          \
    const long sy = n[0], sz = (long)n[0] * n[1];                                          \
    const float hx = (float)(n[0] - 1), hy = (float)(n[1] - 1), hz = (float)(n[2] - 1);    \
    _Pragma("omp parallel for schedule(dynamic, 1) num_threads(nth)")                      \
    for (int py = 0; py < h; py++) {                                                       \
        for (int px0 = 0; px0 < w; px0 += LANES) {                                         \
            float X[LANES], Y[LANES], Z[LANES], A0[LANES], A1[LANES], A2[LANES], A3[LANES];\
            int cnt[LANES], live[LANES], maxc = 0;                                         \
            for (int l = 0; l < LANES; l++) {                                              \
                float pos[3];                                                              \
                int px = px0 + l < w ? px0 + l : w - 1;                                    \
                int c = ray_setup(g, px, py, n, pos);                                      \
                cnt[l] = px0 + l < w ? c : 0; live[l] = 1;                                 \
                X[l] = pos[0]; Y[l] = pos[1]; Z[l] = pos[2];                               \
                A0[l] = mode == M_MIP ? -INFINITY : 0.0f; A1[l] = A2[l] = A3[l] = 0.0f;    \
                maxc = cnt[l] > maxc ? cnt[l] : maxc;                                      \
            }                                                                              \
            for (int s = 0; s < maxc; s++) {                                               \
                int any = 0;                                                               \
                _Pragma("omp simd reduction(|:any)")                                       \
                for (int l = 0; l < LANES; l++) {                                          \
                    int act = live[l] && s < cnt[l];                                       \
                    any |= act;                                                            \
                    float x = clampf(X[l], 0.0f, hx), y = clampf(Y[l], 0.0f, hy);          \
                    float z = clampf(Z[l], 0.0f, hz);                                      \
                    int i = (int)x, j = (int)y, k = (int)z;                                \
                    i = i < n[0] - 2 ? i : n[0] - 2;                                       \
                    j = j < n[1] - 2 ? j : n[1] - 2;                                       \
                    k = k < n[2] - 2 ? k : n[2] - 2;                                       \
                    float fx = x - (float)i, fy = y - (float)j, fz = z - (float)k;         \
                    const T* b = vol + (long)k * sz + (long)j * sy + i;                    \
                    float c00 = lerp1((float)b[0], (float)b[1], fx);                       \
                    float c01 = lerp1((float)b[sy], (float)b[sy + 1], fx);                 \
                    float c10 = lerp1((float)b[sz], (float)b[sz + 1], fx);                 \
                    float c11 = lerp1((float)b[sz + sy], (float)b[sz + sy + 1], fx);       \
                    float v = lerp1(lerp1(c00, c01, fy), lerp1(c10, c11, fy), fz);         \
                    if (mode == M_MIP) {                                                   \
                        A0[l] = act && v > A0[l] ? v : A0[l];                              \
                    } else if (act) {                                                      \
                        float col[4];                                                      \
                        tf_lookup(tf, tfn, v, cp[0], cp[1], col);                          \
                        float wgt = (1.0f - A3[l]) * col[3];                               \
                        A0[l] += wgt * col[0]; A1[l] += wgt * col[1];                      \
                        A2[l] += wgt * col[2]; A3[l] += wgt;                               \
                        live[l] = A3[l] < cp[3];                                           \
                    }                                                                      \
                    X[l] += g->ds[0]; Y[l] += g->ds[1]; Z[l] += g->ds[2];                  \
                }                                                                          \
                if (!any) break;                                                           \
            }                                                                              \
            for (int l = 0; l < LANES && px0 + l < w; l++) {                               \
                float* o = out + 4 * ((long)py * w + px0 + l);                             \
                if (mode == M_MIP) { o[0] = A0[l]; o[1] = (float)cnt[l]; o[2] = 0.0f; o[3] = 0.0f; } \
                else { o[0] = A0[l]; o[1] = A1[l]; o[2] = A2[l]; o[3] = A3[l]; }           \
            }                                                                              \
        }                                                                                  \
    }                                                                                      \
}

DEFINE_VECTOR(vector_u8, uint8_t)
DEFINE_VECTOR(vector_u16, uint16_t)
DEFINE_VECTOR(vector_f32, float)
#endif

/*
 * Render one frame; returns the wall time of the parallel region in ms (negative on a
 * bad argument).  n = (nx, ny, nz); geom = p00, du, dv, dstep (3 floats each, x y z);
 * cp = (lo, scale, unused, ert) as in composite.h; tf = tfn float4 rows (alpha only).
 * vectorised: 0 scalar, 1 the widest vector path compiled (lscem_native_isa), 2 the
 * 8-lane path (AVX2 or generic) even where AVX-512 is there.
 */
double lscem_native_render(const void* vol, int vtype, const int* n, const float* geom,
                           int w, int h, int mode, const float* cp, const float* tf, int tfn,
                           float* out, int nthreads, int vectorised)
{
    geom_t g;
    memcpy(&g, geom, sizeof g);
    if (n[0] < 2 || n[1] < 2 || n[2] < 2 || w < 1 || h < 1 || (mode != M_MIP && mode != M_ALPHA))
        return -1.0;
    if (mode == M_ALPHA && tfn < 2)
        return -1.0;
    int nth = nthreads > 0 ? nthreads : omp_get_max_threads();
    double t0 = omp_get_wtime();
#if defined(LSCEM_AVX512)
    if (vectorised == 1) {            /* the best the CPU has: 16 lanes */
        if (vtype == VT_U8) vector512_u8((const uint8_t*)vol, n, &g, w, h, mode, cp, tf, tfn, out, nth);
        else if (vtype == VT_U16) vector512_u16((const uint16_t*)vol, n, &g, w, h, mode, cp, tf, tfn, out, nth);
        else if (vtype == VT_F32) vector512_f32((const float*)vol, n, &g, w, h, mode, cp, tf, tfn, out, nth);
        else return -1.0;
        return (omp_get_wtime() - t0) * 1e3;
    }
#endif
    if (vectorised) {                 /* 1 without AVX-512, 2: the 8-lane path */
        if (vtype == VT_U8) vector_u8((const uint8_t*)vol, n, &g, w, h, mode, cp, tf, tfn, out, nth);
        else if (vtype == VT_U16) vector_u16((const uint16_t*)vol, n, &g, w, h, mode, cp, tf, tfn, out, nth);
        else if (vtype == VT_F32) vector_f32((const float*)vol, n, &g, w, h, mode, cp, tf, tfn, out, nth);
        else return -1.0;
    } else {
        if (vtype == VT_U8) scalar_u8((const uint8_t*)vol, n, &g, w, h, mode, cp, tf, tfn, out, nth);
        else if (vtype == VT_U16) scalar_u16((const uint16_t*)vol, n, &g, w, h, mode, cp, tf, tfn, out, nth);
        else if (vtype == VT_F32) scalar_f32((const float*)vol, n, &g, w, h, mode, cp, tf, tfn, out, nth);
        else return -1.0;
    }
    return (omp_get_wtime() - t0) * 1e3;
}
