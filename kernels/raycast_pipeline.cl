/*
 * raycast_pipeline.cl -- full ray casting as a pipeline of single work-item stages.
 *
 * The FPGA design.  Four stages, one kernel each, connected by channels; every stage is
 * replicated NUM_CU times (compute units) and replica c takes every NUM_CU-th ray packet
 * of [ray_begin, ray_begin + ray_count), starting with packet c, through channels of its
 * own.  A packet is LANES adjacent pixels of a row (lanes.h), marched in lockstep over
 * the union of their sample ranges: the samples channel is LANES wide, i.e. LANES
 * parallel sample pipelines per compute unit on an FPGA (every lane loop is unrolled),
 * one SIMD vector on a CPU.
 *
 *   ray_setup --rays--> sample_fetch --meta----> composite --pixels--> write_out
 *   (packet_setup:      (MARCH: one wide --samples-->  (COMPOSITE:      (store the
 *    entry/exit,         cubic read, or two            march_takes,      pixels)
 *    one per packet)     pair reads, per sample)       comp_step)
 *
 * The march is march.h's, shared with raycast_ndrange.cl: the two variants differ only
 * in schedule, and give identical images.
 *
 * The stage graph is acyclic: no stage waits on a later one.  That is why early ray
 * termination cannot stop sample_fetch (it would need a channel backwards, which
 * deadlocks or depends on FIFO depth): composite only stops *updating* after the first
 * hit or opaque alpha and drains the rest; the NDRange twin does stop marching.  Each
 * stage reads and writes one element per packet (rays, meta, pixels) or per step
 * (samples), in the same order, so any FIFO depth >= 1 works: CHANNEL_DEPTH only sets
 * how far the stages may drift apart.
 *
 * Flattened loops.  MARCH and COMPOSITE are each one loop over all the samples of the
 * replica's packets: an iteration takes the next packet when the current one is used up
 * (and a packet with no samples costs one iteration), so a packet boundary does not
 * drain the pipelined loop.  What matters most for the accumulative update, whose slabs
 * are one or two samples deep: nested loops would pay the loop's latency per packet.
 *
 * Loops, their loop-carried values and the II they claim (raycast_pipeline.loops.json
 * is the machine-readable table; the FPGA model reads it):
 *   SETUP_RAYS   II 1   the packet index: an integer add
 *   MARCH        II 1   with MARCH=fixed: integer adds (positions, samples left, packet
 *                       index).  MARCH=float: three float adds, the II of a float add's
 *                       latency, so no II is requested
 *   COMPOSITE    II 1   for mip, minip, nearest: compare-selects and integer adds.
 *                       average carries a float sum, alpha two multiply-adds through A:
 *                       the II of that latency, so no II is requested
 *   WRITE        II 1   the packet index
 *
 * Kernels emitted (target.h, "Replicas"): on FPGA targets ray_setup_<c>,
 * sample_fetch_<c>, composite_<c> and write_out_<c> for c = 0 .. NUM_CU-1, task kernels
 * the host enqueues once per frame (or accumulation update) each, on command queues of
 * their own, over the whole image; in emulation ray_setup, sample_fetch, composite and
 * write_out, launched as NUM_CU work-items one after another per tile of packets, the
 * channels being buffers whose counts the host checks.
 *
 * Accumulation (frame.acc as in raycast_ndrange.cl): ray_setup drops the samples of
 * rays that prev already finalises (acc = 1), composite starts from or composites over
 * prev; both read prev forwards, so the graph stays acyclic.
 *
 * Empty-space skipping (SKIP=1, skip.h): sample_fetch skips the fetch where the block
 * table says no sample of the block can matter whatever the compositing state
 * (transparent for alpha, below the threshold for nearest, all zero for average) and
 * sends NaN, which composite counts but does not composite: on an FPGA, DDR bursts
 * saved.  MIP's dynamic test needs the running maximum, which lives downstream.
 *
 * Access counts (COUNT_ACCESS=1): slots (stage * NUM_CU + cu) * 4 + k of counts, k =
 * volume words, volume reads, transfer-function words, framebuffer words read; each
 * stage and replica has slots of its own (the stages run concurrently on FPGAs).
 *
 * Several channels (CHANNELS = 2..4, channels.h): the samples channel carries every
 * channel's sample (sampleL), the pixels channel every channel's partial pixels (grey
 * modes: one plane each, channel-major, with the plane stride) or the merged RGBA
 * (alpha); the stages and their loops are the same.
 *
 * -D parameters read: VOXEL_TYPE_*, LAYOUT_*, BRICK, MODE_*, MARCH_*, FIX_BITS, TF_SIZE,
 * CHANNELS, PERSPECTIVE, SHADE (the samples channel then carries sampleL: value, N.L, |g|),
 * LANES, NUM_CU, CHANNEL_DEPTH, SKIP, SKIP_BLOCK, COUNT_ACCESS (and, checked but unused
 * here, WG_X, WG_Y).  Arguments as in raycast_ndrange.cl, plus ray_begin, ray_count: the
 * packets (row-major, LANES pixels each) of this launch.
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

#if PARTIAL_PLANAR
#error "PARTIAL_PLANAR=1 is the NDRange accumulator's form; the pipeline writes float4 pixels"
#endif

/* A composited packet: the lanes' partial pixels (composite.h), where they go; grey
 * modes with CHANNELS > 1, every channel's and the plane stride (channels.h). */
#if CHANNELS > 1 && !defined(MODE_ALPHA)
#define PIXELS_PLANE 1
#define PIXELS_PAD (1 + LANES_TAIL_PAD)
typedef struct {
    partialC value;
    int pixel, nvalid, plane;
    int pad[PIXELS_PAD];           /* to the struct's alignment; zeroed (lanes.h) */
} pixels_t;
#else
#define PIXELS_PLANE 0
#define PIXELS_PAD (2 + LANES_TAIL_PAD)
typedef struct {
    partialL value;
    int pixel, nvalid;
    int pad[PIXELS_PAD];           /* to the struct's alignment; zeroed (lanes.h) */
} pixels_t;
#endif

CHANNEL(packet_t, rays)
CHANNEL(packet_t, meta)
CHANNEL(sampleL, samples)
CHANNEL(pixels_t, pixels)

#if defined(LSCEM_EMULATION)
/* Element sizes of the channels, for the host's emulated-channel buffers (emulation
 * only: an FPGA build has no use for it, and would synthesise it). */
__kernel void channel_sizes(__global uint* restrict out)
{
    out[0] = sizeof(packet_t);
    out[1] = sizeof(sampleL);
    out[2] = sizeof(pixels_t);
}
#endif

/* Compute unit cu takes every NUM_CU-th packet of [begin, begin + count), starting at
 * begin + cu: neighbouring packets (rays of similar length) are spread over the
 * replicas, so they finish together whatever the view (contiguous slabs of an oblique
 * view's image hold very different sample counts). */
#define FOR_CU_SHARE(r, cu, begin, count) \
    for (int r = (begin) + (int)(cu); r < (begin) + (count); r += NUM_CU)

/* The II each loop asks for: II 1 only where its loop-carried values allow it. */
#if defined(MARCH_FIXED)
#define MARCH_LOOP PIPELINE_LOOP
#else
#define MARCH_LOOP                    /* float adds carried: the add's latency */
#endif
#if defined(MODE_MIP) || defined(MODE_MINIP) || defined(MODE_NEAREST)
#define COMPOSITE_LOOP PIPELINE_LOOP
#else
#define COMPOSITE_LOOP                /* a float sum (average), multiply-adds (alpha) */
#endif

/* Slot k of stage st's access counters for compute unit cu. */
#define COUNT_SLOT(st, cu, k) (((st) * NUM_CU + (cu)) * 4 + (k))

/* ------------------------------------------------------------------ ray_setup */
#define ray_setup_PARAMS FRAME_ARG, __global const float4* restrict prev, \
    const int ray_begin, const int ray_count, __global ulong* restrict counts \
    CHAN_OUT(packet_t, rays)
#define ray_setup_ARGS frame, prev, ray_begin, ray_count, counts CHAN_PASS(rays)

STAGE_INLINE void ray_setup_body(const uint cu, ray_setup_PARAMS)
{
    const frame_t f = *frame;
    CHAN_OPEN_WRITE(packet_t, rays)
    COUNTED(ulong fb_words = 0;)
    const int per_row = (f.width + LANES - 1) / LANES;
    PIPELINE_LOOP
    FOR_CU_SHARE(r, cu, ray_begin, ray_count) {          /* SETUP_RAYS */
        partialC q;
        packet_t pk = packet_setup(&f, (r % per_row) * LANES, r / per_row, prev, &q);
        COUNTED(fb_words += f.acc == 1 ? 4 * PARTIAL_PLANES * pk.nvalid : 0;)
        CHAN_WRITE(rays, pk);
    }
    CHAN_CLOSE_WRITE(rays);
#if COUNT_ACCESS
    counts[COUNT_SLOT(0, cu, 3)] += fb_words;
#endif
}
STAGE_KERNELS(ray_setup)

/* --------------------------------------------------------------- sample_fetch */
#define sample_fetch_PARAMS VOLUME_ARG, FRAME_ARG, __global const float* restrict keys, \
    const int ray_begin, const int ray_count, __global ulong* restrict counts \
    CHAN_IN(packet_t, rays) CHAN_OUT(packet_t, meta) CHAN_OUT(sampleL, samples)
#define sample_fetch_ARGS vol, frame, keys, ray_begin, ray_count, counts \
    CHAN_PASS(rays) CHAN_PASS(meta) CHAN_PASS(samples)

STAGE_INLINE void sample_fetch_body(const uint cu, sample_fetch_PARAMS)
{
    const frame_t f = *frame;
    CHAN_OPEN_READ(packet_t, rays)
    CHAN_OPEN_WRITE(packet_t, meta)
    CHAN_OPEN_WRITE(sampleL, samples)
    ulong fetched = 0;
#if PERSPECTIVE
    step_t d;                                /* the current packet's (set with it) */
    light3L L;
#else
    const step_t d = march_step(&f);         /* one for all rays: hoisted */
    const light3L L = packet_light(&f, d);
#endif
    const int end = ray_begin + ray_count;
    int r = ray_begin + (int)cu;             /* this replica's next packet */
    int left = 0;                            /* samples left of the current packet */
    mpos3L at;
    MARCH_LOOP
    while (left > 0 || r < end) {                          /* MARCH */
        if (left == 0) {                     /* the next packet: in the same iteration */
            packet_t pk;
            CHAN_READ(rays, pk);
            CHAN_WRITE(meta, pk);
            at = packet_start(&pk);
#if PERSPECTIVE
            d = PACKET_STEP(&f, pk, d);
            L = packet_light(&f, d);
#endif
            left = pk.steps;
            r += NUM_CU;
        }
        if (left > 0) {
            sampleL v = march_fetch(vol, at, &f, keys, NO_STATE, ALL_LANES, &fetched, L);
            CHAN_WRITE(samples, v);
            march_advance(&at, d);
            left--;
        }
    }
    CHAN_CLOSE_READ(rays);
    CHAN_CLOSE_WRITE(meta);
    CHAN_CLOSE_WRITE(samples);
#if COUNT_ACCESS
    counts[COUNT_SLOT(1, cu, 0)] += fetched * VOL_WORDS_PER_SAMPLE;
    counts[COUNT_SLOT(1, cu, 1)] += fetched * VOL_READS_PER_SAMPLE;
#endif
    (void)fetched;
}
STAGE_KERNELS(sample_fetch)

/* ------------------------------------------------------------------ composite */
#define composite_PARAMS FRAME_ARG, __constant const float4* restrict tf, \
    __global const float4* restrict prev, const int ray_begin, const int ray_count, \
    __global ulong* restrict counts \
    CHAN_IN(packet_t, meta) CHAN_IN(sampleL, samples) CHAN_OUT(pixels_t, pixels)
#define composite_ARGS frame, tf, prev, ray_begin, ray_count, counts \
    CHAN_PASS(meta) CHAN_PASS(samples) CHAN_PASS(pixels)

STAGE_INLINE void composite_body(const uint cu, composite_PARAMS)
{
    const frame_t f = *frame;
    CHAN_OPEN_READ(packet_t, meta)
    CHAN_OPEN_READ(sampleL, samples)
    CHAN_OPEN_WRITE(pixels_t, pixels)
    COUNTED(ulong tf_words = 0, fb_words = 0;)
    TF_STAGE(tf)
    CP_STAGE(f, tfp)                         /* the mode parameters (channels.h) */
    const int end = ray_begin + ray_count;
    int r = ray_begin + (int)cu;             /* this replica's next packet */
    int open = 0;                            /* a packet is being composited */
    int left = 0;                            /* its samples still to come */
    packet_t pk;
    compC s;
    intL n;
    COMPOSITE_LOOP
    while (open || r < end) {                              /* COMPOSITE */
        if (!open) {                         /* the next packet: in the same iteration */
            CHAN_READ(meta, pk);
            compc_init(&s);
            if (f.acc == 1)
                compc_init_from(&s, partialc_load(prev, pk.pixel, f.width * f.height, pk.nvalid));
            COUNTED(fb_words += f.acc != 0 ? 4 * PARTIAL_PLANES * pk.nvalid : 0;)
            n = march_first(&pk);       /* the lanes' first samples (march.h) */
            left = pk.steps;
            open = 1;
            r += NUM_CU;
        }
        if (left > 0) {
            sampleL v;
            CHAN_READ(samples, v);
            int live;
            intL upd = march_takes(&pk, n, &s, &f, &live);
            compc_step(&s, v, upd, n, f.dt, cps, tfp, &f);
            COUNTED(tf_words += TF_WORDS_PER_STEP;)
            n += 1;
            left--;
        }
        if (left == 0) {                     /* done: its pixels go out */
            pixels_t px;
            partialC q_;
            px.value = packet_result(&s, &pk, &f, prev, &q_);
            px.pixel = pk.pixel;
            px.nvalid = pk.nvalid;
#if PIXELS_PLANE
            px.plane = f.width * f.height;
#endif
            UNROLL
            for (int k = 0; k < PIXELS_PAD; k++)
                px.pad[k] = 0;
            CHAN_WRITE(pixels, px);
            open = 0;
        }
    }
    CHAN_CLOSE_READ(meta);
    CHAN_CLOSE_READ(samples);
    CHAN_CLOSE_WRITE(pixels);
#if COUNT_ACCESS
    counts[COUNT_SLOT(2, cu, 2)] += tf_words;
    counts[COUNT_SLOT(2, cu, 3)] += fb_words;
#endif
}
STAGE_KERNELS(composite)

/* ------------------------------------------------------------------ write_out */
#define write_out_PARAMS __global float4* restrict out, const int ray_begin, \
    const int ray_count CHAN_IN(pixels_t, pixels)
#define write_out_ARGS out, ray_begin, ray_count CHAN_PASS(pixels)

STAGE_INLINE void write_out_body(const uint cu, write_out_PARAMS)
{
    CHAN_OPEN_READ(pixels_t, pixels)
    PIPELINE_LOOP
    FOR_CU_SHARE(r, cu, ray_begin, ray_count) {            /* WRITE */
        pixels_t px;
        CHAN_READ(pixels, px);
        partialc_store(out, px.pixel, px.plane, px.value, px.nvalid);   /* channels.h */
    }
    CHAN_CLOSE_READ(pixels);
}
STAGE_KERNELS(write_out)
