/*
 * raycast_pipeline.cl -- full ray casting as a pipeline of single work-item stages.
 *
 * The FPGA design.  Four stages, one kernel each, connected by channels; every stage is
 * replicated NUM_CU times (compute units) and replica c takes every NUM_CU-th ray packet
 * of [ray_begin, ray_begin + ray_count), starting with packet c.  A packet is LANES adjacent
 * pixels of a row (lanes.h), marched in lockstep over the union of their sample ranges:
 * the samples channel is LANES wide, i.e. LANES parallel sample pipelines per compute
 * unit on an FPGA, one SIMD vector on a CPU.
 *
 *   ray_setup --rays--> sample_fetch --meta----> composite --pixels--> write_out
 *   (entry/exit,        (march, one wide --samples-->  (one operator     (store the
 *    one per ray)        cubic read per sample)        per -DMODE_*)      pixel)
 *
 * The stage graph is acyclic: no stage waits on a later one.  That is why early ray
 * termination cannot stop sample_fetch (it would need a channel backwards, which
 * deadlocks or depends on FIFO depth): composite only stops *updating* after the first
 * hit or opaque alpha and drains the rest; the NDRange twin does stop marching.
 *
 * Loops and their target II (one new sample per clock per compute unit):
 *   SETUP_RAYS   II 1   no loop-carried dependency (ray index only)
 *   MARCH        II 1   pos += dstep (a float add per axis; the only loop-carried value)
 *   COMPOSITE    II 1 for mip/minip/average (one compare or add), nearest; alpha carries
 *                two multiply-adds through A and needs II of the FMA latency unless
 *                interleaved over rays (future work)
 *   WRITE        II 1
 *
 * On PoCL (emulation) the stages run one after another, per tile of rays, and the
 * channels are buffers whose counts the host checks (target.h).  On an FPGA the host
 * launches each stage once for the whole image and the channels are on-chip FIFOs of
 * CHANNEL_DEPTH.
 *
 * Accumulation (prev, acc as in raycast_ndrange.cl): ray_setup drops the samples of rays
 * that prev already finalises (acc = 1), composite starts from or composites over prev;
 * both read prev forwards, so the graph stays acyclic.
 *
 * Empty-space skipping (SKIP=1, skip.h): sample_fetch skips the fetch where the block
 * table says no sample of the block can matter whatever the compositing state
 * (transparent for alpha, below the threshold for nearest, all zero for average) and
 * sends NaN, which composite counts but does not composite: on an FPGA, DDR bursts
 * saved.  MIP's dynamic test needs the running maximum, which lives downstream.
 *
 * -D parameters read: VOXEL_TYPE_*, LAYOUT_*, BRICK, MODE_*, TF_SIZE, LANES, NUM_CU,
 * CHANNEL_DEPTH, SKIP, SKIP_BLOCK, COUNT_ACCESS (and, checked but unused here, WG_X,
 * WG_Y).
 * Geometry and compositing arguments as in raycast_ndrange.cl.
 */
#include "target.h"
#include "params.h"
#include "lanes.h"
#include "ray.h"
#include "sample.h"
#include "composite.h"
#include "skip.h"

/* A ray packet as the stages pass it on: positions of sample `first` in the buffer's
 * frame, each lane's range [n0, n0 + count), the union's first sample and length,
 * the pixel of lane 0 and the number of lanes inside the image. */
typedef struct {
    floatL x, y, z;
    intL n0, count;
    int first, steps, pixel, nvalid;
} packet_t;

/* A composited packet: the lanes' partial pixels (composite.h), where they go. */
typedef struct {
    partialL value;
    int pixel, nvalid, pad0, pad1;
} pixels_t;

CHANNEL(packet_t, rays)
CHANNEL(packet_t, meta)
CHANNEL(floatL, samples)
CHANNEL(pixels_t, pixels)

/* Element sizes of the channels, for the host's emulated-channel buffers. */
__kernel void channel_sizes(__global uint* restrict out)
{
    out[0] = sizeof(packet_t);
    out[1] = sizeof(floatL);
    out[2] = sizeof(pixels_t);
}

/* Compute unit cu takes every NUM_CU-th packet of [begin, begin + count), starting at
 * begin + cu: neighbouring packets (rays of similar length) are spread over the
 * replicas, so they finish together whatever the view (contiguous slabs of an oblique
 * view's image hold very different sample counts). */
#define FOR_CU_SHARE(r, cu, begin, count) \
    for (int r = (begin) + (int)(cu); r < (begin) + (count); r += NUM_CU)

TASK_KERNEL
__kernel void ray_setup(const int4 vd, const float4 p00, const float4 du, const float4 dv,
                        const float4 dstep, const int4 img, const float4 zr, const float4 cp,
                        __global const float4* restrict prev, const int acc,
                        const int ray_begin, const int ray_count
                        CHAN_OUT(packet_t, rays))
{
    const uint cu = CU_ID();
    CHAN_OPEN_WRITE(packet_t, rays)
    const int per_row = (img.x + LANES - 1) / LANES;
    PIPELINE_LOOP
    FOR_CU_SHARE(r, cu, ray_begin, ray_count) {          /* SETUP_RAYS */
        int py = r / per_row, px0 = (r % per_row) * LANES;
        pos3L p = ray_origin(p00, du, dv, px0, py);
        packet_t pk;
        ray_samples(p, dstep, vd.x, vd.y, zr.x, zr.y, img.z, px0, img.x, &pk.n0, &pk.count);
        pk.pixel = py * img.x + px0;
        pk.nvalid = min(LANES, img.x - px0);
        if (acc == 1)
            pk.count = select(pk.count, (intL)(0),
                              comp_is_final_packet(partial_load(prev + pk.pixel, pk.nvalid), cp));
        int lo = lanes_min(select(pk.n0, (intL)(INT_MAX), pk.count <= 0));
        int hi = lanes_max(select(pk.n0 + pk.count, (intL)(INT_MIN), pk.count <= 0));
        pk.first = hi > lo ? lo : 0;
        pk.steps = hi > lo ? hi - lo : 0;
        pk.x = p.x + (float)pk.first * dstep.x;
        pk.y = p.y + (float)pk.first * dstep.y;
        pk.z = p.z + (float)pk.first * dstep.z - (float)vd.w;
        CHAN_WRITE(rays, pk);
    }
    CHAN_CLOSE_WRITE(rays);
}

TASK_KERNEL
__kernel void sample_fetch(VOLUME_ARG, const int4 vd, const int2 nb, const float4 dstep,
                           const float4 cp, __global const float* restrict keys, const int4 sb,
                           const int ray_begin, const int ray_count,
                           __global ulong* restrict counts
                           CHAN_IN(packet_t, rays) CHAN_OUT(packet_t, meta)
                           CHAN_OUT(floatL, samples))
{
    const uint cu = CU_ID();
    CHAN_OPEN_READ(packet_t, rays)
    CHAN_OPEN_WRITE(packet_t, meta)
    CHAN_OPEN_WRITE(floatL, samples)
    COUNTED(ulong fetched = 0;)
    FOR_CU_SHARE(r, cu, ray_begin, ray_count) {
        packet_t pk;
        CHAN_READ(rays, pk);
        CHAN_WRITE(meta, pk);
        floatL x = pk.x, y = pk.y, z = pk.z;
        PIPELINE_LOOP
        for (int i = 0; i < pk.steps; i++) {              /* MARCH */
#if SKIP
            cellL c = locate(x, y, z, vd);
            intL skipped = skip_static(skip_key(keys, c.i, c.j, c.k, sb), cp);
            floatL v;
            int f_ = fetch_unless_skipped(vol, c, skipped, ALL_LANES, vd, nb, &v);
            COUNTED(fetched += f_ ? LANES : 0;)
            (void)f_;
#else
            floatL v = fetch_sample(vol, x, y, z, vd, nb);
            COUNTED(fetched += LANES;)
#endif
            CHAN_WRITE(samples, v);
            x += dstep.x;
            y += dstep.y;
            z += dstep.z;
        }
    }
    CHAN_CLOSE_READ(rays);
    CHAN_CLOSE_WRITE(meta);
    CHAN_CLOSE_WRITE(samples);
#if COUNT_ACCESS
    counts[4 * cu + 0] += fetched * WORDS_PER_SAMPLE;
    counts[4 * cu + 1] += fetched * READS_PER_SAMPLE;
#endif
}

TASK_KERNEL
__kernel void composite(const float4 zr, const float4 cp, __constant const float4* restrict tf,
                        __global const float4* restrict prev, const int acc,
                        const int ray_begin, const int ray_count,
                        __global ulong* restrict counts
                        CHAN_IN(packet_t, meta) CHAN_IN(floatL, samples)
                        CHAN_OUT(pixels_t, pixels))
{
    const uint cu = CU_ID();
    CHAN_OPEN_READ(packet_t, meta)
    CHAN_OPEN_READ(floatL, samples)
    CHAN_OPEN_WRITE(pixels_t, pixels)
    COUNTED(ulong tf_words = 0, fb_words = 0;)
    FOR_CU_SHARE(r, cu, ray_begin, ray_count) {
        packet_t pk;
        CHAN_READ(meta, pk);
        comp_t s;
        comp_init(&s);
        if (acc == 1) {
            comp_init_from_packet(&s, partial_load(prev + pk.pixel, pk.nvalid));
            COUNTED(fb_words += 4 * pk.nvalid;)
        }
        intL nend = pk.n0 + pk.count;
        intL n = (intL)(pk.first);
        PIPELINE_LOOP
        for (int i = 0; i < pk.steps; i++) {              /* COMPOSITE */
            floatL v;
            CHAN_READ(samples, v);
            intL upd = (n >= pk.n0) && (n < nend);
#if defined(MODE_NEAREST) || defined(MODE_ALPHA)
            upd = upd && !comp_final(&s, cp);
            COUNTED(tf_words += 8 * LANES;)
#endif
            comp_step(&s, v, upd, n, zr.z, cp, tf);
            n += 1;
        }
        pixels_t px;
        px.value = comp_result_packet(&s);
        px.pixel = pk.pixel;
        px.nvalid = pk.nvalid;
        px.pad0 = px.pad1 = 0;
        if (acc == 2) {
            px.value = comp_over_packet(px.value, partial_load(prev + pk.pixel, pk.nvalid));
            COUNTED(fb_words += 4 * pk.nvalid;)
        }
        CHAN_WRITE(pixels, px);
    }
    CHAN_CLOSE_READ(meta);
    CHAN_CLOSE_READ(samples);
    CHAN_CLOSE_WRITE(pixels);
#if COUNT_ACCESS
    counts[4 * cu + 2] += tf_words;
    counts[4 * cu + 3] += fb_words;
#endif
}

TASK_KERNEL
__kernel void write_out(__global float4* restrict out, const int ray_begin, const int ray_count
                        CHAN_IN(pixels_t, pixels))
{
    const uint cu = CU_ID();
    CHAN_OPEN_READ(pixels_t, pixels)
    PIPELINE_LOOP
    FOR_CU_SHARE(r, cu, ray_begin, ray_count) {            /* WRITE */
        pixels_t px;
        CHAN_READ(pixels, px);
        partial_store(out + px.pixel, px.value, px.nvalid);
    }
    CHAN_CLOSE_READ(pixels);
}
