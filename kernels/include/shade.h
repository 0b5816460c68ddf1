/*
 * shade.h -- gradient shading (SHADE=1), shared by every kernel variant.
 *
 * Data flow: the fetch that takes a sample at q (march.h's march_fetch) also takes six
 * neighbours, q +- one voxel along x, y and z, each a trilinear sample of its own (the
 * same fetch_sample as the value, positions clamped to the buffer's box, so a face
 * differences against itself).  Central differences scaled by the voxel spacing give
 * the gradient in µm units,
 *     g = ((f(x+1) - f(x-1)) / 2 sx, (f(y+1) - f(y-1)) / 2 sy, (f(z+1) - f(z-1)) / 2 sz),
 * and what compositing needs of it travels with the value (sampleL, the samples
 * channel of the pipeline): |g| and ndl = |g . L| / |g|, L the unit vector towards the
 * eye (a head light: light and viewer in one place, so Blinn-Phong's half vector is L
 * itself).  Two-sided: |N . L|.  Where g = 0, ndl = 0 (ambient only).
 *
 * Memory: seven samples per sample.  The cubic layout reads each neighbour's cell with
 * one wide read, as the centre's: seven wide reads per sample (the neighbours at +-1
 * lie in the six face-adjacent cells of the centre's cell, so a brick-local cache would
 * serve most of them on an FPGA; not done here).  The slice-pair layout makes 7 x 2 reads
 * of two entries, the linear layout 7 x 8 narrow reads.  The instrumented build counts
 * them (COUNT_ACCESS=1).
 *
 * Compositing (composite.h): alpha's colour c becomes c (ka + kd ndl) + ks ndl^n and, if
 * the frame's gradient-opacity scale gs > 0, its opacity a becomes a min(1, gs |g|); the
 * shaded nearest point keeps the shade factor ka + kd ndl + ks ndl^n of its hit (the
 * partial pixel's w; the image is value x shade).  (ka, kd, ks, n) is the frame's phong.
 *
 * Loop-carried dependencies: none added (the neighbours are independent reads).
 * -D parameters read: SHADE, MARCH_*, FIX_BITS.
 */
#ifndef LSCEM_SHADE_H
#define LSCEM_SHADE_H

/* Unit vectors per lane (the light). */
typedef struct {
    floatL x, y, z;
} light3L;

#if SHADE
typedef struct {
    floatL v;      /* the sample (NaN: skipped) */
    floatL ndl;    /* |N . L| */
    floatL gm;     /* |gradient|, value units per µm */
} sampleL;
#define SAMPLE_VALUE(s) ((s).v)

/* The sample at q, with its gradient's terms (the value v already fetched). */
static inline sampleL shaded_sample(VOLUME_ARG, mpos3L q, const frame_t* f, light3L L,
                                    floatL v)
{
#if defined(MARCH_FIXED)
    const int one = 1 << FIX_BITS;
#else
    const float one = 1.0f;
#endif
    mpos3L a = q, b = q;
    a.x += one;
    b.x -= one;
    floatL gx = (fetch_sample(vol, a, f) - fetch_sample(vol, b, f)) * (0.5f / f->spacing.x);
    a = q;
    b = q;
    a.y += one;
    b.y -= one;
    floatL gy = (fetch_sample(vol, a, f) - fetch_sample(vol, b, f)) * (0.5f / f->spacing.y);
    a = q;
    b = q;
    a.z += one;
    b.z -= one;
    floatL gz = (fetch_sample(vol, a, f) - fetch_sample(vol, b, f)) * (0.5f / f->spacing.z);
    sampleL s;
    s.v = v;
    s.gm = sqrt((gx * gx + gy * gy) + gz * gz);
    s.ndl = fmin(fabs((gx * L.x + gy * L.y) + gz * L.z) / fmax(s.gm, 1e-30f), 1.0f);
    return s;
}

/* Blinn-Phong with a head light: ka + kd ndl, and the specular ks ndl^n. */
static inline floatL shade_lit(floatL ndl, float4 ph)
{
    return ph.x + ph.y * ndl;
}

static inline floatL shade_spec(floatL ndl, float4 ph)
{
    return ph.z * pow(ndl, (floatL)(ph.w));
}
#elif CHANNELS > 1
/* Every channel's sample at one position (channels.h); comp_step takes one of them. */
typedef struct {
    floatL v[CHANNELS];
} sampleL;
#else
typedef floatL sampleL;
#define SAMPLE_VALUE(s) (s)
#endif

/* What comp_step (composite.h) takes: the sample, or one channel's value of it. */
#if CHANNELS > 1
typedef floatL comp_sample_t;
#define COMP_VALUE(s) (s)
#else
typedef sampleL comp_sample_t;
#define COMP_VALUE(s) SAMPLE_VALUE(s)
#endif

#endif /* LSCEM_SHADE_H */
