"""bench/loopasm.py: the hot-loop finder on hand-written assembly (independent of any
compiler), and, where clang and the LLVM tools are installed, on the real kernel."""

from __future__ import annotations

import shutil

import pytest

from lscem.bench import loopasm

ASM = """\
kernel:
\tmovl\t$0, %eax
.LBB0_1:                                # outer loop
\tvmovaps\t%zmm0, 64(%rsp)                 # 64-byte Spill
.LBB0_2:                                # inner loop
\tvpgatherdd\t(%r13,%zmm1,2), %zmm2 {%k1}
\tvmovaps\t64(%rsp), %zmm3                 # 64-byte Reload
\tvpgatherdd\t(%r13,%zmm3,2), %zmm4 {%k1}
\t# a comment line
\t.p2align\t4
\tincl\t%ebx
\tcmpl\t%r15d, %ebx
\tjl\t.LBB0_2
\tjmp\t.LBB0_1
\tretq
"""


def test_the_smallest_loop_around_the_gathers():
    st = loopasm.hot_loop(ASM)
    # inner loop: two gathers, the reload, incl, cmpl, jl (not the outer loop's spill,
    # not comments or directives)
    assert (st.instructions, st.gathers, st.spills, st.reloads) == (6, 2, 0, 1)
    assert st.per_sample(2) == 3.0


def test_code_without_gathers_or_loop_is_an_error():
    with pytest.raises(ValueError, match="no gather"):
        loopasm.hot_loop("f:\n\tretq\n")
    with pytest.raises(ValueError, match="no loop"):
        loopasm.hot_loop("f:\n\tvpgatherdd\t(%r13,%zmm1,2), %zmm2 {%k1}\n\tretq\n")


def test_the_conversions_cover_every_pair():
    text = loopasm._conversions()
    assert "float16 __attribute__((overloadable)) convert_float16(int16 x)" in text
    assert "convert_int8(float8 x)" in text and "convert_uint16(int16 x)" in text
    assert "convert_float8(float8" not in text


def _tools():
    clang = loopasm.find_clang()
    if clang is None:
        return None
    try:
        for t in ("llvm-link", "opt", "llc"):
            loopasm._tool(t, clang)
    except FileNotFoundError:
        return None
    return clang


@pytest.mark.skipif(_tools() is None, reason="needs clang with llvm-link, opt and llc")
def test_the_kernel_loop():
    """The AVX-512 MIP loop of the uint16 linear build gathers its four corner pairs
    once per 16 lanes; for AVX2 the 16-lane packet is two halves: eight gathers."""
    wide = loopasm.hot_loop(loopasm.compile_kernel("skylake-avx512", 16, "mip"))
    narrow = loopasm.hot_loop(loopasm.compile_kernel("haswell", 16, "mip"))
    assert wide.gathers == 4 and narrow.gathers == 8
    assert wide.instructions < narrow.instructions
    if shutil.which("llvm-mca") or shutil.which("llvm-mca-14"):
        body = loopasm.loop_body(loopasm.compile_kernel("skylake-avx512", 16, "mip"))
        assert loopasm.mca_cycles(body, "skylake-avx512") > 0
