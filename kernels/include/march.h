/*
 * march.h -- the one march, shared by both kernel variants: a packet's set-up and the
 * per-sample step.  The variants differ only in schedule: the NDRange kernel runs
 * set-up, fetch and compositing in one loop per work-item; the pipeline runs
 * packet_setup in ray_setup, march_fetch in sample_fetch and march_takes/comp_step in
 * composite, joined by channels.  So whatever one variant computes, the other does
 * with the same operations in the same order: their images are identical.
 *
 *   packet_setup(f, px0, py, prev, &q)
 *                          the packet_t of pixels px0 .. px0 + LANES - 1 of row py: each
 *                          lane's sample range (ray.h), with accumulation behind
 *                          (acc = 1) the lanes that the image so far finalises emptied
 *                          (q: their partial pixels, loaded for that test), the
 *                          samples the lanes start at (march_first: the union's first,
 *                          or each lane's own where that saves a quarter of the steps)
 *                          and `steps`, and each lane's position there in the buffer's
 *                          frame
 *   march_fetch(vol, q, f, keys, s, need, &fetched)
 *                          the packet's samples at positions q.  SKIP=1: lanes whose
 *                          block cannot change their result get NaN (skip.h), and the
 *                          fetch is left out when no lane in `need` wants a sample:
 *                          the dynamic test when the compositing state s is at hand
 *                          (NDRange), the static one when s is NO_STATE (the
 *                          pipeline's fetch stage cannot see the state downstream)
 *   march_step(f), march_advance(&q, d)
 *                          q += dstep: additions only, the loop-carried value of MARCH;
 *                          integer additions in fixed point with MARCH=fixed (FIX_BITS
 *                          fractional bits), float additions with MARCH=float
 *   march_on_slices(pk, d), march_fetch_on_slices(vol, q, f)
 *                          ON_SLICES=1 (sample.h): whether every sample of the
 *                          packet lies on a slice (the axis view), and its fetch there,
 *                          four corners instead of eight; the NDRange loop then takes
 *                          that fetch, the same values bit for bit
 *   march_takes(pk, n, s, f, &live)
 *                          lanes that composite global sample n: inside their own range
 *                          and not finished (nearest: first hit found; alpha: opacity
 *                          past early termination); live: some lane can still take a
 *                          later sample (the NDRange loop stops when none can)
 *   packet_result(s, pk, f, prev, &q)
 *                          the lanes' partial pixels; accumulation in front (acc = 2)
 *                          composites them over the image so far (q: its pixels as
 *                          read, which an in-place store compares with)
 *
 * CHANNELS > 1 (channels.h): the state, the partial pixels and the sample are every
 * channel's; the march itself is the same.
 *
 * -D parameters read: MODE_*, MARCH_*, FIX_BITS, SKIP, COUNT_ACCESS, LANES, PERSPECTIVE,
 * SHADE, CHANNELS (and those of the headers it uses).
 */
#ifndef LSCEM_MARCH_H
#define LSCEM_MARCH_H

/* A ray packet as set up: what the MARCH loop needs, and where its pixels go.  Also
 * the element of the pipeline's rays and meta channels. */
typedef struct {
    marchL x, y, z;      /* each lane's first sample (march_first), in the buffer's frame
                          * (z relative to z0) */
    intL n0, nend;       /* each lane's samples [n0, nend), global sample indices */
    int first, steps;    /* the common first sample, or LANE_OWN_START; steps to take */
    int pixel, nvalid;   /* the pixel of lane 0; lanes inside the image */
#if LANES_TAIL_PAD
    int pad[LANES_TAIL_PAD];   /* zeroed (lanes.h) */
#endif
} packet_t;

#define NO_STATE ((const compC*)0)

/* packet_t.first when every lane starts at its own first sample (packet_setup). */
#define LANE_OWN_START INT_MIN

/* Each lane's first global sample index: the packet's common one, or its own. */
static inline intL march_first(const packet_t* pk)
{
    return pk->first == LANE_OWN_START ? pk->n0 : (intL)(pk->first);
}

static inline packet_t packet_setup(const frame_t* f, int px0, int py,
                                    __global const float4* restrict prev, partialC* q)
{
    intL n0, cnt;
    const dir3L dl = ray_dir(f, px0, py);      /* each lane's step (ray.h) */
#if PERSPECTIVE
    pos3L p;                                    /* sample 0: n_eye steps from the eye */
    p.x = f->p00.x + f->n_eye * dl.x;
    p.y = f->p00.y + f->n_eye * dl.y;
    p.z = f->p00.z + f->n_eye * dl.z;
#else
    const pos3L p = ray_origin(f, px0, py);
#endif
#if defined(MARCH_FIXED)
    const mpos3L d = march_step_fixedL(dl);     /* each lane's step in fixed point */
    const mpos3L p0 = ray_origin_fixed(p);
    ray_samples_fixed(p0, d, f, px0, p, dl, &n0, &cnt);
#else
    const dir3L d = dl;
    ray_samples(p, d, f, px0, &n0, &cnt);
#endif
    packet_t pk;
    pk.pixel = py * f->width + px0;
    pk.nvalid = min(LANES, f->width - px0);
    if (f->acc == 1) {
        *q = partialc_load(prev, pk.pixel, f->width * f->height, pk.nvalid);   /* channels.h */
        cnt = LSEL(cnt, (intL)(0), compc_is_final(*q, f->cp));
    }
    cnt = LMAX(cnt, (intL)(0));
    int lo = lanes_min(LSEL(n0, (intL)(INT_MAX), cnt <= 0));     /* LSEL: lanes.h */
    int hi = lanes_max(LSEL(n0 + cnt, (intL)(INT_MIN), cnt <= 0));
    const int span = hi > lo ? hi - lo : 0, longest = lanes_max(cnt);
    /* The lanes enter their ranges at different samples; they march together from the
     * first of them (the union of their ranges: at each step every lane at the same
     * sample index, so about the same depth -- the same slices' rows for one gather),
     * unless that would waste more than a quarter of the steps: then each lane starts
     * at its own first sample and the packet steps as often as its longest lane.  That
     * is the thin slab seen obliquely (an accumulative update, an MPI slab): a few
     * samples along each ray, entered up to LANES * |du.z / dstep.z| samples apart
     * across a packet, where it halves the steps; a full render's rays, a hundred
     * samples long, keep the union and its locality.  pk.first = LANE_OWN_START marks
     * the lanes' own starts (march_first). */
    const int own = 4 * (span - longest) > span;
    pk.first = own ? LANE_OWN_START : (span > 0 ? lo : 0);
    pk.steps = own ? longest : span;
    const intL start = own ? LSEL(n0, (intL)(lo), cnt <= 0) : (intL)(pk.first);
    pk.n0 = LSEL(n0, start, cnt <= 0);
    pk.nend = pk.n0 + cnt;
#if defined(MARCH_FIXED)
    /* sample n at P0 + n*D exactly (ray.h): the same integers in every slab */
    pk.x = p0.x + start * d.x;
    pk.y = p0.y + start * d.y;
    pk.z = p0.z + start * d.z - (intL)(f->z0 << FIX_BITS);   /* buffer's frame */
#else
    const floatL sf = cvt_floatL(start);
    pk.x = p.x + sf * d.x;
    pk.y = p.y + sf * d.y;
    pk.z = p.z + sf * d.z - (float)f->z0;   /* into the buffer's frame */
#endif

#if LANES_TAIL_PAD
    UNROLL
    for (int i = 0; i < LANES_TAIL_PAD; i++)
        pk.pad[i] = 0;
#endif
    return pk;
}

static inline mpos3L packet_start(const packet_t* pk)
{
    mpos3L q;
    q.x = pk->x;
    q.y = pk->y;
    q.z = pk->z;
    return q;
}

/* Samples a fetch takes per sample: the value, and with SHADE its six neighbours. */
#if SHADE
#define FETCHES_PER_SAMPLE 7
#else
#define FETCHES_PER_SAMPLE 1
#endif

static inline sampleL march_fetch(VOLUME_ARG, mpos3L q, const frame_t* f,
                                  __global const float* restrict keys, const compC* s,
                                  intL need, ulong* fetched, light3L L)
{
#if CHANNELS > 1
    sampleL v;                  /* every channel's (channels.h) */
#else
    floatL v;
#endif
    int did = 1;
#if SKIP
    cellL c = locate(q, f);
    floatL key = skip_key(keys, c.i, c.j, c.k, f);
    intL skipped = s != NO_STATE ? skip_dynamic(key, s, f->cp) : skip_static(key, f->cp);
    did = fetch_unless_skipped(vol, c, skipped, need, f, &v);
#else
    (void)keys; (void)s; (void)need;
    v = fetch_channels(vol, q, f);
#endif
    COUNTED(*fetched += did ? FETCHES_PER_SAMPLE * LANES : 0;)
#if SHADE
    if (did)
        return shaded_sample(vol, q, f, L, v);
    sampleL z;
    z.v = v;
    z.ndl = z.gm = (floatL)(0.0f);
    return z;
#else
    (void)did; (void)L;
    return v;
#endif
}

/* The step the march adds: the frame's (parallel, hoisted out of the loops) or the
 * packet's own (perspective). */
#if PERSPECTIVE
/* Recomputed from the packet's pixel with the set-up's own operations (the same bits):
 * cheaper than widening every channel element by three vectors. */
typedef mpos3L step_t;
#define PACKET_STEP(f, pk, d0) packet_step_(f, &(pk))
static inline step_t packet_step_(const frame_t* f, const packet_t* pk)
{
    const int py = pk->pixel / f->width;
    const dir3L dl = ray_dir(f, pk->pixel - py * f->width, py);
#if defined(MARCH_FIXED)
    return march_step_fixedL(dl);
#else
    step_t d;
    d.x = dl.x;
    d.y = dl.y;
    d.z = dl.z;
    return d;
#endif
}
#else
typedef mstep_t step_t;
#define PACKET_STEP(f, pk, d0) (d0)
#endif

#if LSCEM_ON_SLICES
/* Whether every sample of the packet lies on a slice: the step's z and every lane's
 * first sample's z are whole slices, so z stays whole at every step (exact additions)
 * and locate() gives fz = 0 or 1 -- the axis view's samples (dstep = (0, 0, +-1)).
 * Then the NDRange loop fetches with fetch_cell_on_slice (sample.h): the same values
 * from one slice's four corners, half the reads.  Uniform per packet, tested once. */
static inline int march_on_slices(const packet_t* pk, step_t d)
{
#if defined(MARCH_FIXED)
    const int frac = (1 << FIX_BITS) - 1;
    return (d.z & frac) == 0 && !ANY((pk->z & frac) != 0);
#else
    return d.z == floor(d.z) && !ANY(pk->z != floor(pk->z));
#endif
}

static inline floatL march_fetch_on_slices(VOLUME_ARG, mpos3L q, const frame_t* f)
{
    return fetch_cell_on_slice(vol, locate(q, f), f);
}
#endif

/* The head light of a packet's rays: the frame's (parallel), or each ray's own, from
 * its step (perspective: -D in µm, which is dt long). */
static inline light3L packet_light(const frame_t* f, step_t d)
{
    light3L L;
#if PERSPECTIVE
#if defined(MARCH_FIXED)
    const float k = -1.0f / (FIX_ONE * f->dt);
    L.x = cvt_floatL(d.x) * (k * f->spacing.x);
    L.y = cvt_floatL(d.y) * (k * f->spacing.y);
    L.z = cvt_floatL(d.z) * (k * f->spacing.z);
#else
    const float k = -1.0f / f->dt;
    L.x = d.x * (k * f->spacing.x);
    L.y = d.y * (k * f->spacing.y);
    L.z = d.z * (k * f->spacing.z);
#endif
#else
    (void)d;
    L.x = (floatL)(f->light.x);
    L.y = (floatL)(f->light.y);
    L.z = (floatL)(f->light.z);
#endif
    return L;
}

/* The only loop-carried value of MARCH: three integer additions (MARCH_FIXED: II 1 on
 * an FPGA) or three float additions (MARCH_FLOAT: the II of a float add's latency). */
static inline void march_advance(mpos3L* q, step_t d)
{
    q->x += d.x;
    q->y += d.y;
    q->z += d.z;
}

static inline intL march_takes(const packet_t* pk, intL n, const compC* s, const frame_t* f,
                               int* live)
{
    intL upd = (n >= pk->n0) && (n < pk->nend);
#if defined(MODE_NEAREST) || defined(MODE_ALPHA)
    intL fin = compc_final(s, f->cp);
    *live = ANY((n < pk->nend) && !fin);
    return upd && !fin;
#else
    (void)s; (void)f;
    *live = 1;
    return upd;
#endif
}

static inline partialC packet_result(const compC* s, const packet_t* pk, const frame_t* f,
                                     __global const float4* restrict prev, partialC* q)
{
    partialC r = compc_result(s);
    if (f->acc == 2) {
        *q = partialc_load_all(prev, pk->pixel, f->width * f->height, pk->nvalid);
        r = compc_over(r, *q);
    }
    return r;
}

#endif /* LSCEM_MARCH_H */
