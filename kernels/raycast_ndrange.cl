/*
 * raycast_ndrange.cl -- full ray casting, one work-item per ray packet (NDRange).
 *
 * The data-parallel twin of raycast_pipeline.cl for CPUs and GPUs: the same ray set-up
 * (ray.h), the same trilinear fetch (sample.h) and the same compositing operators
 * (composite.h), so both variants compute the same image; only the schedule differs.
 * A work-item takes LANES adjacent pixels of a row (lanes.h) and marches them in
 * lockstep over the union of their sample ranges, each lane updating only inside its
 * own range: on a CPU the packet is one SIMD vector.
 *
 *   work-item (px0, py) --> ray_origin, ray_samples (entry, exit, count per lane)
 *                       --> MARCH: fetch_sample, comp_step; pos += dstep
 *                       --> out[py * width + px0 + l] = comp_result (partial form)
 *
 * Loop-carried dependencies: the position (one addition per axis) and the compositing
 * state (max/min/sum: one operation; alpha: two multiply-adds).  With nearest and
 * alpha the loop ends once every lane is finished (first hit; opacity >= ert).
 *
 * Work-groups are WG_X x WG_Y packets: neighbouring packets walk neighbouring cells,
 * which is what the caches want.
 *
 * Empty-space skipping (SKIP=1, skip.h): a lane whose block cannot change its result
 * (dynamic test: for MIP, block max <= the lane's current max) takes no sample; a packet
 * whose lanes all skip makes no fetch at all.  The image is unchanged.
 *
 * -D parameters read: VOXEL_TYPE_*, LAYOUT_*, BRICK, MODE_*, TF_SIZE, LANES, WG_X, WG_Y,
 * COUNT_ACCESS, SKIP, SKIP_BLOCK (and, checked but unused here, NUM_CU, CHANNEL_DEPTH).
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
 *   counts                  COUNT_ACCESS=1: per work-item (volume words, volume reads,
 *                           transfer-function words, framebuffer words) read
 *   keys, sb                SKIP=1: the block table and its shape (skip.h)
 */
#include "target.h"
#include "params.h"
#include "lanes.h"
#include "ray.h"
#include "sample.h"
#include "composite.h"
#include "skip.h"

__kernel __attribute__((reqd_work_group_size(WG_X, WG_Y, 1)))
void raycast(VOLUME_ARG, const int4 vd, const int2 nb,
             const float4 p00, const float4 du, const float4 dv, const float4 dstep,
             const int4 img, const float4 zr, const float4 cp,
             __constant const float4* restrict tf,
             __global const float4* restrict prev, const int acc,
             __global float4* restrict out, __global ulong* restrict counts,
             __global const float* restrict keys, const int4 sb)
{
    const int px0 = (int)get_global_id(0) * LANES, py = (int)get_global_id(1);
    if (px0 >= img.x || py >= img.y)
        return;
    const int nvalid = min(LANES, img.x - px0);
    const size_t pix = (size_t)py * img.x + px0;
    pos3L p = ray_origin(p00, du, dv, px0, py);
    intL n0, cnt;
    ray_samples(p, dstep, vd.x, vd.y, zr.x, zr.y, img.z, px0, img.x, &n0, &cnt);
    comp_t s;
    comp_init(&s);
    COUNTED(ulong fb_words = 0, tf_words = 0, fetched = 0;)
    if (acc == 1) {
        partialL q = partial_load(prev + pix, nvalid);
        comp_init_from_packet(&s, q);
        cnt = select(cnt, (intL)(0), comp_is_final_packet(q, cp));
        COUNTED(fb_words += 4 * nvalid;)
    }
    intL nend = n0 + cnt;                               /* exclusive, per lane */
    int lo = lanes_min(select(n0, (intL)(INT_MAX), cnt <= 0));
    int hi = lanes_max(select(nend, (intL)(INT_MIN), cnt <= 0));
    floatL x = p.x + (float)lo * dstep.x;
    floatL y = p.y + (float)lo * dstep.y;
    floatL z = p.z + (float)lo * dstep.z - (float)vd.w;   /* into the buffer's frame */
    intL n = (intL)(lo);
    for (int i = lo; i < hi; i++) {                     /* MARCH */
        intL upd = (n >= n0) && (n < nend);
#if defined(MODE_NEAREST) || defined(MODE_ALPHA)
        intL fin = comp_final(&s, cp);
        if (!ANY((n < nend) && !fin))
            break;
        upd = upd && !fin;
#endif
#if SKIP
        cellL c = locate(x, y, z, vd);
        intL skipped = skip_dynamic(skip_key(keys, c.i, c.j, c.k, sb), &s, cp);
        floatL v;
        int f_ = fetch_unless_skipped(vol, c, skipped, upd, vd, nb, &v);
        COUNTED(fetched += f_ ? LANES : 0;)
        (void)f_;
#else
        floatL v = fetch_sample(vol, x, y, z, vd, nb);
        COUNTED(fetched += LANES;)
#endif
        comp_step(&s, v, upd, n, zr.z, cp, tf);
#if defined(MODE_ALPHA)
        COUNTED(tf_words += 8 * LANES;)
#endif
        x += dstep.x;
        y += dstep.y;
        z += dstep.z;
        n += 1;
    }
    partialL r = comp_result_packet(&s);
    if (acc == 2) {
        r = comp_over_packet(r, partial_load(prev + pix, nvalid));
        COUNTED(fb_words += 4 * nvalid;)
    }
    partial_store(out + pix, r, nvalid);
#if COUNT_ACCESS
    size_t wi = (size_t)get_global_id(1) * get_global_size(0) + get_global_id(0);
    counts[4 * wi + 0] = fetched * WORDS_PER_SAMPLE;
    counts[4 * wi + 1] = fetched * READS_PER_SAMPLE;
    counts[4 * wi + 2] = tf_words;
    counts[4 * wi + 3] = fb_words;
#endif
}
