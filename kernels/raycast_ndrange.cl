/*
 * raycast_ndrange.cl -- full ray casting, one work-item per ray packet (NDRange).
 *
 * The data-parallel twin of raycast_pipeline.cl for CPUs and GPUs: the same march
 * (march.h: packet set-up, skip-and-fetch, which lanes take a sample), the same
 * trilinear fetch (sample.h) and the same compositing operators (composite.h), so both
 * variants compute the same image; only the schedule differs.
 * A work-item takes LANES adjacent pixels of a row (lanes.h) and marches them in
 * lockstep over the union of their sample ranges, each lane updating only inside its
 * own range: on a CPU the packet is one SIMD vector.
 *
 *   work-item (px0, py) --> packet_setup (entry, exit, count per lane; the union range)
 *                       --> MARCH: march_takes, march_fetch, comp_step, march_advance
 *                       --> out[py * width + px0 + l] = packet_result (partial form)
 *
 * Loop-carried dependencies: the position (one addition per axis) and the compositing
 * state (max/min/sum: one operation; alpha: two multiply-adds).  With nearest and
 * alpha the loop ends once every lane is finished (first hit; opacity >= ert).
 *
 * Work-groups are WG_X x WG_Y packets: neighbouring packets walk neighbouring cells,
 * which is what the caches want.
 *
 * Samples on slices (the axis view; ON_SLICES=1, sample.h): a packet whose every
 * sample lies on a slice runs the same loop with the one-slice fetch, four corners of
 * the eight, the same image bit for bit.
 *
 * Empty-space skipping (SKIP=1, skip.h): a lane whose block cannot change its result
 * (dynamic test: for MIP, block max <= the lane's current max) takes no sample; a packet
 * whose lanes all skip makes no fetch at all.  The image is unchanged.
 *
 * Several channels (CHANNELS = 2..4, channels.h): one march, every channel's sample
 * per fetch; the grey modes write one partial image per channel (channel-major planes,
 * out[c * width * height + pixel], prev likewise), alpha one merged RGBA image.
 *
 * -D parameters read: VOXEL_TYPE_*, LAYOUT_*, BRICK, MODE_*, TF_SIZE, CHANNELS, LANES,
 * WG_X, WG_Y, PERSPECTIVE, SHADE,
 * COUNT_ACCESS, SKIP, SKIP_BLOCK, PARTIAL_PLANAR, ON_SLICES (and, checked but unused here,
 * NUM_CU, CHANNEL_DEPTH).
 *
 * Arguments:
 *   vol                     the volume buffer (sample.h: linear, pair or cubic layout)
 *   frame                   geometry and compositing parameters (frame.h)
 *   tf                      alpha's transfer function (composite.h); CHANNELS > 1:
 *                           every channel's, then their mode parameters (channels.h)
 *   keys                    SKIP=1: the block table (skip.h)
 *   prev                    accumulation (frame.acc = 1 or 2): the image so far
 *   out                     width * height float4, partial form (composite.h); grey
 *                           modes with CHANNELS > 1: CHANNELS such planes;
 *                           PARTIAL_PLANAR=1: four planes of width * height floats,
 *                           and an update (acc = 1, 2) continues them in place (prev
 *                           unread): reading what its mode needs, writing what changed
 *   counts                  COUNT_ACCESS=1: per work-item (volume words, volume reads,
 *                           transfer-function words, framebuffer words) read
 */
#include "target.h"
#include "params.h"
#include "lanes.h"
#include "frame.h"
#include "ray.h"
#include "sample.h"
#include "shade.h"
#include "composite.h"
#include "channels.h"
#include "skip.h"
#include "march.h"

__kernel __attribute__((reqd_work_group_size(WG_X, WG_Y, 1)))
void raycast(VOLUME_ARG, FRAME_ARG, __constant const float4* restrict tf,
             __global const float* restrict keys, __global const float4* restrict prev,
             __global float4* restrict out, __global ulong* restrict counts)
{
    const frame_t f = *frame;
    TF_STAGE(tf)
    CP_STAGE(f, tfp)                       /* the mode parameters (channels.h) */
    const int px0 = (int)get_global_id(0) * LANES, py = (int)get_global_id(1);
    if (px0 >= f.width || py >= f.height)
        return;
#if PARTIAL_PLANAR
    /* the accumulator's planar image, continued in place: prev is out (composite.h) */
    __global const float4* src = out;
    (void)prev;
#else
    __global const float4* src = prev;
#endif
    partialC q;
    packet_t pk = packet_setup(&f, px0, py, src, &q);
    compC s;
    compc_init(&s);
    if (f.acc == 1)
        compc_init_from(&s, q);
    ulong fetched = 0;
    COUNTED(ulong tf_words = 0;
            ulong fb_words = f.acc != 0 ? PARTIAL_READ_WORDS * PARTIAL_PLANES * pk.nvalid : 0;)
    mpos3L at = packet_start(&pk);
    const mstep_t d0 = march_step(&f);
    (void)d0;
    const step_t d = PACKET_STEP(&f, pk, d0);
    const light3L L = packet_light(&f, d);
    intL n = march_first(&pk);          /* the lanes' first samples (march.h) */
#define MARCH_LOOP(FETCH)                                                             \
    for (int i = 0; i < pk.steps; i++) {                                              \
        int live;                                                                     \
        intL upd = march_takes(&pk, n, &s, &f, &live);                                \
        if (!live)                                                                    \
            break;                                                                    \
        sampleL v = FETCH;                                                            \
        compc_step(&s, v, upd, n, f.dt, cps, tfp, &f);                                \
        COUNTED(tf_words += TF_WORDS_PER_STEP;)                                       \
        march_advance(&at, d);                                                        \
        n += 1;                                                                       \
    }
#if LSCEM_ON_SLICES
    if (pk.steps > 0 && march_on_slices(&pk, d))   /* every sample on a slice: half the reads */
        MARCH_LOOP(march_fetch_on_slices(vol, at, &f))
    else
#endif
        MARCH_LOOP(march_fetch(vol, at, &f, keys, &s, upd, &fetched, L))
#undef MARCH_LOOP
    const partialC r = packet_result(&s, &pk, &f, src, &q);
#if PARTIAL_PLANAR
    partial_store_planar((__global float*)out + pk.pixel, f.width * f.height, r, q, pk.nvalid,
                         f.acc == 0);
#else
    partialc_store(out, pk.pixel, f.width * f.height, r, pk.nvalid);
#endif
#if COUNT_ACCESS
    size_t wi = (size_t)get_global_id(1) * get_global_size(0) + get_global_id(0);
    counts[4 * wi + 0] = fetched * VOL_WORDS_PER_SAMPLE;
    counts[4 * wi + 1] = fetched * VOL_READS_PER_SAMPLE;
    counts[4 * wi + 2] = tf_words;
    counts[4 * wi + 3] = fb_words;
#endif
}
