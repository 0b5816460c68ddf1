/*
 * raycast_pipeline.cl -- full ray casting as a pipeline of single work-item stages.
 *
 * The FPGA design.  Four stages, one kernel each, connected by channels; every stage is
 * replicated NUM_CU times (compute units) and replica c takes the c-th contiguous share
 * of the rays [ray_begin, ray_begin + ray_count):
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
 *   MARCH        II 1   pos += dstep (a float add; the only loop-carried value)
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
 * -D parameters read: VOXEL_TYPE_*, LAYOUT_*, BRICK, MODE_*, TF_SIZE, NUM_CU,
 * CHANNEL_DEPTH (and, checked but unused here, WG_X, WG_Y, COUNT_ACCESS).
 * Geometry and compositing arguments as in raycast_ndrange.cl.
 */
#include "target.h"
#include "params.h"
#include "ray.h"
#include "sample.h"
#include "composite.h"

/* A ray as the stages pass it on: position of its first sample in the buffer's frame,
 * global index of that sample, number of samples, pixel index. */
typedef struct {
    float4 pos;
    int n0;
    int count;
    int pixel;
    int pad;
} ray_t;

typedef struct {
    float4 value;
    int pixel;
    int pad0, pad1, pad2;
} pixel_t;

CHANNEL(ray_t, rays)
CHANNEL(ray_t, meta)
CHANNEL(float, samples)
CHANNEL(pixel_t, pixels)

/* The share of [begin, begin + count) that compute unit cu takes. */
inline int2 cu_share(uint cu, int begin, int count)
{
    int chunk = (count + NUM_CU - 1) / NUM_CU;
    int first = begin + (int)cu * chunk;
    int last = min(first + chunk, begin + count);
    return (int2)(first, max(last, first));
}

TASK_KERNEL
__kernel void ray_setup(const int4 vd, const float4 p00, const float4 du, const float4 dv,
                        const float4 dstep, const int4 img, const float4 zr, const float4 cp,
                        __global const float4* restrict prev, const int acc,
                        const int ray_begin, const int ray_count
                        CHAN_OUT(ray_t, rays))
{
    const uint cu = CU_ID();
    CHAN_OPEN_WRITE(ray_t, rays)
    int2 share = cu_share(cu, ray_begin, ray_count);
    PIPELINE_LOOP
    for (int r = share.x; r < share.y; r++) {            /* SETUP_RAYS */
        int px = r % img.x, py = r / img.x;
        float4 p = ray_origin(p00, du, dv, px, py);
        int2 ns = ray_samples(p, dstep, vd.x, vd.y, zr.x, zr.y, img.z);
        ray_t ray;
        ray.pos = p + (float)ns.x * dstep;
        ray.pos.z -= (float)vd.w;
        ray.n0 = ns.x;
        ray.count = (acc == 1 && comp_is_final(prev[r], cp)) ? 0 : ns.y;
        ray.pixel = r;
        ray.pad = 0;
        CHAN_WRITE(rays, ray);
    }
    CHAN_CLOSE_WRITE(rays);
}

TASK_KERNEL
__kernel void sample_fetch(VOLUME_ARG, const int4 vd, const int2 nb, const float4 dstep,
                           const int ray_begin, const int ray_count
                           CHAN_IN(ray_t, rays) CHAN_OUT(ray_t, meta)
                           CHAN_OUT(float, samples))
{
    const uint cu = CU_ID();
    CHAN_OPEN_READ(ray_t, rays)
    CHAN_OPEN_WRITE(ray_t, meta)
    CHAN_OPEN_WRITE(float, samples)
    int2 share = cu_share(cu, ray_begin, ray_count);
    for (int r = share.x; r < share.y; r++) {
        ray_t ray;
        CHAN_READ(rays, ray);
        CHAN_WRITE(meta, ray);
        float4 pos = ray.pos;
        PIPELINE_LOOP
        for (int i = 0; i < ray.count; i++) {              /* MARCH */
            float v = fetch_sample(vol, pos, vd, nb);
            CHAN_WRITE(samples, v);
            pos += dstep;
        }
    }
    CHAN_CLOSE_READ(rays);
    CHAN_CLOSE_WRITE(meta);
    CHAN_CLOSE_WRITE(samples);
}

TASK_KERNEL
__kernel void composite(const float4 zr, const float4 cp, __constant const float4* restrict tf,
                        __global const float4* restrict prev, const int acc,
                        const int ray_begin, const int ray_count
                        CHAN_IN(ray_t, meta) CHAN_IN(float, samples)
                        CHAN_OUT(pixel_t, pixels))
{
    const uint cu = CU_ID();
    CHAN_OPEN_READ(ray_t, meta)
    CHAN_OPEN_READ(float, samples)
    CHAN_OPEN_WRITE(pixel_t, pixels)
    int2 share = cu_share(cu, ray_begin, ray_count);
    for (int r = share.x; r < share.y; r++) {
        ray_t ray;
        CHAN_READ(meta, ray);
        comp_t s;
        if (acc == 1)
            comp_init_from(&s, prev[ray.pixel]);
        else
            comp_init(&s);
        int done = 0;
        PIPELINE_LOOP
        for (int i = 0; i < ray.count; i++) {              /* COMPOSITE */
            float v;
            CHAN_READ(samples, v);
            if (!done)
                done = comp_step(&s, v, ray.n0 + i, zr.z, cp, tf);
        }
        pixel_t px;
        px.value = comp_result(&s);
        if (acc == 2)
            px.value = comp_over(px.value, prev[ray.pixel]);
        px.pixel = ray.pixel;
        px.pad0 = px.pad1 = px.pad2 = 0;
        CHAN_WRITE(pixels, px);
    }
    CHAN_CLOSE_READ(meta);
    CHAN_CLOSE_READ(samples);
    CHAN_CLOSE_WRITE(pixels);
}

TASK_KERNEL
__kernel void write_out(__global float4* restrict out, const int ray_begin, const int ray_count
                        CHAN_IN(pixel_t, pixels))
{
    const uint cu = CU_ID();
    CHAN_OPEN_READ(pixel_t, pixels)
    int2 share = cu_share(cu, ray_begin, ray_count);
    PIPELINE_LOOP
    for (int r = share.x; r < share.y; r++) {              /* WRITE */
        pixel_t px;
        CHAN_READ(pixels, px);
        out[px.pixel] = px.value;
    }
    CHAN_CLOSE_READ(pixels);
}
