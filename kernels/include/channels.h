/*
 * channels.h -- CHANNELS = 2..4 channels in one march, shared by every kernel variant.
 *
 * The volume's channels are interleaved in every layout (host/layout.py), so the
 * addresses of a sample are computed once and one fetch serves every channel:
 *
 *   layout   element                                        bytes per voxel (uint16)
 *   linear   voxel (k, j, i) = C values, channel fastest:   2C       (C = 2: 4, 4: 8)
 *            vol[((k * ny + j) * nx + i) * C + c]
 *   pair     entry (k, j, i) = C voxel2_t, channel c's      4C       (2x the linear)
 *            (v[k], v[k+1]) at entry * C + c
 *   cubic    cell = C voxel8_t, channel c's eight corners   ~16C     (~8x the linear)
 *            at cell * C + c
 *
 * A sample (sampleL, shade.h) then carries one floatL per channel, each interpolated
 * from its eight corners exactly as one channel's (sample.h: the same corners, the same
 * lerps in the same order), so a channel's value is bit for bit the one-channel
 * fetch of that channel.  Reads: linear, one C-wide word per corner (a voxel2_t /
 * voxel4_t load for C = 2, 4; GATHER=1: one 32-bit gather per corner serves two uint16
 * channels or four uint8, two serve four uint16); pair and cubic, the C entries or
 * cells of a sample lie together (2 and 1 contiguous blocks).
 *
 * Compositing, by mode:
 *   mip, minip,      each channel its own comp_t (composite.h), its own cp (threshold),
 *   average,         a channel that is finished (nearest: hit) takes no more samples;
 *   nearest          the result is one partial image per channel, channel-major planes:
 *                    out[c * width * height + pixel] (partialc_store), and so is prev
 *   alpha            every channel classified through its own transfer function (its
 *                    table's colour already multiplied by the channel's colour on the
 *                    host: e_c = k_c * rgb_c), merged per sample as
 *                    lscem.colour.merge_samples -- premultiplied colour sum_c a_c e_c,
 *                    opacity 1 - prod_c (1 - a_c) -- and composited front to back as
 *                    one channel, early termination included: one RGBA partial image
 *
 * Per-channel mode parameters: the tf buffer holds C tables of TF_SIZE rows (channel
 * c's at row c * TF_SIZE; zero in the grey modes) and then C rows cp_c = (lo, scale,
 * threshold, ert) (TF_ROWS, composite.h); CP_STAGE loads the C rows once per
 * kernel/stage.  The frame's own cp keeps ert, which is all that the finality tests
 * read (nearest: the hit flag; alpha: A >= ert).
 *
 * With CHANNELS = 1 every name below is the one-channel function or type itself: the
 * code is today's.
 *
 *   compC, partialC, cpC     the compositing state, partial pixels, mode parameters
 *   CP_STAGE(f, tfp)         const cpC cps: the mode parameters
 *   PARTIAL_PLANES           partial images written (grey modes: C; alpha: 1)
 *   compc_init, compc_final, compc_step, compc_init_from, compc_is_final,
 *   compc_result, compc_over the composite.h operators over all channels
 *   partialc_load(p, pixel, npix, nvalid), partialc_store(p, pixel, npix, q, nvalid)
 *                            a packet's partial pixels of every plane (npix: the plane
 *                            stride, width * height)
 *   fetch_channels(vol, q, f) the sample of every channel at positions q
 *   VOL_WORDS_PER_SAMPLE, VOL_READS_PER_SAMPLE, TF_WORDS_PER_STEP
 *                            the instrumented build's units (COUNT_ACCESS=1)
 *
 * -D parameters read: CHANNELS, MODE_*, LAYOUT_*, VOXEL_TYPE_*, TF_SIZE, LANES (and,
 * through lanes.h, GATHER).
 */
#ifndef LSCEM_CHANNELS_H
#define LSCEM_CHANNELS_H

#if CHANNELS == 1

typedef comp_t compC;
typedef partialL partialC;
typedef float4 cpC;
#define CP_STAGE(f, tfp) const cpC cps = (f).cp;
#define PARTIAL_PLANES 1
#define compc_init comp_init
#define compc_final comp_final
#define compc_step comp_step
#define compc_init_from comp_init_from_packet
#define compc_is_final comp_is_final_packet
#define compc_result comp_result_packet
#define compc_over comp_over_packet
#if PARTIAL_PLANAR
/* the accumulator's planar image, read in place (composite.h); _all: every plane */
#define partialc_load(p, pixel, npix, nvalid) \
    partial_load_planar((__global const float*)(p) + (pixel), (npix), (nvalid), 0)
#define partialc_load_all(p, pixel, npix, nvalid) \
    partial_load_planar((__global const float*)(p) + (pixel), (npix), (nvalid), 1)
#else
#define partialc_load(p, pixel, npix, nvalid) partial_load((p) + (pixel), (nvalid))
#endif
#define partialc_store(p, pixel, npix, q, nvalid) partial_store((p) + (pixel), (q), (nvalid))
#define fetch_channels fetch_sample
#define VOL_WORDS_PER_SAMPLE WORDS_PER_SAMPLE
#define VOL_READS_PER_SAMPLE READS_PER_SAMPLE
#define TF_WORDS_PER_STEP COMP_TF_WORDS

#else /* CHANNELS > 1 */

typedef struct {
    float4 c[CHANNELS];
} cpC;

#define CP_STAGE(f, tfp) cpC cps; \
    UNROLL for (int c_ = 0; c_ < CHANNELS; c_++) cps.c[c_] = (tfp)[CHANNELS * TF_SIZE + c_];

#define VOL_WORDS_PER_SAMPLE (WORDS_PER_SAMPLE * CHANNELS)
#if defined(LAYOUT_CUBIC)
#define VOL_READS_PER_SAMPLE 1     /* the C cells of a sample: one block */
#elif defined(LAYOUT_PAIR)
#define VOL_READS_PER_SAMPLE 2     /* rows j and j+1: two blocks of 2C entries' values */
#else
#define VOL_READS_PER_SAMPLE 8     /* one C-wide voxel per corner */
#endif
#define TF_WORDS_PER_STEP (COMP_TF_WORDS * CHANNELS)

#if defined(MODE_ALPHA)
/* ------------------------------------------------------ alpha: merged per sample */
typedef comp_t compC;
typedef partialL partialC;
#define PARTIAL_PLANES 1
#define compc_init comp_init
#define compc_final comp_final
#define compc_init_from comp_init_from_packet
#define compc_is_final comp_is_final_packet
#define compc_result comp_result_packet
#define compc_over comp_over_packet
#define partialc_load(p, pixel, npix, nvalid) partial_load((p) + (pixel), (nvalid))
#define partialc_store(p, pixel, npix, q, nvalid) partial_store((p) + (pixel), (q), (nvalid))

static inline void compc_step(compC* s, sampleL smp, intL upd, intL n, float dt, cpC cp,
                              TF_PTR tf, const frame_t* fr)
{
    (void)n; (void)dt; (void)fr;
    s->count += LSEL((intL)(0), (intL)(1), upd);
    floatL er = (floatL)(0.0f), eg = (floatL)(0.0f), eb = (floatL)(0.0f);
    floatL t = (floatL)(1.0f);               /* prod_c (1 - a_c): light let through */
    UNROLL
    for (int c = 0; c < CHANNELS; c++) {
        floatL r, g, b, a;
        tf_classify(smp.v[c], cp.c[c], tf + c * TF_SIZE, &r, &g, &b, &a);
        er += a * r;
        eg += a * g;
        eb += a * b;
        t *= 1.0f - a;
    }
    floatL w = 1.0f - s->a3;
    s->a0 = LSEL(s->a0, s->a0 + w * er, upd);
    s->a1 = LSEL(s->a1, s->a1 + w * eg, upd);
    s->a2 = LSEL(s->a2, s->a2 + w * eb, upd);
    s->a3 = LSEL(s->a3, s->a3 + w * (1.0f - t), upd);
}

#else
/* ------------------------------------------------ grey modes: one state per channel */
typedef struct {
    comp_t ch[CHANNELS];
} compC;
typedef struct {
    partialL ch[CHANNELS];
} partialC;
#define PARTIAL_PLANES CHANNELS

static inline void compc_init(compC* s)
{
    UNROLL
    for (int c = 0; c < CHANNELS; c++)
        comp_init(&s->ch[c]);
}

/* Lanes every channel has finished (nearest: all hit; the others: never). */
static inline intL compc_final(const compC* s, float4 cp)
{
    intL fin = comp_final(&s->ch[0], cp);
    UNROLL
    for (int c = 1; c < CHANNELS; c++)
        fin = fin && comp_final(&s->ch[c], cp);
    return fin;
}

/* Each channel its own step; a channel already finished takes no more samples (what
 * march_takes does for one channel). */
static inline void compc_step(compC* s, sampleL smp, intL upd, intL n, float dt, cpC cp,
                              TF_PTR tf, const frame_t* fr)
{
    UNROLL
    for (int c = 0; c < CHANNELS; c++) {
        intL u = upd && !comp_final(&s->ch[c], cp.c[c]);
        comp_step(&s->ch[c], smp.v[c], u, n, dt, cp.c[c], tf, fr);
    }
}

static inline partialC partialc_load(__global const float4* restrict p, int pixel, int npix,
                                     int nvalid)
{
    partialC q;
    UNROLL
    for (int c = 0; c < CHANNELS; c++)
        q.ch[c] = partial_load(p + c * npix + pixel, nvalid);
    return q;
}

static inline void partialc_store(__global float4* restrict p, int pixel, int npix,
                                  partialC q, int nvalid)
{
    UNROLL
    for (int c = 0; c < CHANNELS; c++)
        partial_store(p + c * npix + pixel, q.ch[c], nvalid);
}

static inline void compc_init_from(compC* s, partialC q)
{
    UNROLL
    for (int c = 0; c < CHANNELS; c++)
        comp_init_from_packet(&s->ch[c], q.ch[c]);
}

static inline intL compc_is_final(partialC q, float4 cp)
{
    intL fin = comp_is_final_packet(q.ch[0], cp);
    UNROLL
    for (int c = 1; c < CHANNELS; c++)
        fin = fin && comp_is_final_packet(q.ch[c], cp);
    return fin;
}

static inline partialC compc_result(const compC* s)
{
    partialC q;
    UNROLL
    for (int c = 0; c < CHANNELS; c++)
        q.ch[c] = comp_result_packet(&s->ch[c]);
    return q;
}

static inline partialC compc_over(partialC f, partialC b)
{
    partialC q;
    UNROLL
    for (int c = 0; c < CHANNELS; c++)
        q.ch[c] = comp_over_packet(f.ch[c], b.ch[c]);
    return q;
}
#endif /* MODE_ALPHA */

/* ---------------------------------------------------------------- the fetch */
#if defined(VOXEL_TYPE_FLOAT32)
#define CH_PUT(g, v) LF(g, l) = (v)
#else
#define CH_PUT(g, v) LI(g, l) = (int)(v)
#endif

/* A channel's eight corners (corner dz*4 + dy*2 + dx) interpolated as sample.h does. */
static inline floatL channel_lerp(const gatherL* g, cellL c)
{
    return lerpL(slice_bilinear(g[0], g[1], g[2], g[3], c), slice_bilinear(g[4], g[5], g[6], g[7], c), c.fz);
}

#if CHANNELS == 2
typedef voxel2_t voxelC_t;
#elif CHANNELS == 4
typedef voxel4_t voxelC_t;
#endif

static inline sampleL fetch_cell_channels(VOLUME_ARG, cellL c, const frame_t* f)
{
    gatherL g[CHANNELS][8];
#if defined(LAYOUT_CUBIC)
    /* the sample's C cells, one after the other: C wide loads of eight corners */
    uintL cell = cubic_cell_index(cvt_uintL(c.i), cvt_uintL(c.j), cvt_uintL(c.k),
                                  (uint)f->nbx, (uint)f->nby);
    UNROLL
    for (int l = 0; l < LANES; l++) {
        UNROLL
        for (int ch = 0; ch < CHANNELS; ch++) {
            voxel8_t w = vol[LU(cell, l) * CHANNELS + ch];
            CH_PUT(g[ch][0], w.s0); CH_PUT(g[ch][1], w.s1); CH_PUT(g[ch][2], w.s2);
            CH_PUT(g[ch][3], w.s3); CH_PUT(g[ch][4], w.s4); CH_PUT(g[ch][5], w.s5);
            CH_PUT(g[ch][6], w.s6); CH_PUT(g[ch][7], w.s7);
        }
    }
#elif defined(LAYOUT_PAIR)
    /* entries e (x = i) and e + 1 (x = i + 1) of rows j and j + 1: channel ch's pair of
     * each at entry * C + ch; .s0 slice k, .s1 slice k + 1 */
    const uint sy = (uint)f->nx * CHANNELS;
    uintL e = ((cvt_uintL(c.k) * (uint)f->ny + cvt_uintL(c.j)) * (uint)f->nx + cvt_uintL(c.i))
              * CHANNELS;
    UNROLL
    for (int l = 0; l < LANES; l++) {
        const uint a = LU(e, l);
        UNROLL
        for (int ch = 0; ch < CHANNELS; ch++) {
            voxel2_t p0 = vol[a + ch], p1 = vol[a + CHANNELS + ch];
            voxel2_t q0 = vol[a + sy + ch], q1 = vol[a + sy + CHANNELS + ch];
            CH_PUT(g[ch][0], p0.s0); CH_PUT(g[ch][1], p1.s0);
            CH_PUT(g[ch][2], q0.s0); CH_PUT(g[ch][3], q1.s0);
            CH_PUT(g[ch][4], p0.s1); CH_PUT(g[ch][5], p1.s1);
            CH_PUT(g[ch][6], q0.s1); CH_PUT(g[ch][7], q1.s1);
        }
    }
#else
    /* linear: the corners' voxels, each C values together */
    const int sy = f->nx, sz = f->nx * f->ny;
    intL b = (c.k * f->ny + c.j) * f->nx + c.i;          /* in voxels of C values */
    const int off[8] = {0, 1, sy, sy + 1, sz, sz + 1, sz + sy, sz + sy + 1};
#if LANES_GATHER && defined(VOXEL_TYPE_UINT16) && (CHANNELS == 2 || CHANNELS == 4)
    /* GATHER=1: a corner's two uint16 channels in one 32-bit word per lane (four: two
     * words, 8-byte voxels), one channel pair at a time -- its eight gathers, then its
     * two interpolations -- so that sixteen corner vectors are live, not thirty-two */
    (void)g;
    sampleL sp;
    UNROLL
    for (int h = 0; h < CHANNELS / 2; h++) {
        gatherL lo[8], hi[8];
        UNROLL
        for (int k = 0; k < 8; k++) {
            uintL w = GATHER_U32(vol + off[k] * CHANNELS + 2 * h, b, 2 * CHANNELS);
            lo[k] = as_intL(w & 0xffffu);
            hi[k] = as_intL(w >> 16);
        }
        sp.v[2 * h] = channel_lerp(lo, c);
        sp.v[2 * h + 1] = channel_lerp(hi, c);
    }
    return sp;
#elif LANES_GATHER && defined(VOXEL_TYPE_UINT8) && CHANNELS == 4
    /* GATHER=1: a corner's four uint8 channels in one 32-bit word per lane */
    UNROLL
    for (int k = 0; k < 8; k++) {
        uintL w = GATHER_U32(vol + off[k] * 4, b, 4);
        g[0][k] = as_intL(w & 0xffu);
        g[1][k] = as_intL((w >> 8) & 0xffu);
        g[2][k] = as_intL((w >> 16) & 0xffu);
        g[3][k] = as_intL(w >> 24);
    }
#elif LANES_GATHER && defined(VOXEL_TYPE_FLOAT32)
    /* GATHER=1: each channel of each corner in one gather (offsets in floats: the host
     * keeps voxels * C within 32-bit signed) */
    UNROLL
    for (int k = 0; k < 8; k++) {
        UNROLL
        for (int ch = 0; ch < CHANNELS; ch++)
            g[ch][k] = GATHER_F32(vol + off[k] * CHANNELS + ch, b * CHANNELS);
    }
#else
    UNROLL
    for (int l = 0; l < LANES; l++) {
        UNROLL
        for (int k = 0; k < 8; k++) {
            const int o = LI(b, l) + off[k];
#if CHANNELS == 3
            UNROLL
            for (int ch = 0; ch < CHANNELS; ch++)
                CH_PUT(g[ch][k], vol[o * CHANNELS + ch]);
#else
            voxelC_t w = ((__global const voxelC_t*)vol)[o];     /* aligned: C values */
            UNROLL
            for (int ch = 0; ch < CHANNELS; ch++)
                CH_PUT(g[ch][k], ((const voxel_t*)&w)[ch]);
#endif
        }
    }
#endif
#endif
    sampleL s;
    UNROLL
    for (int ch = 0; ch < CHANNELS; ch++)
        s.v[ch] = channel_lerp(g[ch], c);
    return s;
}
#undef CH_PUT

static inline sampleL fetch_channels(VOLUME_ARG, mpos3L q, const frame_t* f)
{
    return fetch_cell_channels(vol, locate(q, f), f);
}

#endif /* CHANNELS */

/* What an update composited in front reads of the image: every plane; only the planar
 * image (one channel) reads less at set-up, so elsewhere it is partialc_load. */
#ifndef partialc_load_all
#define partialc_load_all partialc_load
#endif

#endif /* LSCEM_CHANNELS_H */
