/*
 * params.h -- re-checks every build parameter that host/params.py declares.
 *
 * The Python table is the single declaration (default, help, constraint) and renders the
 * -D options; this header repeats only the constraints, so a build driven by a vendor
 * SDK's command line fails here, with the parameter's name, rather than deep inside a
 * kernel.  No default is given here on purpose: a missing -D is an error.
 */
#ifndef LSCEM_PARAMS_H
#define LSCEM_PARAMS_H

/* VOXEL_TYPE: exactly one of the flags. */
#if defined(VOXEL_TYPE_UINT8) + defined(VOXEL_TYPE_UINT16) + defined(VOXEL_TYPE_FLOAT32) != 1
#error "exactly one of -DVOXEL_TYPE_UINT8, -DVOXEL_TYPE_UINT16, -DVOXEL_TYPE_FLOAT32 is required"
#endif

/* LAYOUT */
#if defined(LAYOUT_LINEAR) + defined(LAYOUT_PAIR) + defined(LAYOUT_CUBIC) != 1
#error "exactly one of -DLAYOUT_LINEAR, -DLAYOUT_PAIR, -DLAYOUT_CUBIC is required"
#endif

/* MARCH */
#if defined(MARCH_FLOAT) + defined(MARCH_FIXED) != 1
#error "exactly one of -DMARCH_FLOAT, -DMARCH_FIXED is required"
#endif

#ifndef FIX_BITS
#error "FIX_BITS (fractional bits of the fixed-point march) is required"
#elif FIX_BITS < 8 || FIX_BITS > 20
#error "FIX_BITS must be in 8..20"
#endif

#ifndef PERSPECTIVE
#error "PERSPECTIVE (0: parallel rays, 1: perspective) is required"
#elif PERSPECTIVE != 0 && PERSPECTIVE != 1
#error "PERSPECTIVE must be 0 or 1"
#endif

#ifndef SHADE
#error "SHADE (0: unshaded, 1: gradient shading) is required"
#elif SHADE != 0 && SHADE != 1
#error "SHADE must be 0 or 1"
#endif

/* MODE */
#if defined(MODE_MIP) + defined(MODE_MINIP) + defined(MODE_AVERAGE) + defined(MODE_NEAREST) + defined(MODE_ALPHA) != 1
#error "exactly one of -DMODE_MIP, -DMODE_MINIP, -DMODE_AVERAGE, -DMODE_NEAREST, -DMODE_ALPHA is required"
#endif

#ifndef BRICK
#error "BRICK (cells per brick edge) is required"
#elif BRICK < 1 || BRICK > 64 || (BRICK & (BRICK - 1)) != 0
#error "BRICK must be a power of two in 1..64"
#endif

#ifndef TF_SIZE
#error "TF_SIZE (transfer function entries) is required"
#elif TF_SIZE < 2 || TF_SIZE > 4096
#error "TF_SIZE must be in 2..4096"
#endif

#ifndef CHANNELS
#error "CHANNELS (channels of the volume, interleaved) is required"
#elif CHANNELS < 1 || CHANNELS > 4
#error "CHANNELS must be in 1..4"
#elif CHANNELS > 1 && PARTIAL_PLANAR
#error "PARTIAL_PLANAR=1 takes CHANNELS=1: the planar image is the one-channel accumulator's"
#elif CHANNELS > 1 && SHADE
#error "SHADE=1 takes CHANNELS=1: per-channel gradients are not built"
#elif CHANNELS > 1 && SKIP
#error "SKIP=1 takes CHANNELS=1: the block table keys one channel"
#endif

#ifndef LANES
#error "LANES (rays per packet) is required"
#elif LANES != 1 && LANES != 2 && LANES != 4 && LANES != 8 && LANES != 16
#error "LANES must be 1, 2, 4, 8 or 16"
#endif

#ifndef NUM_CU
#error "NUM_CU (compute units per pipeline stage) is required"
#elif NUM_CU < 1 || NUM_CU > 16
#error "NUM_CU must be in 1..16"
#endif

#ifndef CHANNEL_DEPTH
#error "CHANNEL_DEPTH is required"
#elif CHANNEL_DEPTH < 1 || CHANNEL_DEPTH > 32768 || (CHANNEL_DEPTH & (CHANNEL_DEPTH - 1)) != 0
#error "CHANNEL_DEPTH must be a power of two in 1..32768"
#endif

#if !defined(WG_X) || !defined(WG_Y)
#error "WG_X and WG_Y (NDRange work-group shape) are required"
#elif WG_X < 1 || WG_X > 256 || WG_Y < 1 || WG_Y > 256
#error "WG_X and WG_Y must be in 1..256"
#endif

#ifndef SKIP
#error "SKIP (0 or 1: empty-space skipping) is required"
#elif SKIP != 0 && SKIP != 1
#error "SKIP must be 0 or 1"
#endif

#ifndef SKIP_BLOCK
#error "SKIP_BLOCK (cells per skip-table block edge) is required"
#elif SKIP_BLOCK < 2 || SKIP_BLOCK > 64 || (SKIP_BLOCK & (SKIP_BLOCK - 1)) != 0
#error "SKIP_BLOCK must be a power of two in 2..64"
#endif

#ifndef PARTIAL_PLANAR
#error "PARTIAL_PLANAR (0: float4 per pixel, 1: the accumulator's four planes) is required"
#elif PARTIAL_PLANAR != 0 && PARTIAL_PLANAR != 1
#error "PARTIAL_PLANAR must be 0 or 1"
#endif

#ifndef GATHER_TF
#error "GATHER_TF (0 or 1: alpha's table by gathers where GATHER=1) is required"
#elif GATHER_TF != 0 && GATHER_TF != 1
#error "GATHER_TF must be 0 or 1"
#endif

#ifndef ON_SLICES
#error "ON_SLICES (0 or 1: one slice's corners for samples on slices, sample.h) is required"
#elif ON_SLICES != 0 && ON_SLICES != 1
#error "ON_SLICES must be 0 or 1"
#endif

#ifndef GATHER_CELLS
#error "GATHER_CELLS (0 or 1: pair entries and cubic cells by gathers where GATHER=1) is required"
#elif GATHER_CELLS != 0 && GATHER_CELLS != 1
#error "GATHER_CELLS must be 0 or 1"
#endif

#ifndef PAIR_READS
#error "PAIR_READS (0 or 1) is required"
#elif PAIR_READS != 0 && PAIR_READS != 1
#error "PAIR_READS must be 0 or 1"
#elif PAIR_READS && (defined(INTEL_FPGA) || defined(XILINX_FPGA))
#error "PAIR_READS=1 is for CPU builds (misaligned reads); FPGA builds take 0"
#endif

#ifndef INLINE_BUILTINS
#error "INLINE_BUILTINS (0 or 1: compiler built-ins for the library's lane-wise functions) is required"
#elif INLINE_BUILTINS != 0 && INLINE_BUILTINS != 1
#error "INLINE_BUILTINS must be 0 or 1"
#endif

#ifndef GATHER
#error "GATHER (0 or 1) is required"
#elif GATHER != 0 && GATHER != 1
#error "GATHER must be 0 or 1"
#elif GATHER && (defined(INTEL_FPGA) || defined(XILINX_FPGA))
#error "GATHER=1 is for CPU builds (x86 gathers); FPGA builds take 0"
#endif

#ifndef COUNT_ACCESS
#error "COUNT_ACCESS (0 or 1) is required"
#elif COUNT_ACCESS != 0 && COUNT_ACCESS != 1
#error "COUNT_ACCESS must be 0 or 1"
#endif

/* Statements of the instrumented build only (COUNT_ACCESS=1). */
#if COUNT_ACCESS
#define COUNTED(...) __VA_ARGS__
#else
#define COUNTED(...)
#endif

#endif /* LSCEM_PARAMS_H */
