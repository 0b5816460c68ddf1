/*
 * raycast_ndrange.cl -- full ray casting, one work-item per pixel (NDRange).
 *
 * The data-parallel twin of raycast_pipeline.cl for CPUs and GPUs: the same ray set-up
 * (ray.h), the same trilinear fetch (sample.h) and the same compositing operators
 * (composite.h), so both variants compute the same image; only the schedule differs.
 *
 *   work-item (px, py) --> ray_origin --> ray_samples (entry, exit, count)
 *                      --> march: pos += dstep, fetch_sample, comp_step
 *                      --> out[py * width + px] = comp_result (partial form)
 *
 * Loop-carried dependencies: the position (an addition) and the compositing state
 * (max/min/sum: one operation; alpha: two multiply-adds).  The loop ends early when
 * comp_step says nothing later can change the pixel (first hit, opacity >= ert).
 *
 * Work-groups are WG_X x WG_Y pixels: neighbouring rays walk neighbouring cells, which
 * is what the caches and PoCL's work-group vectoriser want.
 *
 * -D parameters read: VOXEL_TYPE_*, LAYOUT_*, BRICK, MODE_*, TF_SIZE, WG_X, WG_Y
 * (and, checked but unused here, NUM_CU, CHANNEL_DEPTH, COUNT_ACCESS).
 *
 * Arguments, in index space of the whole volume (see ray.h):
 *   vol, vd = (nx, ny, nz of the buffer, z of its first slice), nb = bricks along x, y
 *   p00, du, dv, dstep      ray geometry
 *   img = (width, height, lo_open, 0), zr = (z_lo, z_hi, dt in um, 0)
 *   cp, tf                  compositing parameters (composite.h)
 *   prev, acc               accumulation: acc = 0 renders afresh (prev unread); 1
 *                           continues each ray from prev (the slab lies behind the
 *                           image so far); 2 composites the slab in front of prev
 *   out                     width * height float4, partial form
 */
#include "target.h"
#include "params.h"
#include "ray.h"
#include "sample.h"
#include "composite.h"

__kernel __attribute__((reqd_work_group_size(WG_X, WG_Y, 1)))
void raycast(VOLUME_ARG, const int4 vd, const int2 nb,
             const float4 p00, const float4 du, const float4 dv, const float4 dstep,
             const int4 img, const float4 zr, const float4 cp,
             __constant const float4* restrict tf,
             __global const float4* restrict prev, const int acc,
             __global float4* restrict out)
{
    const int px = (int)get_global_id(0), py = (int)get_global_id(1);
    if (px >= img.x || py >= img.y)
        return;
    const size_t pix = (size_t)py * img.x + px;
    float4 p = ray_origin(p00, du, dv, px, py);
    int2 r = ray_samples(p, dstep, vd.x, vd.y, zr.x, zr.y, img.z);
    float4 pos = p + (float)r.x * dstep;
    pos.z -= (float)vd.w;                         /* into the buffer's frame */
    comp_t s;
    float4 before = (float4)(0.0f);
    if (acc == 1) {
        before = prev[pix];
        comp_init_from(&s, before);
        if (comp_is_final(before, cp))
            r.y = 0;
    } else {
        comp_init(&s);
    }
    for (int i = 0; i < r.y; i++) {
        float v = fetch_sample(vol, pos, vd, nb);
        if (comp_step(&s, v, r.x + i, zr.z, cp, tf))
            break;
        pos += dstep;
    }
    float4 res = comp_result(&s);
    if (acc == 2)
        res = comp_over(res, prev[pix]);
    out[pix] = res;
}
