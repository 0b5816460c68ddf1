/*
 * vendor_stubs.h -- lets a plain OpenCL 2.0 front end (clang -cl-std=CL2.0) parse the
 * INTEL_FPGA and XILINX_FPGA paths of the kernels, for an offline syntax check where no
 * vendor compiler is installed (tests/test_fpga_syntax.py).  It is never used in a
 * real build: Intel channels and Vitis program-scope pipes are vendor extensions that
 * clang does not know, so they are mapped here to program-scope variables of the same
 * type, and the read/write builtins to plain assignments.  What the check proves: the
 * vendor paths are well-formed C with the right types; what it cannot: vendor
 * semantics (channel depth, II), which need aoc or v++.
 */
#if defined(INTEL_FPGA)
#define channel __global
#define read_channel_intel(ch) (ch)
#define write_channel_intel(ch, v) ((ch) = (v))
#elif defined(XILINX_FPGA)
#define pipe __global
#define read_pipe_block(p, ptr) (*(ptr) = (p))
#define write_pipe_block(p, ptr) ((p) = *(ptr))
#endif
