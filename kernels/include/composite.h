/*
 * composite.h -- one compositing operator per -DMODE_*, shared by every kernel variant,
 * lane-wise over a ray packet (lanes.h).
 *
 *   comp_init(&s)                     empty rays
 *   comp_step(&s, v, upd, n, dt, cp, tf, fr)
 *                                     add sample v to the lanes in mask upd (n: global
 *                                     sample index per lane); a NaN sample (skipped,
 *                                     skip.h) is counted but not composited; SHADE=1: v
 *                                     carries its gradient's terms (shade.h) and the
 *                                     frame fr its Blinn-Phong parameters
 *   comp_final(&s, cp)                lanes that nothing later can change (nearest: first
 *                                     hit found; alpha: opacity >= ert); they take no
 *                                     more samples (early ray termination)
 *   comp_result_packet(&s)            the lanes' pixels in the *partial* form that
 *                                     compositing across slabs and ranks needs:
 *
 *   mode     x                      y       z                                 w
 *   mip      max (-inf: no sample)  count   depth n*dt of the max (um; +inf)  0
 *   minip    min (+inf: no sample)  count   depth n*dt of the min (um; +inf)  0
 *   average  sum                    count   0                                 0
 *   nearest  value at hit           depth n*dt (um; +inf: no hit)   1 if hit  shade (SHADE=1; else 0)
 *   alpha    R                      G       B                                 A (premultiplied)
 *
 * MIP/minIP keep where along the ray the extremum lies: the first sample that reaches
 * it wins (strict comparison), in one ray and across slabs alike (comp_over_packet keeps
 * the front's on a tie), so accumulation, slabs and ranks give the full render's depth.
 * It is one more select per sample on a value already in registers.
 *
 * Accumulation (a slab composited onto the image of the volume before it), lane-wise:
 *   partial_load / partial_store      a packet's partial pixels from / to memory
 *   comp_init_from_packet(&s, q)      continue front-to-back from partial pixels (the
 *                                     new slab lies behind): the same operations, in
 *                                     the same order, as one ray through the volume
 *   comp_is_final_packet(q, cp)       lanes nothing behind can change: skip the slab
 *   comp_over_packet(front, back)     front composited over back (looking from below)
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

static inline void comp_init(comp_t* s)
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
#if defined(MODE_MIP) || defined(MODE_MINIP)
    s->a2 = (floatL)(INFINITY);
#else
    s->a2 = (floatL)(0.0f);
#endif
    s->a3 = (floatL)(0.0f);
    s->count = (intL)(0);
}

/* Lane mask (comparison form) of finished lanes. */
static inline intL comp_final(const comp_t* s, float4 cp)
{
#if defined(MODE_NEAREST)
    return s->a2 > 0.5f;
#elif defined(MODE_ALPHA)
    return s->a3 >= cp.w;
#else
    return s->a0 != s->a0;   /* never: no NaN reaches the state */
#endif
}

/* Transfer-function words one comp_step reads, per packet (the instrumented build's
 * count, COUNT_ACCESS=1): two float4 table rows per lane, alpha only. */
#if defined(MODE_ALPHA)
#define COMP_TF_WORDS (8 * LANES)
#else
#define COMP_TF_WORDS 0
#endif

/* Rows of the tf buffer: the transfer function; with CHANNELS > 1 every channel's
 * (channel c's at rows c * TF_SIZE ..) and then one row per channel of its mode
 * parameters cp (channels.h). */
#if CHANNELS > 1
#define TF_ROWS (CHANNELS * TF_SIZE + CHANNELS)
#else
#define TF_ROWS TF_SIZE
#endif

/* The transfer function as comp_step reads it.  Vitis maps __constant to plain global
 * memory, so there a stage first copies the table into on-chip memory (a private array,
 * block RAM); elsewhere __constant is the device's constant cache. */
#if defined(XILINX_FPGA) && defined(MODE_ALPHA)
#define TF_PTR const float4*
#define TF_STAGE(tf) float4 tf_onchip_[TF_ROWS]; \
    for (int i_ = 0; i_ < TF_ROWS; i_++) tf_onchip_[i_] = (tf)[i_]; \
    TF_PTR tfp = tf_onchip_;
#else
#define TF_PTR __constant const float4* restrict
#define TF_STAGE(tf) TF_PTR tfp = (tf);
#endif

#if defined(MODE_ALPHA)
/* Alpha's classification: v (NaN: lo) through the table tf over u = (v - lo) * scale,
 * linearly interpolated between rows; straight colour, step-corrected opacity. */
static inline void tf_classify(floatL v, float4 cp, TF_PTR tf, floatL* r, floatL* g,
                               floatL* b, floatL* a)
{
    v = LSEL(v, (floatL)(cp.x), v != v);
    floatL u = LCLAMP((v - cp.x) * cp.y, 0.0f, 1.0f) * (float)(TF_SIZE - 1);
    intL i = LMIN(cvt_intL(u), (intL)(TF_SIZE - 2));     /* (intL): see locate() */
    floatL f = u - cvt_floatL(i);
#if LANES_GATHER && GATHER_TF
    /* GATHER=1 (lanes.h): each component of the two rows in one gather, then the same
     * arithmetic lane-wise */
    {
        __constant const float* t = (__constant const float*)tf;
        intL i4 = i * 4;
        floatL ta, tb;
        ta = GATHER_F32(t, i4);     tb = GATHER_F32(t + 4, i4);     *r = ta + f * (tb - ta);
        ta = GATHER_F32(t + 1, i4); tb = GATHER_F32(t + 5, i4);     *g = ta + f * (tb - ta);
        ta = GATHER_F32(t + 2, i4); tb = GATHER_F32(t + 6, i4);     *b = ta + f * (tb - ta);
        ta = GATHER_F32(t + 3, i4); tb = GATHER_F32(t + 7, i4);     *a = ta + f * (tb - ta);
    }
#else
    UNROLL
    for (int l = 0; l < LANES; l++) {
        float4 ta = tf[LI(i, l)], tb = tf[LI(i, l) + 1];
        float4 c = ta + LF(f, l) * (tb - ta);
        LF(*r, l) = c.x; LF(*g, l) = c.y; LF(*b, l) = c.z; LF(*a, l) = c.w;
    }
#endif
}
#endif

static inline void comp_step(comp_t* s, comp_sample_t smp, intL upd, intL n, float dt,
                             float4 cp, TF_PTR tf, const frame_t* fr)
{
    floatL v = COMP_VALUE(smp);
    (void)fr;
    s->count += LSEL((intL)(0), (intL)(1), upd);      /* LSEL etc.: lanes.h */
    upd = upd && (v == v);          /* a NaN sample was skipped (skip.h): count only */
#if defined(MODE_MIP) || defined(MODE_MINIP)
#if defined(MODE_MIP)
    intL win = upd && (v > s->a0);
#else
    intL win = upd && (v < s->a0);
#endif
    s->a0 = LSEL(s->a0, v, win);
    s->a2 = LSEL(s->a2, cvt_floatL(n) * dt, win);
#elif defined(MODE_AVERAGE)
    s->a0 = LSEL(s->a0, s->a0 + v, upd);
#elif defined(MODE_NEAREST)
    intL hit = upd && (v >= cp.z);
    s->a0 = LSEL(s->a0, v, hit);
    s->a1 = LSEL(s->a1, cvt_floatL(n) * dt, hit);
    s->a2 = LSEL(s->a2, (floatL)(1.0f), hit);
#if SHADE
    s->a3 = LSEL(s->a3, shade_lit(smp.ndl, fr->phong) + shade_spec(smp.ndl, fr->phong), hit);
#endif
#else /* MODE_ALPHA */
    floatL r, g, b, a;
    tf_classify(v, cp, tf, &r, &g, &b, &a);
#if SHADE
    if (fr->light.w > 0.0f)                      /* gradient-modulated opacity */
        a *= clamp(smp.gm * fr->light.w, 0.0f, 1.0f);
    floatL lit = shade_lit(smp.ndl, fr->phong), spec = shade_spec(smp.ndl, fr->phong);
    r = r * lit + spec;
    g = g * lit + spec;
    b = b * lit + spec;
#endif
    floatL w = (1.0f - s->a3) * a;
    s->a0 = LSEL(s->a0, s->a0 + w * r, upd);
    s->a1 = LSEL(s->a1, s->a1 + w * g, upd);
    s->a2 = LSEL(s->a2, s->a2 + w * b, upd);
    s->a3 = LSEL(s->a3, s->a3 + w, upd);
#endif
}

/*
 * A packet's partial pixels in memory are LANES consecutive float4 (x, y, z, w); the
 * state keeps them per component.  Full packets of 8 or 16 move as whole float4 and a
 * transpose (AoS <-> SoA), others lane by lane.  (Not vload8/vstore8: the PoCL 3.0
 * wheel leaves those as library calls, builtins.h.)
 */
typedef struct {
    floatL x, y, z, w;
} partialL;

static inline partialL partial_load(__global const float4* restrict p, int nvalid)
{
    partialL q;
#if LANES == 8
    if (nvalid == 8) {      /* eight float4 loads (16-byte aligned at any pixel), transposed */
        float4 v0 = p[0], v1 = p[1], v2 = p[2], v3 = p[3], v4 = p[4], v5 = p[5], v6 = p[6], v7 = p[7];
        float8 a = (float8)(v0, v1), b = (float8)(v2, v3), c = (float8)(v4, v5), d = (float8)(v6, v7);
        q.x = (float8)(a.s04, b.s04, c.s04, d.s04);
        q.y = (float8)(a.s15, b.s15, c.s15, d.s15);
        q.z = (float8)(a.s26, b.s26, c.s26, d.s26);
        q.w = (float8)(a.s37, b.s37, c.s37, d.s37);
        return q;
    }
#elif LANES == 16
    if (nvalid == 16) {     /* sixteen float4, transposed four pixels at a time */
        float16 a = (float16)(p[0], p[1], p[2], p[3]), b = (float16)(p[4], p[5], p[6], p[7]);
        float16 c = (float16)(p[8], p[9], p[10], p[11]), d = (float16)(p[12], p[13], p[14], p[15]);
        q.x = (float16)(a.s048c, b.s048c, c.s048c, d.s048c);
        q.y = (float16)(a.s159d, b.s159d, c.s159d, d.s159d);
        q.z = (float16)(a.s26ae, b.s26ae, c.s26ae, d.s26ae);
        q.w = (float16)(a.s37bf, b.s37bf, c.s37bf, d.s37bf);
        return q;
    }
#endif
    q.x = q.y = q.z = q.w = (floatL)(0.0f);
    UNROLL
    for (int l = 0; l < LANES; l++) {        /* full width: unrolled; lanes past nvalid idle */
        if (l < nvalid) {
            float4 v = p[l];
            LF(q.x, l) = v.x; LF(q.y, l) = v.y; LF(q.z, l) = v.z; LF(q.w, l) = v.w;
        }
    }
    return q;
}

static inline void partial_store(__global float4* restrict p, partialL q, int nvalid)
{
#if LANES == 8
    if (nvalid == 8) {
        p[0] = (float4)(q.x.s0, q.y.s0, q.z.s0, q.w.s0); p[1] = (float4)(q.x.s1, q.y.s1, q.z.s1, q.w.s1);
        p[2] = (float4)(q.x.s2, q.y.s2, q.z.s2, q.w.s2); p[3] = (float4)(q.x.s3, q.y.s3, q.z.s3, q.w.s3);
        p[4] = (float4)(q.x.s4, q.y.s4, q.z.s4, q.w.s4); p[5] = (float4)(q.x.s5, q.y.s5, q.z.s5, q.w.s5);
        p[6] = (float4)(q.x.s6, q.y.s6, q.z.s6, q.w.s6); p[7] = (float4)(q.x.s7, q.y.s7, q.z.s7, q.w.s7);
        return;
    }
#elif LANES == 16
    if (nvalid == 16) {
#define PS_(l, c) p[l] = (float4)(q.x.s##c, q.y.s##c, q.z.s##c, q.w.s##c);
        PS_(0, 0) PS_(1, 1) PS_(2, 2) PS_(3, 3) PS_(4, 4) PS_(5, 5) PS_(6, 6) PS_(7, 7)
        PS_(8, 8) PS_(9, 9) PS_(10, a) PS_(11, b) PS_(12, c) PS_(13, d) PS_(14, e) PS_(15, f)
#undef PS_
        return;
    }
#endif
    UNROLL
    for (int l = 0; l < LANES; l++)          /* full width: unrolled; lanes past nvalid idle */
        if (l < nvalid)
            p[l] = (float4)(LF(q.x, l), LF(q.y, l), LF(q.z, l), LF(q.w, l));
}

/*
 * PARTIAL_PLANAR=1: the accumulator's own image (host/accumulate.py), four planes --
 * every pixel's x, then every pixel's y, z, w (plane k at p + k * npix) -- updated in
 * place: an update reads what it continues from and writes a packet's plane only where
 * one of its pixels changed.  What the modes read and write:
 *
 *   mode            read at set-up (acc = 1)     written where it changed
 *   mip, minip      x, y (extremum, count)       x and z where the extremum moved (z
 *                                                read then, merged by lane); y
 *   average         x, y                         x, y
 *   nearest, alpha  x, y, z, w                   x, y, z, w
 *
 * Composited over (acc = 2, looking from below) an update reads every plane it merges
 * with.  A 1024^2 MIP update thus reads 8 MiB of the image instead of 16, writes the
 * count plane and only the pixels whose maximum moved, instead of a 16 MiB image (and
 * never touches w).  (Leaving the count out, for the host to rebuild from the geometry,
 * saved nothing measurable and is not exact with MARCH=float.)
 */
#if PARTIAL_PLANAR
#if defined(LSCEM_EMULATION) && LANES > 1
/* a packet's LANES floats in a plane start at any float (the width need not be a
 * multiple of LANES): one unaligned vector access (x86) */
typedef floatL __attribute__((aligned(4))) floatL_u;
#define PLANE_LOAD_FULL(p) (*(__global const floatL_u*)(p))
#define PLANE_STORE_FULL(p, v) (*(__global floatL_u*)(p) = (v))
#endif

static inline floatL plane_load(__global const float* restrict p, int nvalid)
{
#ifdef PLANE_LOAD_FULL
    if (nvalid == LANES)
        return PLANE_LOAD_FULL(p);
#endif
    floatL v = (floatL)(0.0f);
    UNROLL
    for (int l = 0; l < LANES; l++)
        if (l < nvalid)
            LF(v, l) = p[l];
    return v;
}

static inline void plane_store(__global float* restrict p, floatL v, int nvalid)
{
#ifdef PLANE_STORE_FULL
    if (nvalid == LANES) {
        PLANE_STORE_FULL(p, v);
        return;
    }
#endif
    UNROLL
    for (int l = 0; l < LANES; l++)
        if (l < nvalid)
            p[l] = LF(v, l);
}

/* The image so far as an update reads it (the table above); `all`: every plane (the
 * image a slab in front is composited over).  MIP's depth, unread, holds +inf: the
 * state's depth is written only where the extremum moves, and then it is the new one. */
static inline partialL partial_load_planar(__global const float* restrict p, int npix,
                                           int nvalid, int all)
{
    partialL q;
    q.x = plane_load(p, nvalid);
#if defined(MODE_MIP) || defined(MODE_MINIP)
    q.y = plane_load(p + npix, nvalid);
    q.z = all ? plane_load(p + 2 * npix, nvalid) : (floatL)(INFINITY);
    q.w = (floatL)(0.0f);
#elif defined(MODE_AVERAGE)
    q.y = plane_load(p + npix, nvalid);
    q.z = q.w = (floatL)(0.0f);
#else
    (void)all;
    q.y = plane_load(p + npix, nvalid);
    q.z = plane_load(p + 2 * npix, nvalid);
    q.w = plane_load(p + 3 * npix, nvalid);
#endif
    return q;
}

static inline void planes_store_all(__global float* restrict p, int npix, partialL r,
                                    int nvalid)
{
    plane_store(p, r.x, nvalid);
    plane_store(p + npix, r.y, nvalid);
    plane_store(p + 2 * npix, r.z, nvalid);
    plane_store(p + 3 * npix, r.w, nvalid);
}

/* r into the planes: every plane when `fresh` (acc = 0), else only where r differs from
 * q, the image as read (unchanged lanes of r equal q in what was read). */
static inline void partial_store_planar(__global float* restrict p, int npix, partialL r,
                                        partialL q, int nvalid, int fresh)
{
    if (fresh) {
        planes_store_all(p, npix, r, nvalid);
        return;
    }
#if defined(MODE_MIP) || defined(MODE_MINIP)
    intL moved = (r.x != q.x) || (r.z != q.z);
    if (ANY(moved)) {
        floatL z = plane_load(p + 2 * npix, nvalid);
        plane_store(p, r.x, nvalid);
        plane_store(p + 2 * npix, LSEL(z, r.z, moved), nvalid);
    }
    if (ANY(r.y != q.y))
        plane_store(p + npix, r.y, nvalid);
#elif defined(MODE_AVERAGE)
    if (ANY((r.x != q.x) || (r.y != q.y))) {
        plane_store(p, r.x, nvalid);
        plane_store(p + npix, r.y, nvalid);
    }
#else
    if (ANY((r.x != q.x) || (r.y != q.y) || (r.z != q.z) || (r.w != q.w)))
        planes_store_all(p, npix, r, nvalid);
#endif
}

/* Words of the image an update reads per pixel at set-up (COUNT_ACCESS=1). */
#if defined(MODE_MIP) || defined(MODE_MINIP) || defined(MODE_AVERAGE)
#define PARTIAL_READ_WORDS 2
#else
#define PARTIAL_READ_WORDS 4
#endif
#else
#define PARTIAL_READ_WORDS 4
#endif /* PARTIAL_PLANAR */

/* Every lane continues from its partial pixel (comp_init_from, lane-wise). */
static inline void comp_init_from_packet(comp_t* s, partialL q)
{
    s->a0 = q.x;
    s->a1 = q.y;
    s->a2 = q.z;
    s->a3 = q.w;
#if defined(MODE_MIP) || defined(MODE_MINIP) || defined(MODE_AVERAGE)
    s->count = cvt_intL(q.y);
    s->a1 = (floatL)(0.0f);
#endif
}

/* Lanes whose partial pixel nothing behind can change (comp_is_final, lane-wise). */
static inline intL comp_is_final_packet(partialL q, float4 cp)
{
#if defined(MODE_NEAREST)
    return q.z > 0.0f;
#elif defined(MODE_ALPHA)
    return q.w >= cp.w;
#else
    return q.x != q.x;   /* never */
#endif
}

/* The lanes' results in partial form (comp_result, lane-wise). */
static inline partialL comp_result_packet(const comp_t* s)
{
    partialL q;
    q.x = s->a0;
#if defined(MODE_MIP) || defined(MODE_MINIP)
    q.y = cvt_floatL(s->count);
    q.z = s->a2;
    q.w = (floatL)(0.0f);
#elif defined(MODE_AVERAGE)
    q.y = cvt_floatL(s->count);
    q.z = (floatL)(0.0f);
    q.w = (floatL)(0.0f);
#else
    q.y = s->a1;
    q.z = s->a2;
    q.w = s->a3;
#endif
    return q;
}

/* front over back, lane-wise (comp_over). */
static inline partialL comp_over_packet(partialL f, partialL b)
{
    partialL q;
#if defined(MODE_MIP) || defined(MODE_MINIP)
#if defined(MODE_MIP)
    intL back = b.x > f.x;       /* a tie keeps the front's, as one ray does */
#else
    intL back = b.x < f.x;
#endif
    q.x = select(f.x, b.x, back);
    q.y = f.y + b.y;
    q.z = select(f.z, b.z, back);
    q.w = (floatL)(0.0f);
#elif defined(MODE_AVERAGE)
    q.x = f.x + b.x;
    q.y = f.y + b.y;
    q.z = q.w = (floatL)(0.0f);
#elif defined(MODE_NEAREST)
    intL hit = f.z > 0.0f;
    q.x = select(b.x, f.x, hit);
    q.y = select(b.y, f.y, hit);
    q.z = select(b.z, f.z, hit);
    q.w = select(b.w, f.w, hit);
#else
    floatL t = 1.0f - f.w;
    q.x = f.x + t * b.x;
    q.y = f.y + t * b.y;
    q.z = f.z + t * b.z;
    q.w = f.w + t * b.w;
#endif
    return q;
}

#endif /* LSCEM_COMPOSITE_H */
