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
 *   CU_ID()                which replica (compute unit) of a stage this is
 *   CHANNEL(type, name)    declare an inter-stage channel (file scope)
 *   CHAN_IN / CHAN_OUT     extra kernel parameters a channel needs (emulation only)
 *   CHAN_OPEN_READ/WRITE   per-invocation set-up of a channel end
 *   CHAN_READ(ch, var)     blocking read into the variable var
 *   CHAN_WRITE(ch, var)    blocking write of the variable var (an lvalue: Vitis pipes
 *                          take its address)
 *   CHAN_CLOSE_READ/WRITE  report the element count (emulation only)
 *   PIPELINE_LOOP          placed before a loop that must pipeline at II = 1
 *
 * Emulated channels.  On the CPU the stages of a pipeline run one after the other, so a
 * channel is a global buffer that holds a whole tile of the stream, one segment per
 * compute unit, plus an element count per compute unit.  Each end adds the number of
 * elements it moved to its own count buffer; the host checks after the frame that every
 * consumer read exactly what its producer wrote and that no segment overflowed (a write
 * past the capacity is dropped and counted, never stored out of bounds).  FIFO depth is
 * not exercised in emulation: the stage graph is kept acyclic so that a design cannot
 * depend on a FIFO being shallow or deep.  The hardware depth is CHANNEL_DEPTH.
 */
#ifndef LSCEM_TARGET_H
#define LSCEM_TARGET_H

#if defined(INTEL_FPGA) && defined(XILINX_FPGA)
#error "define at most one of INTEL_FPGA and XILINX_FPGA"
#endif

#pragma OPENCL FP_CONTRACT OFF

/* ------------------------------------------------------------------ Intel FPGA */
#if defined(INTEL_FPGA)
#pragma OPENCL EXTENSION cl_intel_channels : enable
#define TASK_KERNEL __attribute__((max_global_work_dim(0))) \
                    __attribute__((num_compute_units(NUM_CU)))
#define CU_ID() ((uint)get_compute_id(0))
#define CHANNEL(type, name) channel type name[NUM_CU] __attribute__((depth(CHANNEL_DEPTH)));
#define CHAN_IN(type, name)
#define CHAN_OUT(type, name)
#define CHAN_OPEN_READ(type, name)
#define CHAN_OPEN_WRITE(type, name)
#define CHAN_READ(name, var) ((var) = read_channel_intel(name[cu]))
#define CHAN_WRITE(name, var) write_channel_intel(name[cu], (var))
#define CHAN_CLOSE_READ(name)
#define CHAN_CLOSE_WRITE(name)
#define PIPELINE_LOOP _Pragma("ii 1")

/* ------------------------------------------------------------- AMD-Xilinx Vitis */
#elif defined(XILINX_FPGA)
/* Vitis has no arrays of pipes: replicate a stage by linking more compute units
 * (v++ --connectivity.nk) and build with NUM_CU=1. */
#if NUM_CU != 1
#error "XILINX_FPGA builds take NUM_CU=1; replicate with v++ --connectivity.nk"
#endif
#define TASK_KERNEL __attribute__((reqd_work_group_size(1, 1, 1)))
#define CU_ID() 0u
#define CHANNEL(type, name) pipe type name __attribute__((xcl_reqd_pipe_depth(CHANNEL_DEPTH)));
#define CHAN_IN(type, name)
#define CHAN_OUT(type, name)
#define CHAN_OPEN_READ(type, name)
#define CHAN_OPEN_WRITE(type, name)
#define CHAN_READ(name, var) read_pipe_block(name, &(var))
#define CHAN_WRITE(name, var) write_pipe_block(name, &(var))
#define CHAN_CLOSE_READ(name)
#define CHAN_CLOSE_WRITE(name)
#define PIPELINE_LOOP __attribute__((xcl_pipeline_loop(1)))

/* ------------------------------------------------------------------- emulation */
#else
#define TASK_KERNEL __attribute__((reqd_work_group_size(1, 1, 1)))
#define CU_ID() ((uint)get_global_id(0))
#define CHANNEL(type, name)
#define CHAN_IN(type, name) , __global const type* restrict name##_buf, \
                              __global uint* restrict name##_cnt, const uint name##_cap
#define CHAN_OUT(type, name) , __global type* restrict name##_buf, \
                               __global uint* restrict name##_cnt, const uint name##_cap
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
#endif

#endif /* LSCEM_TARGET_H */
