/*
 * sample.h -- trilinear sample fetch, shared by every kernel variant.
 *
 * Three layouts (-DLAYOUT_LINEAR, -DLAYOUT_PAIR or -DLAYOUT_CUBIC) of one volume of
 * voxel_t (-DVOXEL_TYPE_UINT8 / _UINT16 / _FLOAT32):
 *
 *   linear   vol[(k * ny + j) * nx + i]: the plain z, y, x array.  A sample reads the
 *            eight corners of its cell with eight narrow loads from four rows in two
 *            slices: on an FPGA, eight bursts to DDR.  Offsets are 32-bit signed: up to
 *            2^31 - 1 voxels.
 *   pair     slice pairs: entry (k, j, i) = (v[k, j, i], v[k+1, j, i]), a voxel and the
 *            one below it, as a voxel2_t (uchar2: 2 bytes, ushort2: 4, float2: 8), in an
 *            (nz-1) x ny x nx array, entry layer k being the cell layer between slices
 *            k and k+1.  Entries (k, j, i) and (k, j, i+1) are adjacent, so one read of
 *            two entries (voxel4_t: .s0 = v[k,j,i], .s1 = v[k+1,j,i], .s2 = v[k,j,i+1],
 *            .s3 = v[k+1,j,i+1]) yields four corners of the cell, row j of both
 *            slices; a second read at entry + nx yields row j+1: two reads of two
 *            entries (8 words) per sample, two bursts on an FPGA, at 2x the raw volume's
 *            memory.  The read is aligned to one entry, not two, so CPU builds read it
 *            through a voxel4_t typedef aligned like a voxel2_t (pair4_t: declared, not
 *            misaligned; one unaligned vector load on x86) and FPGA builds with vload4,
 *            a vector load of voxel_t alignment.  Entry indices are 32-bit unsigned: up
 *            to 2^32 - 1 entries.
 *   cubic    one cell per voxel of the (nz-1)(ny-1)(nx-1) cell grid, holding the cell's
 *            2x2x2 corner neighbourhood contiguously (corner c = dz*4 + dy*2 + dx), so one
 *            wide load (uchar8: 8 bytes, ushort8: 16 bytes, float8: 32 bytes) yields all
 *            eight corners.  Cells are grouped in bricks of BRICK^3; bricks are stored
 *            x-fastest, and cells inside a brick x-fastest too.  The address is computed
 *            arithmetically, with BRICK a power of two so that / and % are shifts and
 *            masks: cheaper in logic than the thesis renderer's three per-axis lookup
 *            tables, which cost block RAM and three extra reads per sample.  The price is
 *            memory: about 8x the raw volume (plus padding to whole bricks).  Cell
 *            indices are 32-bit unsigned: up to 2^32 - 1 cells.
 *
 * A packet of LANES samples is fetched at once: the address arithmetic and the
 * interpolation are lane-wise (SIMD on a CPU), the loads are one per lane and corner
 * (linear), two per lane (pair) or one wide load per lane (cubic); with GATHER=1 on x86
 * (lanes.h) the same words by gathers, one per word of the packet (the pair entries and
 * cubic cells only with GATHER_CELLS=1: a wide load per lane is faster on some CPUs,
 * lscem.runtime.CPU_PARAMS).  Every layout hands
 * the same eight corners to the same interpolation, in the same order, so all three
 * give bit-identical images.
 *
 * Positions are clamped to the box of the buffer, so rounding in the march can never
 * read outside it; the cell index is clamped to n-2 so the upper face interpolates with
 * weight 1 on its own voxels.  Interpolation uses the weights form a(1-t) + bt, exact
 * at both ends.
 *
 * COUNT_ACCESS=1 (the instrumented build) adds the words each sample reads to a
 * private counter that the kernel stores per work-item (see the kernels).
 */
#ifndef LSCEM_SAMPLE_H
#define LSCEM_SAMPLE_H

#if defined(VOXEL_TYPE_UINT8)
typedef uchar voxel_t;
typedef uchar2 voxel2_t;
typedef uchar4 voxel4_t;
typedef uchar8 voxel8_t;
typedef intL gatherL;            /* lanes gathered as integers, converted once */
#elif defined(VOXEL_TYPE_UINT16)
typedef ushort voxel_t;
typedef ushort2 voxel2_t;
typedef ushort4 voxel4_t;
typedef ushort8 voxel8_t;
typedef intL gatherL;
#else
typedef float voxel_t;
typedef float2 voxel2_t;
typedef float4 voxel4_t;
typedef float8 voxel8_t;
typedef floatL gatherL;
#endif

#if defined(LAYOUT_CUBIC)
#define VOLUME_ARG __global const voxel8_t* restrict vol
#elif defined(LAYOUT_PAIR)
#define VOLUME_ARG __global const voxel2_t* restrict vol
#else
#define VOLUME_ARG __global const voxel_t* restrict vol
#endif

#define BRICK_CELLS (BRICK * BRICK * BRICK)

/* The on-slice fetch (ON_SLICES=1: fetch_cell_on_slice, march_on_slices) where it
 * applies: CPU and GPU builds of one integer-voxel channel in the linear layout, parallel
 * projection, no shading, skipping or instrumented counts (those keep the one fetch the
 * FPGA design has, whose access counts the FPGA model reads), and not alpha: its
 * transfer-function loads bound its loop, and the second loop cost more than the reads
 * saved (axis view, 512^2 of 64x512x512 on Zen 5: 34.4 vs 33.2 ms; MIP 13.1 vs 16.0). */
#if ON_SLICES && defined(LAYOUT_LINEAR) && !defined(VOXEL_TYPE_FLOAT32) && CHANNELS == 1 && \
    !SHADE && !SKIP && !PERSPECTIVE && !COUNT_ACCESS && !defined(MODE_ALPHA) && \
    !defined(INTEL_FPGA) && !defined(XILINX_FPGA)
#define LSCEM_ON_SLICES 1
#else
#define LSCEM_ON_SLICES 0
#endif

static inline floatL lerpL(floatL a, floatL b, floatL t) { return a * (1.0f - t) + b * t; }

/* Address, in cells, of cell (i, j, k) of the cubic-bricked layout. */
static inline uintL cubic_cell_index(uintL i, uintL j, uintL k, uint nbx, uint nby)
{
    uintL brick = ((k / BRICK) * nby + (j / BRICK)) * nbx + (i / BRICK);
    uintL inner = ((k % BRICK) * BRICK + (j % BRICK)) * BRICK + (i % BRICK);
    return brick * BRICK_CELLS + inner;
}

/* Words of voxel_t one sample reads (the instrumented build's unit). */
#if defined(LAYOUT_CUBIC)
#define WORDS_PER_SAMPLE 8   /* one wide read of eight voxel_t */
#define READS_PER_SAMPLE 1
#elif defined(LAYOUT_PAIR)
#define WORDS_PER_SAMPLE 8   /* two reads of two entries (four voxel_t) */
#define READS_PER_SAMPLE 2
#elif PAIR_READS && !defined(VOXEL_TYPE_FLOAT32)
#define WORDS_PER_SAMPLE 8   /* four reads of two voxel_t */
#define READS_PER_SAMPLE 4
#else
#define WORDS_PER_SAMPLE 8   /* eight narrow reads */
#define READS_PER_SAMPLE 8
#endif

/* The cell of each lane's position and the offsets inside it. */
typedef struct {
    intL i, j, k;
    floatL fx, fy, fz;
} cellL;

/*
 * The cells at positions q of the buffer of f->nx, f->ny, f->nz voxels.  Positions are
 * clamped to the buffer's box first, so rounding can never read outside it.  Fixed
 * point: the cell index is the integer part, the offset the fraction, exact in float32
 * (FIX_BITS <= 20 bits); the upper face (x = nx - 1) is cell nx - 2 at offset 1.
 */
static inline cellL locate(mpos3L q, const frame_t* f)
{
    cellL c;
#if defined(MARCH_FIXED)
    intL x = LCLAMP(q.x, (intL)(0), (intL)((f->nx - 1) << FIX_BITS));
    intL y = LCLAMP(q.y, (intL)(0), (intL)((f->ny - 1) << FIX_BITS));
    intL z = LCLAMP(q.z, (intL)(0), (intL)((f->nz - 1) << FIX_BITS));
    c.i = LMIN(x >> FIX_BITS, (intL)(f->nx - 2));
    c.j = LMIN(y >> FIX_BITS, (intL)(f->ny - 2));
    c.k = LMIN(z >> FIX_BITS, (intL)(f->nz - 2));
    c.fx = cvt_floatL(x - (c.i << FIX_BITS)) * (1.0f / FIX_ONE);
    c.fy = cvt_floatL(y - (c.j << FIX_BITS)) * (1.0f / FIX_ONE);
    c.fz = cvt_floatL(z - (c.k << FIX_BITS)) * (1.0f / FIX_ONE);
#else
    floatL x = LCLAMP(q.x, 0.0f, (float)(f->nx - 1));     /* LCLAMP, LMIN: lanes.h */
    floatL y = LCLAMP(q.y, 0.0f, (float)(f->ny - 1));
    floatL z = LCLAMP(q.z, 0.0f, (float)(f->nz - 1));
    /* (intL) on the scalar: Oclgrind 21.10 reads the scalar of an integer
     * min(vector, scalar) lane-wise, out of bounds (the vector form means the same) */
    c.i = LMIN(cvt_intL(x), (intL)(f->nx - 2));
    c.j = LMIN(cvt_intL(y), (intL)(f->ny - 2));
    c.k = LMIN(cvt_intL(z), (intL)(f->nz - 2));
    c.fx = x - cvt_floatL(c.i);
    c.fy = y - cvt_floatL(c.j);
    c.fz = z - cvt_floatL(c.k);
#endif
    return c;
}

#if defined(LAYOUT_LINEAR) && PAIR_READS && !defined(VOXEL_TYPE_FLOAT32)
/* PAIR_READS: two x-neighbours in one word, read through a type aligned like one voxel
 * (slice_corners says why); first voxel in the low bits on a little-endian device. */
#if !defined(__ENDIAN_LITTLE__)
#error "PAIR_READS=1 assumes a little-endian device; build with PAIR_READS=0"
#endif
#if defined(VOXEL_TYPE_UINT8)
typedef ushort __attribute__((aligned(1))) pair_t;
#define PAIR_MASK 0xffu
#define PAIR_SHIFT 8u
#else
typedef uint __attribute__((aligned(2))) pair_t;
#define PAIR_MASK 0xffffu
#define PAIR_SHIFT 16u
#endif
#define PAIR_WORD(p) (*(__global const pair_t*)(p))
#endif

/* The bilinear value of one slice's four corners (x, x+1 of rows j, j+1): the first two
 * of the trilinear interpolation's three steps, which every fetch shares. */
static inline floatL slice_bilinear(gatherL g0, gatherL g1, gatherL g2, gatherL g3, cellL c)
{
    floatL c0 = lerpL(cvt_floatL(g0), cvt_floatL(g1), c.fx), c1 = lerpL(cvt_floatL(g2), cvt_floatL(g3), c.fx);
    return lerpL(c0, c1, c.fy);
}

#if defined(LAYOUT_LINEAR)
/*
 * Linear layout: the four corners g[0..3] (x, x+1 of rows j, j+1) of every lane's cell
 * in the slice that starts at p, voxel offsets b within it; rows sy voxels apart.  The
 * trilinear fetch takes two slices (p = vol and vol + nx*ny), the on-slice fetch one.
 *
 * PAIR_READS (CPU builds, integer voxels): the two x-neighbours of a row are adjacent,
 * so one read of twice the voxel width gets both, packed (first voxel in the low bits on
 * a little-endian device): two reads per slice instead of four, split lane-wise
 * afterwards.  The pair starts at any x, so the wide word is read through a type
 * aligned like one voxel (pair_t): a plain cast to uint/ushort would be a misaligned
 * access, undefined behaviour in OpenCL C (Oclgrind reports it, tests/test_oclgrind.py).
 * On x86 it is one unaligned load either way.  vload2 says the same thing but PoCL 3.0
 * turns it into two narrow loads: 2.2-2.5x slower MIP on the 512^2 oblique bench.
 *
 * GATHER=1 (lanes.h): each row's pairs (uint16; uint8 pairs are 16 bits, a gather would
 * read past them) or each corner (float32) of the packet in one gather.  The rows'
 * offsets go into the gathers' scalar base addresses, not into the index vectors: three
 * vector registers and adds fewer in the trilinear loop, which spilled two loop
 * constants to the stack otherwise (MIP 35.4 vs 38.2 ms, 512^2 oblique, Zen 5).
 */
static inline void slice_corners(__global const voxel_t* p, intL b, int sy, gatherL* g)
{
#if PAIR_READS && !defined(VOXEL_TYPE_FLOAT32)
    uintL w0, w1;
#if LANES_GATHER && defined(VOXEL_TYPE_UINT16)
    w0 = GATHER_U32(p, b, sizeof(voxel_t));
    w1 = GATHER_U32(p + sy, b, sizeof(voxel_t));
#else
    UNROLL
    for (int l = 0; l < LANES; l++) {
        __global const voxel_t* q = p + LI(b, l);
        LU(w0, l) = PAIR_WORD(q);
        LU(w1, l) = PAIR_WORD(q + sy);
    }
#endif
    g[0] = as_intL(w0 & PAIR_MASK); g[1] = as_intL(w0 >> PAIR_SHIFT);
    g[2] = as_intL(w1 & PAIR_MASK); g[3] = as_intL(w1 >> PAIR_SHIFT);
#elif LANES_GATHER && defined(VOXEL_TYPE_FLOAT32)
    g[0] = GATHER_F32(p, b);      g[1] = GATHER_F32(p + 1, b);
    g[2] = GATHER_F32(p + sy, b); g[3] = GATHER_F32(p + sy + 1, b);
#else
    UNROLL
    for (int l = 0; l < LANES; l++) {
        int o = LI(b, l);
#if defined(VOXEL_TYPE_FLOAT32)
        LF(g[0], l) = p[o];      LF(g[1], l) = p[o + 1];
        LF(g[2], l) = p[o + sy]; LF(g[3], l) = p[o + sy + 1];
#else
        LI(g[0], l) = (int)p[o];      LI(g[1], l) = (int)p[o + 1];
        LI(g[2], l) = (int)p[o + sy]; LI(g[3], l) = (int)p[o + sy + 1];
#endif
    }
#endif
}
#endif

/* The samples in cells c (the cubic layout has f->nbx, f->nby bricks along x, y). */
static inline floatL fetch_cell(VOLUME_ARG, cellL c, const frame_t* f)
{
    gatherL g0, g1, g2, g3, g4, g5, g6, g7;
#if defined(VOXEL_TYPE_FLOAT32)
#define PUT(g, v) LF(g, l) = (v)
#else
#define PUT(g, v) LI(g, l) = (int)(v)
#endif
#if defined(LAYOUT_CUBIC)
    uintL cell = cubic_cell_index(cvt_uintL(c.i), cvt_uintL(c.j), cvt_uintL(c.k),
                                  (uint)f->nbx, (uint)f->nby);
#if LANES_GATHER && GATHER_CELLS
    /* GATHER=1, GATHER_CELLS=1 (lanes.h): the cell's 32-bit words, word q of every lane
     * in one gather (index in 8-byte units, signed 32-bit: used where every cell's index
     * fits, else the per-lane loads; the test is uniform) */
    const int q8 = (int)(sizeof(voxel8_t) / 8);
    const ulong cells = (ulong)((f->nz - 2) / BRICK + 1) * (ulong)f->nby * (ulong)f->nbx * BRICK_CELLS;
    if (cells * q8 <= (ulong)INT_MAX) {
        __global const uint* wv = (__global const uint*)vol;
        intL x8 = as_intL(cell) * q8;
#if defined(VOXEL_TYPE_UINT8)
        uintL u0 = GATHER_U32(wv, x8, 8), u1 = GATHER_U32(wv + 1, x8, 8);
        g0 = as_intL(u0 & 0xffu); g1 = as_intL((u0 >> 8) & 0xffu);
        g2 = as_intL((u0 >> 16) & 0xffu); g3 = as_intL(u0 >> 24);
        g4 = as_intL(u1 & 0xffu); g5 = as_intL((u1 >> 8) & 0xffu);
        g6 = as_intL((u1 >> 16) & 0xffu); g7 = as_intL(u1 >> 24);
#elif defined(VOXEL_TYPE_UINT16)
        uintL u0 = GATHER_U32(wv, x8, 8), u1 = GATHER_U32(wv + 1, x8, 8);
        uintL u2 = GATHER_U32(wv + 2, x8, 8), u3 = GATHER_U32(wv + 3, x8, 8);
        g0 = as_intL(u0 & 0xffffu); g1 = as_intL(u0 >> 16);
        g2 = as_intL(u1 & 0xffffu); g3 = as_intL(u1 >> 16);
        g4 = as_intL(u2 & 0xffffu); g5 = as_intL(u2 >> 16);
        g6 = as_intL(u3 & 0xffffu); g7 = as_intL(u3 >> 16);
#else
        g0 = as_floatL(GATHER_U32(wv, x8, 8));     g1 = as_floatL(GATHER_U32(wv + 1, x8, 8));
        g2 = as_floatL(GATHER_U32(wv + 2, x8, 8)); g3 = as_floatL(GATHER_U32(wv + 3, x8, 8));
        g4 = as_floatL(GATHER_U32(wv + 4, x8, 8)); g5 = as_floatL(GATHER_U32(wv + 5, x8, 8));
        g6 = as_floatL(GATHER_U32(wv + 6, x8, 8)); g7 = as_floatL(GATHER_U32(wv + 7, x8, 8));
#endif
    } else
#endif
    {
    UNROLL
    for (int l = 0; l < LANES; l++) {
        voxel8_t w = vol[LU(cell, l)];
        PUT(g0, w.s0); PUT(g1, w.s1); PUT(g2, w.s2); PUT(g3, w.s3);
        PUT(g4, w.s4); PUT(g5, w.s5); PUT(g6, w.s6); PUT(g7, w.s7);
    }
    }
#elif defined(LAYOUT_PAIR)
    /* Two entries per read, aligned to one entry (see the header): row j of slices k and
     * k+1 from entry e, row j+1 from entry e + nx; the components go to the corners
     * dz*4 + dy*2 + dx that the linear and cubic layouts fill. */
#if defined(INTEL_FPGA) || defined(XILINX_FPGA)
#define PAIR_ROW(e) vload4(0, (__global const voxel_t*)(vol + (e)))
#else
    typedef voxel4_t __attribute__((aligned(2 * sizeof(voxel_t)))) pair4_t;
#define PAIR_ROW(e) (*(__global const pair4_t*)(vol + (e)))
#endif
    const uint sy = (uint)f->nx;
    uintL e = (cvt_uintL(c.k) * (uint)f->ny + cvt_uintL(c.j)) * sy + cvt_uintL(c.i);
#if LANES_GATHER && GATHER_CELLS
    /* GATHER=1, GATHER_CELLS=1 (lanes.h): the two rows' 32-bit words, word q of every
     * lane in one gather: uint8, one word per row (both entries); uint16, two (one entry
     * each); float32, four (one voxel each).  Index in entries, signed 32-bit: used where
     * every entry's index fits, else the per-lane reads (the test is uniform). */
    const ulong entries = (ulong)(f->nz - 1) * (ulong)f->ny * (ulong)f->nx;
    if (entries <= (ulong)INT_MAX) {
        const intL ea = as_intL(e);     /* row j + 1 from the base vol + sy: no vector add */
#if defined(VOXEL_TYPE_UINT8)
        uintL a = GATHER_U32(vol, ea, 2), b = GATHER_U32(vol + sy, ea, 2);
        g0 = as_intL(a & 0xffu); g4 = as_intL((a >> 8) & 0xffu);
        g1 = as_intL((a >> 16) & 0xffu); g5 = as_intL(a >> 24);
        g2 = as_intL(b & 0xffu); g6 = as_intL((b >> 8) & 0xffu);
        g3 = as_intL((b >> 16) & 0xffu); g7 = as_intL(b >> 24);
#elif defined(VOXEL_TYPE_UINT16)
        uintL a0 = GATHER_U32(vol, ea, 4), a1 = GATHER_U32(vol + 1, ea, 4);
        uintL b0 = GATHER_U32(vol + sy, ea, 4), b1 = GATHER_U32(vol + sy + 1, ea, 4);
        g0 = as_intL(a0 & 0xffffu); g4 = as_intL(a0 >> 16);
        g1 = as_intL(a1 & 0xffffu); g5 = as_intL(a1 >> 16);
        g2 = as_intL(b0 & 0xffffu); g6 = as_intL(b0 >> 16);
        g3 = as_intL(b1 & 0xffffu); g7 = as_intL(b1 >> 16);
#else
        __global const uint* wv = (__global const uint*)vol;
        g0 = as_floatL(GATHER_U32(wv, ea, 8));     g4 = as_floatL(GATHER_U32(wv + 1, ea, 8));
        g1 = as_floatL(GATHER_U32(wv + 2, ea, 8)); g5 = as_floatL(GATHER_U32(wv + 3, ea, 8));
        __global const uint* wb = (__global const uint*)(vol + sy);     /* row j + 1 */
        g2 = as_floatL(GATHER_U32(wb, ea, 8));     g6 = as_floatL(GATHER_U32(wb + 1, ea, 8));
        g3 = as_floatL(GATHER_U32(wb + 2, ea, 8)); g7 = as_floatL(GATHER_U32(wb + 3, ea, 8));
#endif
    } else
#endif
    {
    UNROLL
    for (int l = 0; l < LANES; l++) {
        voxel4_t a = PAIR_ROW(LU(e, l)), b = PAIR_ROW(LU(e, l) + sy);
        PUT(g0, a.s0); PUT(g4, a.s1); PUT(g1, a.s2); PUT(g5, a.s3);
        PUT(g2, b.s0); PUT(g6, b.s1); PUT(g3, b.s2); PUT(g7, b.s3);
    }
    }
#undef PAIR_ROW
#else
    /* linear: slices k and k + 1 (slice_corners) */
    const int sy = f->nx, sz = f->nx * f->ny;
    const intL b = (c.k * f->ny + c.j) * f->nx + c.i;
    gatherL lo[4], hi[4];
    slice_corners(vol, b, sy, lo);
    slice_corners(vol + sz, b, sy, hi);
    g0 = lo[0]; g1 = lo[1]; g2 = lo[2]; g3 = lo[3];
    g4 = hi[0]; g5 = hi[1]; g6 = hi[2]; g7 = hi[3];
#endif
#undef PUT
    return lerpL(slice_bilinear(g0, g1, g2, g3, c), slice_bilinear(g4, g5, g6, g7, c), c.fz);
}

#if LSCEM_ON_SLICES
/*
 * The samples in cells c whose offset c.fz is 0 or 1 in every lane (the caller knows:
 * march_on_slices, march.h): the bilinear sample of slice k + fz alone, four corners
 * of the eight, half the reads.  The same value bit for bit: the trilinear result is
 * lerp(A, B, fz) of the two slices' bilinear values A and B, and with fz = 0 or 1 the
 * weights form a(1-t) + bt gives A or B exactly (finite, non-negative corners: integer
 * voxel types only), from the same corners by the same operations.
 */
static inline floatL fetch_cell_on_slice(VOLUME_ARG, cellL c, const frame_t* f)
{
    const intL k = c.k + LSEL((intL)(0), (intL)(1), c.fz > 0.5f);
    gatherL g[4];
    slice_corners(vol, (k * f->ny + c.j) * f->nx + c.i, f->nx, g);
    return slice_bilinear(g[0], g[1], g[2], g[3], c);
}
#endif

static inline floatL fetch_sample(VOLUME_ARG, mpos3L q, const frame_t* f)
{
    return fetch_cell(vol, locate(q, f), f);
}

#endif /* LSCEM_SAMPLE_H */
