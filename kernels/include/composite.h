/*
 * composite.h -- one compositing operator per -DMODE_*, shared by every kernel variant,
 * lane-wise over a ray packet (lanes.h).
 *
 *   comp_init(&s)                     empty rays
 *   comp_init_from(&s, l, prev)       lane l continues from a partial pixel (accumulation:
 *                                     the new slab lies behind what is composited)
 *   comp_step(&s, v, upd, n, dt, cp, tf)
 *                                     add sample v to the lanes in mask upd (n: global
 *                                     sample index per lane); a NaN sample (skipped,
 *                                     skip.h) is counted but not composited
 *   comp_final(&s, cp)                lanes that nothing later can change (nearest: first
 *                                     hit found; alpha: opacity >= ert); they take no
 *                                     more samples (early ray termination)
 *   comp_result(&s, l)                lane l's pixel as float4, in the *partial* form that
 *                                     compositing across slabs and ranks needs:
 *
 *   mode     x              y               z          w
 *   mip      max (-inf: no sample) count    0          0
 *   minip    min (+inf: no sample) count    0          0
 *   average  sum            count           0          0
 *   nearest  value at hit   depth n*dt (um; +inf: no hit)  1 if hit  0
 *   alpha    R              G               B          A      (premultiplied)
 *
 *   comp_is_final(p, cp)              a partial pixel that nothing behind can change
 *   comp_over(front, back)            partial pixel of front composited over back
 *                                     (accumulation looking from below)
 *
 * Alpha: 1-D RGBA transfer function of TF_SIZE entries over u = (v - lo) * scale in
 * [0, 1], linearly interpolated; its alpha is already corrected on the host for the
 * step length, a' = 1 - (1 - a)^(dt / unit).  Front-to-back: C += (1 - A) a' c,
 * A += (1 - A) a'.
 *
 * cp = (lo, scale, threshold, ert) of the mode: lo and scale map values to the transfer
 * function, threshold is the nearest-point threshold, ert the early-termination opacity.
 */
#ifndef LSCEM_COMPOSITE_H
#define LSCEM_COMPOSITE_H

typedef struct {
    floatL a0, a1, a2, a3;   /* the partial pixel's x, y, z, w */
    intL count;              /* samples taken (mip, minip, average) */
} comp_t;

inline void comp_init(comp_t* s)
{
#if defined(MODE_MIP)
    s->a0 = (floatL)(-INFINITY);
#elif defined(MODE_MINIP)
    s->a0 = (floatL)(INFINITY);
#else
    s->a0 = (floatL)(0.0f);
#endif
#if defined(MODE_NEAREST)
    s->a1 = (floatL)(INFINITY);
#else
    s->a1 = (floatL)(0.0f);
#endif
    s->a2 = (floatL)(0.0f);
    s->a3 = (floatL)(0.0f);
    s->count = (intL)(0);
}

inline void comp_init_from(comp_t* s, int l, float4 prev)
{
    LF(s->a0, l) = prev.x;
    LF(s->a1, l) = prev.y;
    LF(s->a2, l) = prev.z;
    LF(s->a3, l) = prev.w;
#if defined(MODE_MIP) || defined(MODE_MINIP) || defined(MODE_AVERAGE)
    LI(s->count, l) = (int)prev.y;
    LF(s->a1, l) = 0.0f;
#endif
}

/* Lane mask (comparison form) of finished lanes. */
inline intL comp_final(const comp_t* s, float4 cp)
{
#if defined(MODE_NEAREST)
    return s->a2 > 0.5f;
#elif defined(MODE_ALPHA)
    return s->a3 >= cp.w;
#else
    return s->a0 != s->a0;   /* never: no NaN reaches the state */
#endif
}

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

inline void comp_step(comp_t* s, floatL v, intL upd, intL n, float dt, float4 cp,
                      __constant const float4* restrict tf)
{
    s->count += select((intL)(0), (intL)(1), upd);
    upd = upd && (v == v);          /* a NaN sample was skipped (skip.h): count only */
#if defined(MODE_MIP)
    s->a0 = select(s->a0, v, upd && (v > s->a0));
#elif defined(MODE_MINIP)
    s->a0 = select(s->a0, v, upd && (v < s->a0));
#elif defined(MODE_AVERAGE)
    s->a0 = select(s->a0, s->a0 + v, upd);
#elif defined(MODE_NEAREST)
    intL hit = upd && (v >= cp.z);
    s->a0 = select(s->a0, v, hit);
    s->a1 = select(s->a1, cvt_floatL(n) * dt, hit);
    s->a2 = select(s->a2, (floatL)(1.0f), hit);
#else /* MODE_ALPHA */
    v = select(v, (floatL)(cp.x), v != v);
    floatL u = clamp((v - cp.x) * cp.y, 0.0f, 1.0f) * (float)(TF_SIZE - 1);
    intL i = min(cvt_intL(u), TF_SIZE - 2);
    floatL f = u - cvt_floatL(i);
    floatL r, g, b, a;
    for (int l = 0; l < LANES; l++) {
        float4 ta = tf[LI(i, l)], tb = tf[LI(i, l) + 1];
        float4 c = ta + LF(f, l) * (tb - ta);
        LF(r, l) = c.x; LF(g, l) = c.y; LF(b, l) = c.z; LF(a, l) = c.w;
    }
    floatL w = (1.0f - s->a3) * a;
    s->a0 = select(s->a0, s->a0 + w * r, upd);
    s->a1 = select(s->a1, s->a1 + w * g, upd);
    s->a2 = select(s->a2, s->a2 + w * b, upd);
    s->a3 = select(s->a3, s->a3 + w, upd);
#endif
}

inline float4 comp_result(const comp_t* s, int l)
{
#if defined(MODE_MIP) || defined(MODE_MINIP) || defined(MODE_AVERAGE)
    return (float4)(LF(s->a0, l), (float)LI(s->count, l), 0.0f, 0.0f);
#else
    return (float4)(LF(s->a0, l), LF(s->a1, l), LF(s->a2, l), LF(s->a3, l));
#endif
}

#endif /* LSCEM_COMPOSITE_H */
