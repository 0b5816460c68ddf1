/*
 * frame.h -- the one kernel-argument struct: a frame's geometry and compositing
 * parameters, shared by every kernel and stage.
 *
 * Declared here once.  The host (host/frame.py) reads the field list below, builds the
 * matching NumPy dtype with pyopencl.tools.match_dtype_to_c_struct (which asks the
 * device for the offsets of the declaration it generates from that dtype) and checks
 * it against the offsets the device reports for this very declaration (a probe kernel
 * that includes this header and prints sizeof and offsetof of every field parsed).
 * Every group of four fields is 16 bytes, so the layout has no padding under the
 * OpenCL C alignment rules on any device.
 *
 * Passed as a pointer to global memory, not by value: the Intel FPGA SDK does not take
 * struct-typed kernel arguments ("convert structure arguments to a pointer to a
 * structure in global memory", Programming Guide A.1.2).  Each kernel copies it into
 * private registers once, before its loops.
 *
 * Positions are in index space of the whole volume (ray.h); the volume buffer may hold
 * only a part of it (nz slices starting at global slice z0: an MPI rank's slab).
 *
 *   field              meaning
 *   p00, du, dv        sample 0 of pixel (px, py) is p00 + px*du + py*dv (x, y, z, 0)
 *   dstep              one step along the ray (max-norm `step` voxels; x, y, z, 0)
 *   cp                 (lo, scale, threshold, ert) of the mode (composite.h)
 *   nx, ny, nz, z0     the buffer's voxels along x, y, z; global z of its slice 0
 *   width, height      the image
 *   lo_open            the lower z bound is open (a slab continuing one that ended there)
 *   acc                accumulation: 0 renders afresh (prev unread), 1 continues each ray
 *                      from prev (the slab lies behind), 2 composites the slab over prev
 *   z_lo, z_hi         global z range of the samples this render takes
 *   dt                 micrometres between samples along the ray
 *   nbx, nby           cubic layout: bricks along x and y
 *   sbx, sby, sbz      SKIP=1: blocks of the skip table along x, y, z (skip.h)
 *   nplanes            clip planes in use, 0 .. CLIP_PLANES (plane0 .. plane<nplanes-1>)
 *   clip_box           1: only samples inside clip_lo <= p <= clip_hi (x, y, z) are taken
 *   clip_lo, clip_hi   the clip box, index space (x, y, z, 0)
 *   plane0 .. plane5   clip planes (a, b, c, e), index space: samples with
 *                      a x + b y + c z >= e are taken (ray.h, clip_range)
 *   spacing            µm per index step along x, y, z (perspective rays' lengths, the
 *                      gradient's differences)
 *   light              SHADE=1: unit vector towards the eye, µm space (x, y, z; parallel
 *                      rays: perspective rays take theirs from their step); w: the
 *                      gradient-opacity scale (0: off)
 *   phong              SHADE=1: (ambient, diffuse, specular, shininess) (shade.h)
 *
 * PERSPECTIVE=1 reads the geometry differently: every ray comes from the eye, p00, and
 * pixel (px, py) looks along dstep + px*du + py*dv (index space), scaled per ray to dt
 * µm per step D (ray.h, ray_dir); its sample 0 is p00 + n_eye*D, n_eye
 * steps from the eye (a whole number, the same for every ray, short of the volume), so
 * positions stay small and sample n is (n_eye + n)*dt µm from the eye.
 *
 * -D parameters read: none.
 */
#ifndef LSCEM_FRAME_H
#define LSCEM_FRAME_H

/* FRAME_FIELDS_BEGIN (host/frame.py parses the fields between these markers) */
typedef struct {
    float4 p00, du, dv, dstep;
    float4 cp;
    int nx, ny, nz, z0;
    int width, height, lo_open, acc;
    float z_lo, z_hi, dt, n_eye;
    int nbx, nby, sbx, sby;
    int sbz, nplanes, clip_box, pad3;
    float4 clip_lo, clip_hi;
    float4 plane0, plane1, plane2, plane3, plane4, plane5;
    float4 spacing;
    float4 light, phong;
} frame_t;
/* FRAME_FIELDS_END */

/* Clip planes frame_t holds: the fields plane0 .. plane<CLIP_PLANES-1> (the host counts
 * them in the declaration above; this checks the two agree). */
#define CLIP_PLANES 6

static inline float4 frame_plane(const frame_t* f, int i)
{
    switch (i) {
    case 0: return f->plane0;
    case 1: return f->plane1;
    case 2: return f->plane2;
    case 3: return f->plane3;
    case 4: return f->plane4;
    default: return f->plane5;
    }
}

/* The frame as kernels take it: FRAME_ARG in the parameter list, then
 * `const frame_t f = *frame;` at the top. */
#define FRAME_ARG __global const frame_t* restrict frame

#endif /* LSCEM_FRAME_H */
