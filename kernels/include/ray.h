/*
 * ray.h -- parallel-projection ray set-up, shared by every kernel variant.
 *
 * Geometry (computed in float64 by host/view.py, handed over as float32 in the
 * frame struct, frame.h):
 *   all positions are in *index space* of the whole volume: x, y, z are voxel indices
 *   along the array's last, middle and first axis, voxel centres at integers.
 *   Pixel (px, py) has its ray's sample 0 at    P = p00 + px * du + py * dv
 *   and sample n at                             P + n * dstep.
 *   Sample 0 lies on the plane through voxel (0, 0, 0) perpendicular to the view
 *   direction, so the sample grid is global: a part of the volume (an MPI rank's slab,
 *   the accumulative kernel's newest slab) samples exactly where a render of the whole
 *   volume does.  dstep has max-norm `step` (voxels), so the march loop only adds.
 *
 * Which samples a render covers: x in [0, nx-1], y in [0, ny-1], z in [z_lo, z_hi],
 * the lower z bound open when lo_open is set (a slab (a, b] that continues one that
 * ended at a; the first slab is closed [0, b]).  For each axis the admissible n form an
 * interval; bounds at a shared plane are computed by the same float operations on the
 * same operands on both sides, so neighbouring slabs never both take, nor both miss, a
 * sample.
 *
 * Clipping (clip_range) narrows the same interval, in ray set-up only, so the march loop
 * is unchanged: the clip box is three more axis ranges, and a plane a.p >= e is one along
 * the projection s = a.P + n (a.dstep).  The clip is decided on the float sample
 * positions P + n*dstep for both marches, by the same operations in every slab of a ray,
 * so slabs and accumulation still take each sample exactly once.
 *
 * A packet (lanes.h) is LANES consecutive pixels of a row; everything here is
 * lane-wise.  The step is lane-wise too (dir3L): the frame's dstep in every lane for
 * parallel rays, each ray's own under perspective, so one range rule serves both.
 */
#ifndef LSCEM_RAY_H
#define LSCEM_RAY_H

#define LSCEM_NBIG 1.0e9f

typedef struct {
    floatL x, y, z;     /* sample 0 of each lane's ray */
} pos3L;

/* Each lane's step, index space: the frame's dstep (parallel) or the ray's own. */
typedef struct {
    floatL x, y, z;
} dir3L;

/* Admissible sample indices n along one axis: lo (<) <= p + n d <= hi, with a step d
 * per lane (its sign may differ between lanes: all three cases are computed and
 * selected).  Narrows nmin/nmax (floatL, clamped to +-LSCEM_NBIG). */
static inline void n_range_axis(floatL p, floatL d, float lo, float hi, int lo_open,
                                floatL* nmin, floatL* nmax)
{
    floatL a = (lo - p) / d, b = (hi - p) / d;      /* d = 0: not selected below */
    floatL up_mn = lo_open ? floor(a) + 1.0f : ceil(a);
    floatL up_mx = floor(b);
    floatL dn_mx = lo_open ? ceil(a) - 1.0f : floor(a);
    floatL dn_mn = ceil(b);
    /* comparisons: -1/0 on vectors, 1/0 on scalars; LSEL() (select() as an operator,
     * lanes.h) reads both right.  mn, mx are never NaN, so LMAX/LMIN are fmax/fmin */
    floatL inside_lo = lo_open ? LSEL((floatL)(0.0f), (floatL)(1.0f), p > lo)
                               : LSEL((floatL)(0.0f), (floatL)(1.0f), p >= lo);
    floatL inside = LSEL((floatL)(0.0f), inside_lo, p <= hi);
    floatL z_mn = LSEL((floatL)(LSCEM_NBIG), (floatL)(-LSCEM_NBIG), inside > 0.5f);
    floatL z_mx = LSEL((floatL)(-LSCEM_NBIG), (floatL)(LSCEM_NBIG), inside > 0.5f);
    floatL mn = LSEL(LSEL(z_mn, dn_mn, d < 0.0f), up_mn, d > 0.0f);
    floatL mx = LSEL(LSEL(z_mx, dn_mx, d < 0.0f), up_mx, d > 0.0f);
    *nmin = LMAX(*nmin, LCLAMP(mn, -LSCEM_NBIG, LSCEM_NBIG));
    *nmax = LMIN(*nmax, LCLAMP(mx, -LSCEM_NBIG, LSCEM_NBIG));
}

/*
 * The march's positions: float32 index-space coordinates (MARCH_FLOAT), or fixed point
 * with FIX_BITS fractional bits in an int (MARCH_FIXED).  Fixed point makes the march an
 * integer recurrence (II 1 on an FPGA) and the sample grid exact: sample n of a ray is at
 * P0 + n*D with P0 = p * 2^FIX_BITS and D = dstep * 2^FIX_BITS, each rounded once to
 * nearest even from the float32 values, and which samples lie inside the volume or a slab
 * is decided on those same integers (ray_samples_fixed), so a slab takes exactly the
 * samples, at exactly the positions, that a render of the whole volume takes there.
 * Positions must stay below 2^30 in magnitude: the host refuses volumes of 2^(30 -
 * FIX_BITS) voxels or more along an axis, and P0 is clamped to +-2^30 (such a lane lies
 * far outside and takes no sample).
 */
#if defined(MARCH_FIXED)
typedef intL marchL;
#define FIX_ONE ((float)(1 << FIX_BITS))
#define FIX_LIMIT (1 << 30)
#define LSCEM_NBIG_INT 1000000000
#else
typedef floatL marchL;
#endif

typedef struct {
    marchL x, y, z;
} mpos3L;

/* The per-step increment of the positions: dstep, in fixed point for MARCH_FIXED. */
typedef struct {
#if defined(MARCH_FIXED)
    int x, y, z;
#else
    float x, y, z;
#endif
} mstep_t;

static inline mstep_t march_step(const frame_t* f)
{
    mstep_t d;
#if defined(MARCH_FIXED)
    d.x = convert_int_rte(f->dstep.x * FIX_ONE);
    d.y = convert_int_rte(f->dstep.y * FIX_ONE);
    d.z = convert_int_rte(f->dstep.z * FIX_ONE);
#else
    d.x = f->dstep.x;
    d.y = f->dstep.y;
    d.z = f->dstep.z;
#endif
    return d;
}

/* Sample-0 positions of the packet starting at pixel (px0, py). */
static inline pos3L ray_origin(const frame_t* f, int px0, int py)
{
    floatL fpx = (float)px0 + LANE_INDEX;
    float fpy = (float)py;
    pos3L p;
    p.x = (f->p00.x + fpx * f->du.x) + fpy * f->dv.x;
    p.y = (f->p00.y + fpx * f->du.y) + fpy * f->dv.y;
    p.z = (f->p00.z + fpx * f->du.z) + fpy * f->dv.z;
    return p;
}

#if PERSPECTIVE
/*
 * Perspective (PERSPECTIVE=1): every ray starts at the eye, p00, and lane l looks along
 * its own direction, scaled once, in set-up, to dt µm per step, so that the march is
 * additions only, as in the parallel case, and n*dt is the distance from the eye.
 */
static inline dir3L ray_dir(const frame_t* f, int px0, int py)
{
    floatL fpx = (float)px0 + LANE_INDEX;
    float fpy = (float)py;
    dir3L d;
    d.x = (f->dstep.x + fpx * f->du.x) + fpy * f->dv.x;
    d.y = (f->dstep.y + fpx * f->du.y) + fpy * f->dv.y;
    d.z = (f->dstep.z + fpx * f->du.z) + fpy * f->dv.z;
    floatL mx = d.x * f->spacing.x, my = d.y * f->spacing.y, mz = d.z * f->spacing.z;
    floatL k = f->dt / sqrt((mx * mx + my * my) + mz * mz);
    d.x *= k;
    d.y *= k;
    d.z *= k;
    return d;
}
#else
/* Parallel rays: the frame's dstep in every lane. */
static inline dir3L ray_dir(const frame_t* f, int px0, int py)
{
    (void)px0; (void)py;
    dir3L d;
    d.x = (floatL)(f->dstep.x);
    d.y = (floatL)(f->dstep.y);
    d.z = (floatL)(f->dstep.z);
    return d;
}
#endif

/* The clip box and planes of the frame narrow each lane's admissible [nmin, nmax]. */
static inline void clip_range(pos3L p, dir3L d, const frame_t* f, floatL* nmin, floatL* nmax)
{
    if (f->clip_box) {
        n_range_axis(p.x, d.x, f->clip_lo.x, f->clip_hi.x, 0, nmin, nmax);
        n_range_axis(p.y, d.y, f->clip_lo.y, f->clip_hi.y, 0, nmin, nmax);
        n_range_axis(p.z, d.z, f->clip_lo.z, f->clip_hi.z, 0, nmin, nmax);
    }
    for (int i = 0; i < CLIP_PLANES; i++) {     /* bounded: set-up, not the march */
        if (i < f->nplanes) {
            float4 a = frame_plane(f, i);
            floatL s = (a.x * p.x + a.y * p.y) + a.z * p.z;
            floatL ds = (a.x * d.x + a.y * d.y) + a.z * d.z;
            n_range_axis(s, ds, a.w, LSCEM_NBIG, 0, nmin, nmax);
        }
    }
}

/* First sample index and sample count of each lane's ray (count 0: the ray misses)
 * inside x in [0, nx-1], y in [0, ny-1], z in [z_lo, z_hi] (lower bound open if
 * lo_open) and the clip.  Lanes at or beyond the image's right edge get count 0. */
static inline void ray_samples(pos3L p, dir3L d, const frame_t* f, int px0, intL* n0,
                               intL* count)
{
    floatL nmin = (floatL)(-LSCEM_NBIG), nmax = (floatL)(LSCEM_NBIG);
    n_range_axis(p.x, d.x, 0.0f, (float)(f->nx - 1), 0, &nmin, &nmax);
    n_range_axis(p.y, d.y, 0.0f, (float)(f->ny - 1), 0, &nmin, &nmax);
    n_range_axis(p.z, d.z, f->z_lo, f->z_hi, f->lo_open, &nmin, &nmax);
    clip_range(p, d, f, &nmin, &nmax);
    floatL inside = LSEL((floatL)(0.0f), (floatL)(1.0f),
                           (nmax >= nmin) && ((float)px0 + LANE_INDEX < (float)f->width));
    *n0 = cvt_intL(nmin);
    *count = cvt_intL(LSEL((floatL)(0.0f), nmax - nmin + 1.0f, inside > 0.5f));
}

#if defined(MARCH_FIXED)
/* Sample 0 of each lane in fixed point. */
static inline mpos3L ray_origin_fixed(pos3L p)
{
    mpos3L q;
    q.x = clamp(cvt_intL_sat_rte(p.x * FIX_ONE), (intL)(-FIX_LIMIT), (intL)(FIX_LIMIT));
    q.y = clamp(cvt_intL_sat_rte(p.y * FIX_ONE), (intL)(-FIX_LIMIT), (intL)(FIX_LIMIT));
    q.z = clamp(cvt_intL_sat_rte(p.z * FIX_ONE), (intL)(-FIX_LIMIT), (intL)(FIX_LIMIT));
    return q;
}

/* Each lane's step in fixed point (rounded once, to nearest even, as march_step's). */
static inline mpos3L march_step_fixedL(dir3L d)
{
    mpos3L q;
    q.x = cvt_intL_sat_rte(d.x * FIX_ONE);
    q.y = cvt_intL_sat_rte(d.y * FIX_ONE);
    q.z = cvt_intL_sat_rte(d.z * FIX_ONE);
    return q;
}

/* floor(a / b) lane-wise, b != 0 in every lane (OpenCL's / truncates towards zero). */
static inline intL floor_divL(intL a, intL b)
{
    intL q = a / b;
    intL r = a - q * b;
    intL low = select(r > 0, r < 0, b > 0);      /* truncation rounded up */
    return q - select((intL)(0), (intL)(1), low);
}

/* Admissible n along one axis, exactly: lo (<) <= p + n d <= hi, all in fixed point
 * (|p|, |lo|, |hi| <= 2^30, so every difference fits an int), d per lane. */
static inline void n_range_axis_fixed(intL p, intL d, int lo, int hi, int lo_open,
                                      intL* nmin, intL* nmax)
{
    intL dd = select(d, (intL)(1), d == 0);      /* no division by zero */
    intL up_mn = lo_open ? floor_divL((intL)(lo) - p, dd) + 1 : -floor_divL(p - (intL)(lo), dd);
    intL up_mx = floor_divL((intL)(hi) - p, dd);
    intL dn_mx = lo_open ? -floor_divL(p - (intL)(lo), dd) - 1 : floor_divL((intL)(lo) - p, dd);
    intL dn_mn = -floor_divL(p - (intL)(hi), dd);
    intL inside = (lo_open ? (p > (intL)(lo)) : (p >= (intL)(lo))) && (p <= (intL)(hi));
    intL z_mn = select((intL)(LSCEM_NBIG_INT), (intL)(-LSCEM_NBIG_INT), inside);
    intL z_mx = select((intL)(-LSCEM_NBIG_INT), (intL)(LSCEM_NBIG_INT), inside);
    *nmin = max(*nmin, select(select(z_mn, dn_mn, d < 0), up_mn, d > 0));
    *nmax = min(*nmax, select(select(z_mx, dn_mx, d < 0), up_mx, d > 0));
}

/* ray_samples for the fixed-point march: decided on the integer positions p and steps
 * dfix, the clip on the float ones (pf, df) as ray_samples does. */
static inline void ray_samples_fixed(mpos3L p, mpos3L dfix, const frame_t* f, int px0,
                                     pos3L pf, dir3L df, intL* n0, intL* count)
{
    floatL cmin = (floatL)(-LSCEM_NBIG), cmax = (floatL)(LSCEM_NBIG);
    clip_range(pf, df, f, &cmin, &cmax);
    intL nmin = cvt_intL(cmin), nmax = cvt_intL(cmax);
    n_range_axis_fixed(p.x, dfix.x, 0, (f->nx - 1) << FIX_BITS, 0, &nmin, &nmax);
    n_range_axis_fixed(p.y, dfix.y, 0, (f->ny - 1) << FIX_BITS, 0, &nmin, &nmax);
    n_range_axis_fixed(p.z, dfix.z, convert_int_rte(f->z_lo * FIX_ONE),
                       convert_int_rte(f->z_hi * FIX_ONE), f->lo_open, &nmin, &nmax);
    intL inside = (nmax >= nmin) && ((intL)(px0) + cvt_intL(LANE_INDEX) < (intL)(f->width));
    *n0 = select((intL)(0), nmin, inside);
    *count = select((intL)(0), nmax - nmin + 1, inside);
}
#endif

#endif /* LSCEM_RAY_H */
