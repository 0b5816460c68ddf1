/*
 * lanes.h -- ray packets: LANES neighbouring rays computed in lockstep.
 *
 * Every kernel variant processes rays in packets of LANES (a build parameter: 1, 2, 4,
 * 8 or 16) adjacent pixels of one image row.  On a CPU the packet is a SIMD vector
 * (float8 fills an AVX2 register); on an FPGA the same parameter becomes LANES parallel
 * sample pipelines behind one wide channel.  With LANES = 1 the types are plain
 * scalars, so the same source is the classic one-ray-per-iteration design.
 *
 *   floatL, intL, uintL        the lane types
 *   LF(v, l), LI(v, l), LU(...)   lane l of a vector (an lvalue)
 *   LANE_INDEX                 (0, 1, ..., LANES-1) as floatL
 *   ANY(mask)                  some lane of a comparison mask is true
 *   ALL_LANES                  the mask with every lane true
 *
 * Masks come from comparisons and are combined with &&, || and ! (component-wise on
 * vectors in OpenCL C), never with ~, so that scalar (1/0) and vector (-1/0) masks
 * behave alike under select().  LSCEM_CAT comes from target.h, included first.
 */
#ifndef LSCEM_LANES_H
#define LSCEM_LANES_H

#if LANES == 1
typedef float floatL;
typedef int intL;
typedef uint uintL;
#define cvt_floatL convert_float
#define cvt_intL convert_int
#define cvt_uintL convert_uint
#define cvt_intL_sat_rte convert_int_sat_rte
#define as_intL as_int
#define LF(v, l) (v)
#define LI(v, l) (v)
#define LU(v, l) (v)
#define LANE_INDEX 0.0f
#define ANY(m) ((m) != 0)
#else
typedef LSCEM_CAT(float, LANES) floatL;
typedef LSCEM_CAT(int, LANES) intL;
typedef LSCEM_CAT(uint, LANES) uintL;
#define cvt_floatL LSCEM_CAT(convert_float, LANES)
#define cvt_intL LSCEM_CAT(convert_int, LANES)
#define cvt_uintL LSCEM_CAT(convert_uint, LANES)
#define cvt_intL_sat_rte LSCEM_CAT(LSCEM_CAT(convert_int, LANES), _sat_rte)
#define as_intL LSCEM_CAT(as_int, LANES)
#define LF(v, l) (((float*)&(v))[l])
#define LI(v, l) (((int*)&(v))[l])
#define LU(v, l) (((uint*)&(v))[l])
#define ANY(m) any(m)
#if LANES == 2
#define LANE_INDEX ((floatL)(0, 1))
#elif LANES == 4
#define LANE_INDEX ((floatL)(0, 1, 2, 3))
#elif LANES == 8
#define LANE_INDEX ((floatL)(0, 1, 2, 3, 4, 5, 6, 7))
#elif LANES == 16
#define LANE_INDEX ((floatL)(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15))
#endif
#endif

#define ALL_LANES ((intL)(0) == (intL)(0))

/* Ints that pad four trailing ints of a struct of floatL fields to the struct's
 * alignment, sizeof(floatL): none up to LANES 4, 4 for LANES 8, 12 for LANES 16.  The
 * channel structs make this padding an explicit, zeroed field: a channel moves whole
 * structs, and uninitialised padding travelling with them is what a checker (Oclgrind's
 * uninitialised-value plugin) rightly reports. */
#if LANES == 8
#define LANES_TAIL_PAD 4
#elif LANES == 16
#define LANES_TAIL_PAD 12
#else
#define LANES_TAIL_PAD 0
#endif

/* Lane-wise minimum and maximum of an intL, as int. */
static inline int lanes_min(intL v)
{
    int m = LI(v, 0);
    UNROLL
    for (int l = 1; l < LANES; l++)
        m = min(m, LI(v, l));
    return m;
}

static inline int lanes_max(intL v)
{
    int m = LI(v, 0);
    UNROLL
    for (int l = 1; l < LANES; l++)
        m = max(m, LI(v, l));
    return m;
}

#endif /* LSCEM_LANES_H */
