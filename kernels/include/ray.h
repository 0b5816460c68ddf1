/*
 * ray.h -- parallel-projection ray set-up, shared by every kernel variant.
 *
 * Geometry (computed in float64 by host/view.py, handed over as float32):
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
 */
#ifndef LSCEM_RAY_H
#define LSCEM_RAY_H

#define LSCEM_NBIG 1.0e9f

/* Admissible sample indices n along one axis: lo (<) <= p + n d <= hi. */
inline float2 n_range_axis(float p, float d, float lo, float hi, int lo_open)
{
    float nmin, nmax;
    if (d > 0.0f) {
        float a = (lo - p) / d, b = (hi - p) / d;
        nmin = lo_open ? floor(a) + 1.0f : ceil(a);
        nmax = floor(b);
    } else if (d < 0.0f) {
        float a = (lo - p) / d, b = (hi - p) / d;
        nmax = lo_open ? ceil(a) - 1.0f : floor(a);
        nmin = ceil(b);
    } else {
        int inside = (lo_open ? (p > lo) : (p >= lo)) && (p <= hi);
        nmin = inside ? -LSCEM_NBIG : LSCEM_NBIG;
        nmax = inside ? LSCEM_NBIG : -LSCEM_NBIG;
    }
    return (float2)(clamp(nmin, -LSCEM_NBIG, LSCEM_NBIG), clamp(nmax, -LSCEM_NBIG, LSCEM_NBIG));
}

/* Sample 0 of the ray through pixel (px, py). */
inline float4 ray_origin(float4 p00, float4 du, float4 dv, int px, int py)
{
    return p00 + (float)px * du + (float)py * dv;
}

/* First sample index and sample count of a ray (count 0: the ray misses). */
inline int2 ray_samples(float4 p, float4 d, int nx, int ny, float z_lo, float z_hi, int lo_open)
{
    float2 rx = n_range_axis(p.x, d.x, 0.0f, (float)(nx - 1), 0);
    float2 ry = n_range_axis(p.y, d.y, 0.0f, (float)(ny - 1), 0);
    float2 rz = n_range_axis(p.z, d.z, z_lo, z_hi, lo_open);
    float nmin = max(max(rx.x, ry.x), rz.x);
    float nmax = min(min(rx.y, ry.y), rz.y);
    int n0 = (int)nmin;
    int count = nmax >= nmin ? (int)nmax - n0 + 1 : 0;
    return (int2)(n0, count);
}

#endif /* LSCEM_RAY_H */
