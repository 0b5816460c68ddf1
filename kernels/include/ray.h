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
 * A packet (lanes.h) is LANES consecutive pixels of a row; everything here is
 * lane-wise, with the per-axis step dstep shared by all lanes.
 */
#ifndef LSCEM_RAY_H
#define LSCEM_RAY_H

#define LSCEM_NBIG 1.0e9f

typedef struct {
    floatL x, y, z;     /* sample 0 of each lane's ray */
} pos3L;

/* Admissible sample indices n along one axis: lo (<) <= p + n d <= hi.  Returns the
 * bounds through nmin/nmax (floatL, clamped to +-LSCEM_NBIG). */
static inline void n_range_axis(floatL p, float d, float lo, float hi, int lo_open,
                         floatL* nmin, floatL* nmax)
{
    floatL a = (lo - p) / d, b = (hi - p) / d;
    floatL mn, mx;
    if (d > 0.0f) {
        mn = lo_open ? floor(a) + 1.0f : ceil(a);
        mx = floor(b);
    } else if (d < 0.0f) {
        mx = lo_open ? ceil(a) - 1.0f : floor(a);
        mn = ceil(b);
    } else {
        /* comparisons: -1/0 on vectors, 1/0 on scalars; select() reads both right */
        floatL inside_lo = lo_open ? select((floatL)(0.0f), (floatL)(1.0f), p > lo)
                                   : select((floatL)(0.0f), (floatL)(1.0f), p >= lo);
        floatL inside = select((floatL)(0.0f), inside_lo, p <= hi);
        mn = select((floatL)(LSCEM_NBIG), (floatL)(-LSCEM_NBIG), inside > 0.5f);
        mx = select((floatL)(-LSCEM_NBIG), (floatL)(LSCEM_NBIG), inside > 0.5f);
    }
    *nmin = fmax(*nmin, clamp(mn, -LSCEM_NBIG, LSCEM_NBIG));
    *nmax = fmin(*nmax, clamp(mx, -LSCEM_NBIG, LSCEM_NBIG));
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

/* First sample index and sample count of each lane's ray (count 0: the ray misses)
 * inside x in [0, nx-1], y in [0, ny-1], z in [z_lo, z_hi] (lower bound open if
 * lo_open).  Lanes at or beyond the image's right edge get count 0. */
static inline void ray_samples(pos3L p, const frame_t* f, int px0, intL* n0, intL* count)
{
    floatL nmin = (floatL)(-LSCEM_NBIG), nmax = (floatL)(LSCEM_NBIG);
    n_range_axis(p.x, f->dstep.x, 0.0f, (float)(f->nx - 1), 0, &nmin, &nmax);
    n_range_axis(p.y, f->dstep.y, 0.0f, (float)(f->ny - 1), 0, &nmin, &nmax);
    n_range_axis(p.z, f->dstep.z, f->z_lo, f->z_hi, f->lo_open, &nmin, &nmax);
    floatL inside = select((floatL)(0.0f), (floatL)(1.0f),
                           (nmax >= nmin) && ((float)px0 + LANE_INDEX < (float)f->width));
    *n0 = cvt_intL(nmin);
    *count = cvt_intL(select((floatL)(0.0f), nmax - nmin + 1.0f, inside > 0.5f));
}

#endif /* LSCEM_RAY_H */
