/*
 * builtins.h -- the lane-wise OpenCL built-ins the kernels use, as compiler built-ins
 * (emulation builds, INLINE_BUILTINS=1).
 *
 * Why.  The PoCL 3.0 wheel links a kernel library compiled for a generic CPU of the
 * host's class ("skylake-avx512" on an AVX-512 machine, with +clwb) into kernels compiled
 * for the host CPU itself (LLVM names this 2-core Xeon "rocketlake", which has no clwb).
 * LLVM inlines a function only into a caller that has every target feature the callee
 * was compiled with, so not one of the library's select, min, max, clamp, fmin, fmax,
 * floor, ceil, vload8 and vstore8 is inlined: raycast.so had 154 call instructions,
 * three calls to clamp and three to min per sample in locate(), and ray set-up was a
 * chain of calls (perf: 30 % of an accumulative update in the library's bodies, the
 * vectors spilled to the stack around every call).  Clang's __builtin_elementwise_*
 * built-ins and the vector ?: lower to single LLVM instructions, which need no
 * inlining.
 *
 * Same results: select(a, b, c) is c ? b : a (the masks are comparison results, all
 * ones or zero per lane, and scalars pick b where c != 0, as select does);
 * min/max/floor/ceil are exact operations; fmin/fmax and clamp of floats lower to
 * llvm.minnum/maxnum, the NaN-ignoring operations that fmin/fmax are, and clamp is
 * min(max(x, lo), hi) as OpenCL defines it.  A scalar bound is widened to the vector's
 * type first, as the built-ins' (gentype, sgentype) forms do.  The tests compare every
 * image with INLINE_BUILTINS=1 and 0 bit for bit.
 *
 * FPGA builds never include this: their compilers inline their own library.  A compiler
 * without these built-ins (clang < 14) keeps the library's functions.
 *
 * -D parameters read: INLINE_BUILTINS.
 */
#ifndef LSCEM_BUILTINS_H
#define LSCEM_BUILTINS_H

#if INLINE_BUILTINS && defined(__has_builtin)
#if __has_builtin(__builtin_elementwise_max) && __has_builtin(__builtin_elementwise_min) && \
    __has_builtin(__builtin_elementwise_floor) && __has_builtin(__builtin_elementwise_ceil)
#define LSCEM_INLINE_BUILTINS 1
#undef select
#undef min
#undef max
#undef fmin
#undef fmax
#undef clamp
#undef floor
#undef ceil
#define select(a, b, c) ((c) ? (b) : (a))
#define min(a, b) __builtin_elementwise_min((a), (__typeof__(a))(b))
#define max(a, b) __builtin_elementwise_max((a), (__typeof__(a))(b))
#define fmin(a, b) __builtin_elementwise_min((a), (__typeof__(a))(b))
#define fmax(a, b) __builtin_elementwise_max((a), (__typeof__(a))(b))
#define clamp(x, lo, hi) \
    __builtin_elementwise_min(__builtin_elementwise_max((x), (__typeof__(x))(lo)), (__typeof__(x))(hi))
#define floor(x) __builtin_elementwise_floor(x)
#define ceil(x) __builtin_elementwise_ceil(x)
#endif
#endif

#endif /* LSCEM_BUILTINS_H */
