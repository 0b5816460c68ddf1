/*
 * target.h -- the one portability header of lscem's kernels.
 *
 * Selected by -DINTEL_FPGA (Intel FPGA SDK for OpenCL / oneAPI OpenCL flow),
 * -DXILINX_FPGA (AMD-Xilinx Vitis) or neither (emulation: PoCL's CPU device, or any
 * OpenCL 1.2 device).  Everything vendor-specific that a kernel needs goes through the
 * macros below, so no vendor syntax reaches PoCL: PoCL rejects `channel` and `pipe`
 * outright and warns ("unknown attribute ignored") on vendor attributes, and the test
 * suite treats a compiler warning as an error.
 *
 *   TASK_KERNEL            attributes of a single work-item pipeline stage
 *   CHANNEL(type, name)    declare an inter-stage channel (file scope): NUM_CU of them,
 *                          one per compute unit
 *   CHAN_IN / CHAN_OUT     extra parameters a channel end needs (emulation only), and
 *   CHAN_PASS(name)        the matching arguments, to hand them on to a stage body
 *   CHAN_OPEN_READ/WRITE   per-invocation set-up of a channel end
 *   CHAN_READ(ch, var)     blocking read into the variable var
 *   CHAN_WRITE(ch, var)    blocking write of the variable var (an lvalue: Vitis pipes
 *                          take its address)
 *   CHAN_CLOSE_READ/WRITE  report the element count (emulation only)
 *   STAGE_KERNELS(s)       the kernels of stage s (see "Replicas")
 *   PIPELINE_LOOP          placed before a loop that must pipeline at II = 1 (only loops
 *                          whose loop-carried values are integer or compare-select: see
 *                          raycast_pipeline.loops.json for what each loop claims)
 *   UNROLL                 placed before a loop over the lanes of a packet (or another
 *                          short constant-trip loop): unrolled fully into LANES parallel
 *                          copies on an FPGA, vector code on a CPU
 *   STAGE_INLINE           the attributes of a stage's body: always inlined, so that each
 *                          replica's channel indices are literals
 *   LSCEM_EMULATION        defined when neither vendor is
 *
 * Replicas.  A stage is written once, as `static inline void s_body(const uint cu, ...)`
 * with its parameter list in the macro `s_PARAMS` and the matching argument list in
 * `s_ARGS`; STAGE_KERNELS(s) emits its kernels:
 *
 *   FPGA targets   NUM_CU task kernels s_0, s_1, ..., s_<NUM_CU-1>, kernel c calling
 *                  s_body with the literal c: every channel index and every share of
 *                  the packets is a compile-time constant.  (get_compute_id() and the
 *                  num_compute_units attribute would replicate one kernel, but the
 *                  Intel SDK allows get_compute_id() only in autorun kernels, which
 *                  take no arguments, and the emulator's compiler crashes on it.)
 *                  The host enqueues each replica once per frame, on a command queue
 *                  of its own, so that all stages run concurrently.
 *   emulation      one kernel s, launched as NUM_CU work-items: work-item c is
 *                  compute unit c.
 *
 * Emulated channels.  On the CPU the stages of a pipeline run one after the other, so a
 * channel is a global buffer that holds a whole tile of the stream, one segment per
 * compute unit, plus an element count per compute unit.  Each end adds the number of
 * elements it moved to its own count buffer; the host checks after the frame that every
 * consumer read exactly what its producer wrote and that no segment overflowed (a write
 * past the capacity is dropped and counted, never stored out of bounds).  FIFO depth is
 * not exercised in emulation: the stage graph is kept acyclic so that a design cannot
 * depend on a FIFO being shallow or deep (Intel's FPGA emulator, which has real FIFOs
 * of CHANNEL_DEPTH, is where depth is exercised).
 */
#ifndef LSCEM_TARGET_H
#define LSCEM_TARGET_H

#if defined(INTEL_FPGA) && defined(XILINX_FPGA)
#error "define at most one of INTEL_FPGA and XILINX_FPGA"
#endif

#pragma OPENCL FP_CONTRACT OFF

#define LSCEM_CAT_(a, b) a##b
#define LSCEM_CAT(a, b) LSCEM_CAT_(a, b)

/* ------------------------------------------------------------------ Intel FPGA */
#if defined(INTEL_FPGA)
#pragma OPENCL EXTENSION cl_intel_channels : enable
#define TASK_KERNEL __attribute__((max_global_work_dim(0)))
#define CHANNEL(type, name) channel type name[NUM_CU] __attribute__((depth(CHANNEL_DEPTH)));
#define CHAN_IN(type, name)
#define CHAN_OUT(type, name)
#define CHAN_PASS(name)
#define CHAN_OPEN_READ(type, name)
#define CHAN_OPEN_WRITE(type, name)
#define CHAN_READ(name, var) ((var) = read_channel_intel(name[cu]))
#define CHAN_WRITE(name, var) write_channel_intel(name[cu], (var))
#define CHAN_CLOSE_READ(name)
#define CHAN_CLOSE_WRITE(name)
#define PIPELINE_LOOP _Pragma("ii 1")
#define UNROLL _Pragma("unroll")

/* ------------------------------------------------------------- AMD-Xilinx Vitis */
#elif defined(XILINX_FPGA)
/* A Vitis pipe has exactly one producer and one consumer (UG1393) and there are no
 * arrays of pipes, so each replica gets pipes of its own, name_0 .. name_<NUM_CU-1>, and
 * a channel access picks its replica's pipe with a switch on cu, a literal once the
 * stage body is inlined into replica cu's kernel.  Pipe depths are powers of two in
 * 16..32768. */
#if CHANNEL_DEPTH < 16 || CHANNEL_DEPTH > 32768
#error "XILINX_FPGA builds take CHANNEL_DEPTH in 16..32768 (Vitis pipe depths)"
#endif
#define TASK_KERNEL __attribute__((reqd_work_group_size(1, 1, 1)))
#define PIPE_(type, name, c) pipe type name##_##c __attribute__((xcl_reqd_pipe_depth(CHANNEL_DEPTH)));
#define PIPES_1(t, n) PIPE_(t, n, 0)
#define PIPES_2(t, n) PIPES_1(t, n) PIPE_(t, n, 1)
#define PIPES_3(t, n) PIPES_2(t, n) PIPE_(t, n, 2)
#define PIPES_4(t, n) PIPES_3(t, n) PIPE_(t, n, 3)
#define PIPES_5(t, n) PIPES_4(t, n) PIPE_(t, n, 4)
#define PIPES_6(t, n) PIPES_5(t, n) PIPE_(t, n, 5)
#define PIPES_7(t, n) PIPES_6(t, n) PIPE_(t, n, 6)
#define PIPES_8(t, n) PIPES_7(t, n) PIPE_(t, n, 7)
#define PIPES_9(t, n) PIPES_8(t, n) PIPE_(t, n, 8)
#define PIPES_10(t, n) PIPES_9(t, n) PIPE_(t, n, 9)
#define PIPES_11(t, n) PIPES_10(t, n) PIPE_(t, n, 10)
#define PIPES_12(t, n) PIPES_11(t, n) PIPE_(t, n, 11)
#define PIPES_13(t, n) PIPES_12(t, n) PIPE_(t, n, 12)
#define PIPES_14(t, n) PIPES_13(t, n) PIPE_(t, n, 13)
#define PIPES_15(t, n) PIPES_14(t, n) PIPE_(t, n, 14)
#define PIPES_16(t, n) PIPES_15(t, n) PIPE_(t, n, 15)
#define PIPE_CASE_(op, name, var, c) case c: op(name##_##c, &(var)); break;
#define PIPE_CASES_1(o, n, v) PIPE_CASE_(o, n, v, 0)
#define PIPE_CASES_2(o, n, v) PIPE_CASES_1(o, n, v) PIPE_CASE_(o, n, v, 1)
#define PIPE_CASES_3(o, n, v) PIPE_CASES_2(o, n, v) PIPE_CASE_(o, n, v, 2)
#define PIPE_CASES_4(o, n, v) PIPE_CASES_3(o, n, v) PIPE_CASE_(o, n, v, 3)
#define PIPE_CASES_5(o, n, v) PIPE_CASES_4(o, n, v) PIPE_CASE_(o, n, v, 4)
#define PIPE_CASES_6(o, n, v) PIPE_CASES_5(o, n, v) PIPE_CASE_(o, n, v, 5)
#define PIPE_CASES_7(o, n, v) PIPE_CASES_6(o, n, v) PIPE_CASE_(o, n, v, 6)
#define PIPE_CASES_8(o, n, v) PIPE_CASES_7(o, n, v) PIPE_CASE_(o, n, v, 7)
#define PIPE_CASES_9(o, n, v) PIPE_CASES_8(o, n, v) PIPE_CASE_(o, n, v, 8)
#define PIPE_CASES_10(o, n, v) PIPE_CASES_9(o, n, v) PIPE_CASE_(o, n, v, 9)
#define PIPE_CASES_11(o, n, v) PIPE_CASES_10(o, n, v) PIPE_CASE_(o, n, v, 10)
#define PIPE_CASES_12(o, n, v) PIPE_CASES_11(o, n, v) PIPE_CASE_(o, n, v, 11)
#define PIPE_CASES_13(o, n, v) PIPE_CASES_12(o, n, v) PIPE_CASE_(o, n, v, 12)
#define PIPE_CASES_14(o, n, v) PIPE_CASES_13(o, n, v) PIPE_CASE_(o, n, v, 13)
#define PIPE_CASES_15(o, n, v) PIPE_CASES_14(o, n, v) PIPE_CASE_(o, n, v, 14)
#define PIPE_CASES_16(o, n, v) PIPE_CASES_15(o, n, v) PIPE_CASE_(o, n, v, 15)
#define PIPE_OP_(op, name, var) do { switch (cu) { LSCEM_CAT(PIPE_CASES_, NUM_CU)(op, name, var) } } while (0)
#define CHANNEL(type, name) LSCEM_CAT(PIPES_, NUM_CU)(type, name)
#define CHAN_IN(type, name)
#define CHAN_OUT(type, name)
#define CHAN_PASS(name)
#define CHAN_OPEN_READ(type, name)
#define CHAN_OPEN_WRITE(type, name)
#define CHAN_READ(name, var) PIPE_OP_(read_pipe_block, name, var)
#define CHAN_WRITE(name, var) PIPE_OP_(write_pipe_block, name, var)
#define CHAN_CLOSE_READ(name)
#define CHAN_CLOSE_WRITE(name)
#define PIPELINE_LOOP __attribute__((xcl_pipeline_loop(1)))
#define UNROLL __attribute__((opencl_unroll_hint))

/* ------------------------------------------------------------------- emulation */
#else
#define LSCEM_EMULATION 1
#define TASK_KERNEL __attribute__((reqd_work_group_size(1, 1, 1)))
#define CHANNEL(type, name)
#define CHAN_IN(type, name) , __global const type* restrict name##_buf, \
                              __global uint* restrict name##_cnt, const uint name##_cap
#define CHAN_OUT(type, name) , __global type* restrict name##_buf, \
                               __global uint* restrict name##_cnt, const uint name##_cap
#define CHAN_PASS(name) , name##_buf, name##_cnt, name##_cap
#define CHAN_OPEN_READ(type, name) \
    __global const type* restrict name##_seg = name##_buf + (size_t)cu * name##_cap; \
    uint name##_n = 0;
#define CHAN_OPEN_WRITE(type, name) \
    __global type* restrict name##_seg = name##_buf + (size_t)cu * name##_cap; \
    uint name##_n = 0;
/* A read past what was written returns element 0 and is caught by the count check. */
#define CHAN_READ(name, var) do { (var) = name##_seg[name##_n < name##_cap ? name##_n : 0u]; \
                                  name##_n++; } while (0)
#define CHAN_WRITE(name, var) do { if (name##_n < name##_cap) name##_seg[name##_n] = (var); \
                                   name##_n++; } while (0)
/* Slot cu: total moved; slot NUM_CU + cu: largest per-invocation count (overflow check). */
#define CHAN_CLOSE_READ(name) do { name##_cnt[cu] += name##_n; \
        name##_cnt[NUM_CU + cu] = max(name##_cnt[NUM_CU + cu], name##_n); } while (0)
#define CHAN_CLOSE_WRITE(name) CHAN_CLOSE_READ(name)
#define PIPELINE_LOOP
#define UNROLL _Pragma("unroll")
#endif

/* FPGA targets inline the stage bodies always (each replica's channel indices become
 * literals); emulation leaves it to the compiler (cu is a work-item id there, and
 * Oclgrind, which runs unoptimised code, cannot execute what forced inlining of restrict
 * parameters leaves behind: llvm.experimental.noalias.scope.decl). */
#if defined(LSCEM_EMULATION)
#define STAGE_INLINE static inline
#else
#define STAGE_INLINE static inline __attribute__((always_inline))
#endif

/* ------------------------------------------------------------------- replicas */
#if defined(LSCEM_EMULATION)
#define STAGE_KERNELS(s) \
    TASK_KERNEL __kernel void s(s##_PARAMS) { s##_body((uint)get_global_id(0), s##_ARGS); }
#else
#define REPLICA_(s, c) \
    TASK_KERNEL __kernel void s##_##c(s##_PARAMS) { s##_body(c##u, s##_ARGS); }
#define REPLICA(s, c) REPLICA_(s, c)
#define REPLICAS_1(s) REPLICA(s, 0)
#define REPLICAS_2(s) REPLICAS_1(s) REPLICA(s, 1)
#define REPLICAS_3(s) REPLICAS_2(s) REPLICA(s, 2)
#define REPLICAS_4(s) REPLICAS_3(s) REPLICA(s, 3)
#define REPLICAS_5(s) REPLICAS_4(s) REPLICA(s, 4)
#define REPLICAS_6(s) REPLICAS_5(s) REPLICA(s, 5)
#define REPLICAS_7(s) REPLICAS_6(s) REPLICA(s, 6)
#define REPLICAS_8(s) REPLICAS_7(s) REPLICA(s, 7)
#define REPLICAS_9(s) REPLICAS_8(s) REPLICA(s, 8)
#define REPLICAS_10(s) REPLICAS_9(s) REPLICA(s, 9)
#define REPLICAS_11(s) REPLICAS_10(s) REPLICA(s, 10)
#define REPLICAS_12(s) REPLICAS_11(s) REPLICA(s, 11)
#define REPLICAS_13(s) REPLICAS_12(s) REPLICA(s, 12)
#define REPLICAS_14(s) REPLICAS_13(s) REPLICA(s, 13)
#define REPLICAS_15(s) REPLICAS_14(s) REPLICA(s, 14)
#define REPLICAS_16(s) REPLICAS_15(s) REPLICA(s, 15)
#define STAGE_KERNELS(s) LSCEM_CAT(REPLICAS_, NUM_CU)(s)
#endif

/* Emulation builds: the library's lane-wise built-ins as compiler built-ins (builtins.h). */
#if defined(LSCEM_EMULATION)
#include "builtins.h"
#endif

#endif /* LSCEM_TARGET_H */
