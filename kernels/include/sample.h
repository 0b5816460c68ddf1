/*
 * sample.h -- trilinear sample fetch, shared by every kernel variant.
 *
 * Two layouts (-DLAYOUT_LINEAR or -DLAYOUT_CUBIC) of one volume of voxel_t
 * (-DVOXEL_TYPE_UINT8 / _UINT16 / _FLOAT32):
 *
 *   linear   vol[(k * ny + j) * nx + i]: the plain z, y, x array.  A sample reads the
 *            eight corners of its cell with eight narrow loads from three rows in two
 *            slices: on an FPGA, eight bursts to DDR.
 *   cubic    one cell per voxel of the (nz-1)(ny-1)(nx-1) cell grid, holding the cell's
 *            2x2x2 corner neighbourhood contiguously (corner c = dz*4 + dy*2 + dx), so one
 *            wide load (uchar8: 8 bytes, ushort8: 16 bytes, float8: 32 bytes) yields all
 *            eight corners.  Cells are grouped in bricks of BRICK^3; bricks are stored
 *            x-fastest, and cells inside a brick x-fastest too.  The address is computed
 *            arithmetically, with BRICK a power of two so that / and % are shifts and
 *            masks: cheaper in logic than the thesis renderer's three per-axis lookup
 *            tables, which cost block RAM and three extra reads per sample.  The price is
 *            memory: about 8x the raw volume (plus padding to whole bricks).
 *
 * Positions are clamped to the box of the buffer, so rounding in the march can never
 * read outside it; the cell index is clamped to n-2 so the upper face interpolates with
 * weight 1 on its own voxels.
 */
#ifndef LSCEM_SAMPLE_H
#define LSCEM_SAMPLE_H

#if defined(VOXEL_TYPE_UINT8)
typedef uchar voxel_t;
typedef uchar8 voxel8_t;
#elif defined(VOXEL_TYPE_UINT16)
typedef ushort voxel_t;
typedef ushort8 voxel8_t;
#else
typedef float voxel_t;
typedef float8 voxel8_t;
#endif

#if defined(LAYOUT_CUBIC)
#define VOLUME_ARG __global const voxel8_t* restrict vol
#else
#define VOLUME_ARG __global const voxel_t* restrict vol
#endif

#define BRICK_CELLS (BRICK * BRICK * BRICK)

/* Weights form: exact at both ends (t = 0 gives a, t = 1 gives b), unlike a + t*(b-a),
 * so a sample on the buffer's upper face returns that face's voxel exactly. */
inline float lerp1(float a, float b, float t) { return a * (1.0f - t) + b * t; }

/* Trilinear interpolation of the eight corners c (corner index dz*4 + dy*2 + dx). */
inline float trilinear8(float8 c, float fx, float fy, float fz)
{
    float c00 = lerp1(c.s0, c.s1, fx), c01 = lerp1(c.s2, c.s3, fx);
    float c10 = lerp1(c.s4, c.s5, fx), c11 = lerp1(c.s6, c.s7, fx);
    return lerp1(lerp1(c00, c01, fy), lerp1(c10, c11, fy), fz);
}

/* Address, in cells, of cell (i, j, k) of the cubic-bricked layout. */
inline size_t cubic_cell_index(uint i, uint j, uint k, uint nbx, uint nby)
{
    uint brick = ((k / BRICK) * nby + (j / BRICK)) * nbx + (i / BRICK);
    uint inner = ((k % BRICK) * BRICK + (j % BRICK)) * BRICK + (i % BRICK);
    return (size_t)brick * BRICK_CELLS + inner;
}

/*
 * The sample at local index-space position p (z relative to the buffer's first slice).
 * vd = (nx, ny, nz of the buffer, unused); nb = bricks along x and y (cubic only).
 */
inline float fetch_sample(VOLUME_ARG, float4 p, int4 vd, int2 nb)
{
    float x = clamp(p.x, 0.0f, (float)(vd.x - 1));
    float y = clamp(p.y, 0.0f, (float)(vd.y - 1));
    float z = clamp(p.z, 0.0f, (float)(vd.z - 1));
    int i = min((int)x, vd.x - 2), j = min((int)y, vd.y - 2), k = min((int)z, vd.z - 2);
    float fx = x - (float)i, fy = y - (float)j, fz = z - (float)k;
#if defined(LAYOUT_CUBIC)
    float8 c = convert_float8(vol[cubic_cell_index(i, j, k, nb.x, nb.y)]);
#else
    size_t sx = 1, sy = (size_t)vd.x, sz = (size_t)vd.x * vd.y;
    size_t b = (size_t)k * sz + (size_t)j * sy + (size_t)i;
    float8 c = (float8)((float)vol[b], (float)vol[b + sx],
                        (float)vol[b + sy], (float)vol[b + sy + sx],
                        (float)vol[b + sz], (float)vol[b + sz + sx],
                        (float)vol[b + sz + sy], (float)vol[b + sz + sy + sx]);
#endif
    return trilinear8(c, fx, fy, fz);
}

#endif /* LSCEM_SAMPLE_H */
