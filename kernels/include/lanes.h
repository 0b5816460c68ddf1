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
#define as_uintL as_uint
#define as_floatL as_float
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
#define as_uintL LSCEM_CAT(as_uint, LANES)
#define as_floatL LSCEM_CAT(as_float, LANES)
#define LF(v, l) (((float*)&(v))[l])
#define LI(v, l) (((int*)&(v))[l])
#define LU(v, l) (((uint*)&(v))[l])
/* any(m), inlined where PoCL 3.0 calls any() out of line (see LSEL below):
 * lanes_any_, after the gathers */
#define ANY(m) lanes_any_(m)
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

/*
 * Lane-wise select, min, max and clamp written as operators, for the per-sample code
 * (locate, fetch, comp_step, skipping):
 *
 *   LSEL(a, b, m)        select(a, b, m): b where mask m is set (masks as above)
 *   LMIN(a, b), LMAX     min, max (integers; floats without NaN)
 *   LCLAMP(x, lo, hi)    clamp as PoCL computes it: (x > lo ? x : lo), then (< hi ? : hi)
 *
 * Why not the builtins: PoCL 3.0 (the pip wheel, LLVM 14) calls its builtin library
 * out of line on AVX-512 Xeons.  The library is compiled for skylake-avx512, the kernel
 * for the host CPU (rocketlake here), whose LLVM 14 feature list lacks CLWB; LLVM
 * inlines no callee whose target features are not a subset of the caller's, so each
 * select/min/clamp is a call, and every call spills the live vector registers (all
 * caller-saved).  Measured: 9 calls per sample in the MIP loop, 1.33x the throughput
 * without them.  The operators give the same bits (a vector ?: is select()); arguments
 * may be evaluated twice, so pass expressions without side effects.
 */
#define LSEL(a, b, m) ((m) ? (b) : (a))
#define LMIN(a, b) ((a) < (b) ? (a) : (b))
#define LMAX(a, b) ((a) > (b) ? (a) : (b))
#define LCLAMP(x, lo, hi) LMIN(LMAX((x), (lo)), (hi))

/*
 * Gathers (GATHER=1, CPU builds): a packet's LANES 32-bit words in one instruction, where
 * the device compiler is a clang for x86 with AVX2 (8 lanes: one vpgatherdd of ymm; 16 lanes:
 * two) or AVX-512F (16 lanes: one of zmm).  LLVM 14 does not form gathers from the
 * per-lane loads (it emits a load and an insert per lane), and OpenCL C has no gather,
 * so they are clang's x86 builtins, the ones <immintrin.h> wraps.  Elsewhere (another
 * ISA, Oclgrind's SPIR, LANES 1..4, GATHER=0) LANES_GATHER is 0 and callers keep their
 * per-lane loads.  The words are read as they are: every address must be valid for all
 * four bytes, as the per-lane load it replaces.
 *
 *   GATHER_U32(p, idx, es)    uintL: lane l the uint at byte address p + es * idx[l]
 *                             (es 1, 2, 4 or 8, a constant; p a __global pointer)
 *   GATHER_F32(p, idx)        floatL: lane l p[idx[l]], p a __global or __constant
 *                             float pointer
 */
#if GATHER && defined(__has_builtin)
#if __has_builtin(__builtin_ia32_gatherd_d256) && defined(__AVX2__)
#define LANES_HAVE_GATHER_AVX2 1
#endif
#if __has_builtin(__builtin_ia32_gathersiv16si) && defined(__AVX512F__)
#define LANES_HAVE_GATHER_AVX512 1
#endif
#endif
#if defined(LANES_HAVE_GATHER_AVX512) && LANES == 16
#define LANES_GATHER 1
#define GATHER_U32(p, idx, es) as_uint16( \
    __builtin_ia32_gathersiv16si((int16)(0), (p), (idx), (ushort)0xffff, (es)))
#define GATHER_F32(p, idx) as_float16( \
    __builtin_ia32_gathersiv16sf((float16)(0.0f), (p), (idx), (ushort)0xffff, 4))
#elif defined(LANES_HAVE_GATHER_AVX2) && LANES == 8
#define LANES_GATHER 1
#define GATHER_U32(p, idx, es) as_uint8( \
    __builtin_ia32_gatherd_d256((int8)(0), (__global const int*)(p), (idx), (int8)(-1), (es)))
#define GATHER_F32(p, idx) as_float8( \
    __builtin_ia32_gatherd_ps256((float8)(0.0f), (p), (idx), (float8)(-1.0f), 4))
#elif defined(LANES_HAVE_GATHER_AVX2) && LANES == 16
#define LANES_GATHER 1
#define GATHER_U32(p, idx, es) (uint16)( \
    as_uint8(__builtin_ia32_gatherd_d256((int8)(0), (__global const int*)(p), (idx).lo, (int8)(-1), (es))), \
    as_uint8(__builtin_ia32_gatherd_d256((int8)(0), (__global const int*)(p), (idx).hi, (int8)(-1), (es))))
#define GATHER_F32(p, idx) (float16)( \
    as_float8(__builtin_ia32_gatherd_ps256((float8)(0.0f), (p), (idx).lo, (float8)(-1.0f), 4)), \
    as_float8(__builtin_ia32_gatherd_ps256((float8)(0.0f), (p), (idx).hi, (float8)(-1.0f), 4)))
#else
#define LANES_GATHER 0
#endif

/* any(m) for ANY: with GATHER=1 on x86 the lanes' sign bits as a bit mask (AVX-512DQ
 * vpmovd2m, AVX2 vmovmskps), else the lanes or-ed into one int whose sign is the
 * answer.  (Folding by .lo/.hi halves instead compiles to a 25-instruction shuffle chain
 * with LLVM 14, and Oclgrind 21.10 reports a branch on it as uninitialised.) */
#if LANES > 1
static inline int lanes_any_(intL m)
{
#if LANES_GATHER && LANES == 16 && defined(LANES_HAVE_GATHER_AVX512) && defined(__AVX512DQ__)
    return __builtin_ia32_cvtd2mask512(m) != 0;
#elif LANES_GATHER && LANES == 8
    return __builtin_ia32_movmskps256(as_float8(m)) != 0;
#elif LANES_GATHER && LANES == 16 && !defined(LANES_HAVE_GATHER_AVX512)
    return (__builtin_ia32_movmskps256(as_float8(m.lo)) | __builtin_ia32_movmskps256(as_float8(m.hi))) != 0;
#else
    int r = LI(m, 0);
    UNROLL
    for (int l = 1; l < LANES; l++)
        r |= LI(m, l);
    return r < 0;                  /* any(): the most significant bit of some lane */
#endif
}
#endif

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
        m = LMIN(m, LI(v, l));
    return m;
}

static inline int lanes_max(intL v)
{
    int m = LI(v, 0);
    UNROLL
    for (int l = 1; l < LANES; l++)
        m = LMAX(m, LI(v, l));
    return m;
}

#endif /* LSCEM_LANES_H */
