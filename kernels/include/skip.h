/*
 * skip.h -- empty-space skipping with a per-block table (the thesis renderer's
 * homogeneous-block table), shared by every kernel variant.  Compiled in with SKIP=1.
 *
 * The volume's cells are grouped in blocks of SKIP_BLOCK^3 cells; block b covers the
 * voxels [b*S, b*S + S] along each axis (one voxel of overlap, the cells' upper
 * corners), so every trilinear sample taken in the block lies within the block's value
 * range [min, max].  The host turns that range into one float `key` per block and mode
 * (host/skipping.py); a lane skips the fetch of a sample when its block cannot change
 * the lane's result:
 *
 *   mode     key                      skip when                 exact because
 *   mip      block max                key <= current max        max(m, v) = m for v <= m
 *   minip    -(block min)             -key >= current min       likewise
 *   average  max(|min|, |max|)        key == 0                  adds 0
 *   nearest  block max                key < threshold           no sample can hit
 *   alpha    max TF opacity over      key == 0                  adds w = 0 to C and A
 *            the block's range
 *
 * So skipping never changes the image.  The NDRange variant tests the dynamic
 * conditions (current max / min) too; the pipeline's fetch stage cannot see the
 * compositing state (the graph is acyclic), so it tests the static ones only.  Either
 * way a skipped lane's sample becomes NaN (skip_standin), which comp_step counts but
 * does not composite.
 *
 * The table is indexed like the cells: block (i/S, j/S, k/S), x fastest, with
 * f->sbx, f->sby, f->sbz blocks along x, y, z (frame.h).
 */
#ifndef LSCEM_SKIP_H
#define LSCEM_SKIP_H

/* Key of each lane's block at cell (i, j, k). */
static inline floatL skip_key(__global const float* restrict keys, intL i, intL j, intL k,
                              const frame_t* f)
{
    /* cells are >= -1 (-1: a one-voxel axis, whose block is 0): the quotient of the
     * truncating division is that of max(., 0) as unsigned, a shift */
    intL bi = as_intL(as_uintL(LMAX(i, (intL)(0))) / SKIP_BLOCK);
    intL bj = as_intL(as_uintL(LMAX(j, (intL)(0))) / SKIP_BLOCK);
    intL bk = as_intL(as_uintL(LMAX(k, (intL)(0))) / SKIP_BLOCK);
    intL b = (bk * f->sby + bj) * f->sbx + bi;
    floatL key;
#if LANES_GATHER
    key = GATHER_F32(keys, b);        /* GATHER=1: one gather (lanes.h) */
#else
    UNROLL
    for (int l = 0; l < LANES; l++)
        LF(key, l) = keys[LI(b, l)];
#endif
    return key;
}

/* Lanes whose sample cannot change the result given the state (dynamic test). */
static inline intL skip_dynamic(floatL key, const comp_t* s, float4 cp)
{
#if defined(MODE_MIP)
    return key <= s->a0;
#elif defined(MODE_MINIP)
    return -key >= s->a0;
#elif defined(MODE_NEAREST)
    return key < cp.z;
#else
    return key == 0.0f;
#endif
}

/* Lanes skippable whatever the state (the pipeline's fetch stage). */
static inline intL skip_static(floatL key, float4 cp)
{
#if defined(MODE_MIP) || defined(MODE_MINIP)
    return key != key;           /* never */
#elif defined(MODE_NEAREST)
    return key < cp.z;
#else
    return key == 0.0f;
#endif
}

/* A skipped lane's sample is NaN: comp_step counts it but takes no value from it
 * (real data never holds NaN: the host rejects it). */
static inline floatL skip_standin(floatL v, intL skipped)
{
    return LSEL(v, (floatL)(NAN), skipped);     /* LSEL: lanes.h */
}

/* The packet's samples at cells c, unless every lane that needs one is skipped: then no
 * fetch at all.  Skipped lanes get the NaN stand-in.  Returns whether it fetched. */
static inline int fetch_unless_skipped(VOLUME_ARG, cellL c, intL skipped, intL need,
                                       const frame_t* f, floatL* v)
{
    int fetch = ANY(need && !skipped);
    *v = fetch ? fetch_cell(vol, c, f) : (floatL)(0.0f);
    *v = skip_standin(*v, skipped);
    return fetch;
}

#endif /* LSCEM_SKIP_H */
