/*
 * composite.h -- one compositing operator per -DMODE_*, shared by every kernel variant.
 *
 *   comp_init(&s)                 empty ray
 *   comp_step(&s, v, n, ...)      add sample v (global sample index n); returns nonzero
 *                                 when nothing later on the ray can change the result
 *                                 (nearest: first hit; alpha: opacity >= ert)
 *   comp_result(&s, dt)           the pixel as float4, in the *partial* form that
 *                                 compositing across slabs and ranks needs:
 *
 *   mode     x              y               z          w
 *   mip      max (-inf: no sample) count    0          0
 *   minip    min (+inf: no sample) count    0          0
 *   average  sum            count           0          0
 *   nearest  value at hit   depth n*dt (um; +inf: no hit)  1 if hit  0
 *   alpha    R              G               B          A      (premultiplied)
 *
 * Alpha: 1-D RGBA transfer function of TF_SIZE entries over u = (v - lo) * scale in
 * [0, 1], linearly interpolated; its alpha is already corrected on the host for the
 * step length, a' = 1 - (1 - a)^(dt / unit).  Front-to-back: C += (1 - A) a' c,
 * A += (1 - A) a'.
 *
 * Accumulation (a slab composited onto the image of the volume before it):
 *   comp_init_from(&s, prev)      continue front-to-back from a partial pixel (the new
 *                                 slab lies behind): the same operations, in the same
 *                                 order, as one ray through the whole volume
 *   comp_is_final(prev, cp)       nothing behind prev can change it: skip the slab
 *   comp_over(front, back)        the slab in front of the image (looking from below)
 *
 * cp = (lo, scale, threshold, ert) of the mode: lo and scale map values to the transfer
 * function, threshold is the nearest-point threshold, ert the early-termination opacity.
 */
#ifndef LSCEM_COMPOSITE_H
#define LSCEM_COMPOSITE_H

typedef struct {
    float4 acc;
    int count;
} comp_t;

inline void comp_init(comp_t* s)
{
#if defined(MODE_MIP)
    s->acc = (float4)(-INFINITY, 0.0f, 0.0f, 0.0f);
#elif defined(MODE_MINIP)
    s->acc = (float4)(INFINITY, 0.0f, 0.0f, 0.0f);
#elif defined(MODE_NEAREST)
    s->acc = (float4)(0.0f, INFINITY, 0.0f, 0.0f);
#else
    s->acc = (float4)(0.0f);
#endif
    s->count = 0;
}

/* Continue a ray from a partial pixel prev (accumulation: the new slab lies behind). */
inline void comp_init_from(comp_t* s, float4 prev)
{
    s->acc = prev;
#if defined(MODE_MIP) || defined(MODE_MINIP) || defined(MODE_AVERAGE)
    s->count = (int)prev.y;
    s->acc.y = 0.0f;
#else
    s->count = 0;
#endif
}

/* Nothing behind a partial pixel p can change it (first hit found, or opaque). */
inline int comp_is_final(float4 p, float4 cp)
{
#if defined(MODE_NEAREST)
    return p.z > 0.0f;
#elif defined(MODE_ALPHA)
    return p.w >= cp.w;
#else
    return 0;
#endif
}

/* Partial pixel of `front` composited in front of `back` (accumulation from below). */
inline float4 comp_over(float4 front, float4 back)
{
#if defined(MODE_MIP)
    return (float4)(back.x > front.x ? back.x : front.x, front.y + back.y, 0.0f, 0.0f);
#elif defined(MODE_MINIP)
    return (float4)(back.x < front.x ? back.x : front.x, front.y + back.y, 0.0f, 0.0f);
#elif defined(MODE_AVERAGE)
    return (float4)(front.x + back.x, front.y + back.y, 0.0f, 0.0f);
#elif defined(MODE_NEAREST)
    return front.z > 0.0f ? front : back;
#else
    return front + (1.0f - front.w) * back;
#endif
}

inline float4 tf_lookup(__constant const float4* restrict tf, float v, float4 cp)
{
    float u = clamp((v - cp.x) * cp.y, 0.0f, 1.0f) * (float)(TF_SIZE - 1);
    int i = min((int)u, TF_SIZE - 2);
    float f = u - (float)i;
    float4 a = tf[i], b = tf[i + 1];
    return a + f * (b - a);
}

inline int comp_step(comp_t* s, float v, int n, float dt, float4 cp,
                     __constant const float4* restrict tf)
{
    s->count++;
#if defined(MODE_MIP)
    s->acc.x = v > s->acc.x ? v : s->acc.x;
    return 0;
#elif defined(MODE_MINIP)
    s->acc.x = v < s->acc.x ? v : s->acc.x;
    return 0;
#elif defined(MODE_AVERAGE)
    s->acc.x += v;
    return 0;
#elif defined(MODE_NEAREST)
    if (v >= cp.z) {
        s->acc = (float4)(v, (float)n * dt, 1.0f, 0.0f);
        return 1;
    }
    return 0;
#else /* MODE_ALPHA */
    float4 c = tf_lookup(tf, v, cp);
    float w = (1.0f - s->acc.w) * c.w;
    s->acc.xyz += w * c.xyz;
    s->acc.w += w;
    return s->acc.w >= cp.w;
#endif
}

inline float4 comp_result(const comp_t* s)
{
#if defined(MODE_MIP) || defined(MODE_MINIP) || defined(MODE_AVERAGE)
    return (float4)(s->acc.x, (float)s->count, 0.0f, 0.0f);
#else
    return s->acc;
#endif
}

#endif /* LSCEM_COMPOSITE_H */
