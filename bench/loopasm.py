"""The ray-marching loop as a CPU compiler builds it, for an instruction set you name.

``python -m lscem.bench.loopasm [--march haswell skylake-avx512] [--lanes 8 16]
[--mode mip alpha]`` compiles ``raycast_ndrange.cl`` with the build options lscem uses
on this device (the pocl preset; LANES and the mode as given) through clang as an
OpenCL C compiler for ``-march=CPU``, finds the innermost loop that holds the volume
gathers, and prints per build: its instructions, the instructions per sample (loop
instructions / LANES), stack spills and reloads inside it (clang's ``Spill``/``Reload``
asm comments), gathers, and the cycles per sample llvm-mca predicts for that CPU.

Why: the emulation build's packet width (LANES) must suit the CPU, and the machine at
hand has one instruction set; this shows what another would get without running there.
With AVX-512 (32 zmm registers) a 16-lane packet is one register per value; with AVX2
(16 ymm) it is two, the loop more than doubles and spills (LLVM 14, MIP: 309
instructions and 35 spills for 16 samples on haswell, 111 and 4 for 8).  llvm-mca's
scheduling models still predict 16 lanes at most 3 % slower per sample on AVX2, and
mostly faster (MIP: haswell 0.88x, skylake 1.03x, znver2 0.64x the cycles of 8 lanes;
alpha 0.85x, 0.88x, 0.57x): the two halves' independent chains hide the gathers'
latency, so the pocl preset keeps LANES=16 there; hardware has the
last word (``lscem bench --full``'s codegen rows on the machine at hand).  A static
count, not a timing: PoCL compiles each work-group with its own passes around this code,
so absolute counts differ a little from the loop PoCL runs (``objdump`` of PoCL's
kernel cache shows that one: 98 instructions for the MIP loop on this AVX-512 Xeon, here
92), but the ratios between ISAs and widths are what the compiler does to the same
source.

Needs ``clang`` and the LLVM tools of the same version beside it (``llvm-link``,
``opt``, ``llc``; ``llvm-mca`` for the cycle column): any of clang, clang-14 ..
clang-18 on PATH (Debian: ``apt-get install clang-14 llvm-14``); LLVM 14 is what the
PoCL 3.0 wheel uses.
"""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

__all__ = ["LoopStats", "loop_body", "hot_loop", "mca_cycles", "compile_kernel", "find_clang", "main"]

_LABEL = re.compile(r"^(\.LBB\d+_\d+):")
_JUMP = re.compile(r"^\s+j\w+\s+(\.LBB\d+_\d+)")
_GATHER = re.compile(r"^\s+vp?gather\w*\s")


@dataclass
class LoopStats:
    instructions: int
    spills: int
    reloads: int
    gathers: int

    def per_sample(self, lanes: int) -> float:
        return self.instructions / lanes


def _is_instruction(line: str) -> bool:
    s = line.strip()
    return bool(s) and line[0] in " \t" and not s.startswith(("#", ".")) and not s.endswith(":")


def loop_body(asm: str) -> list[str]:
    """The instructions of the smallest loop (a label and a backward jump to it) that
    contains every gather of the function.  ValueError when the code has no gather or no
    loop around them."""
    lines = asm.split("\n")
    gathers = [i for i, ln in enumerate(lines) if _GATHER.match(ln)]
    if not gathers:
        raise ValueError("no gather instruction in the code (built without GATHER=1 or "
                         "for an ISA without gathers?)")
    labels = {m.group(1): i for i, ln in enumerate(lines) if (m := _LABEL.match(ln))}
    best = None
    for j, ln in enumerate(lines):
        m = _JUMP.match(ln)
        if m and m.group(1) in labels:
            i = labels[m.group(1)]
            if i <= gathers[0] and j >= gathers[-1] and (best is None or j - i < best[1] - best[0]):
                best = (i, j)
    if best is None:
        raise ValueError("no loop encloses the gathers")
    return [ln for ln in lines[best[0]: best[1] + 1] if _is_instruction(ln)]


def hot_loop(asm: str) -> LoopStats:
    """:func:`loop_body`'s instruction, spill, reload and gather counts."""
    body = loop_body(asm)
    return LoopStats(instructions=len(body),
                     spills=sum("Spill" in ln for ln in body),
                     reloads=sum("Reload" in ln for ln in body),
                     gathers=sum(bool(_GATHER.match(ln)) for ln in body))


def mca_cycles(body: list[str], mcpu: str, clang: str | None = None,
               iterations: int = 200) -> float | None:
    """Cycles per loop iteration that ``llvm-mca -mcpu=mcpu`` predicts for ``body`` in
    steady state (its Total Cycles / iterations: ports, latencies and the out-of-order
    window of its scheduling model; control flow inside the loop ignored), or None
    without llvm-mca."""
    try:
        mca = _tool("llvm-mca", clang or find_clang() or "clang")
    except FileNotFoundError:
        return None
    p = subprocess.run([mca, f"-mcpu={mcpu}", f"-iterations={iterations}"],
                       input="\n".join(body) + "\n", capture_output=True, text=True)
    m = re.search(r"Total Cycles:\s+(\d+)", p.stdout)
    if p.returncode or not m:
        raise RuntimeError(f"llvm-mca -mcpu={mcpu} failed:\n{p.stderr[-2000:]}")
    return int(m.group(1)) / iterations


def find_clang() -> str | None:
    for name in ("clang", "clang-14", "clang-15", "clang-16", "clang-17", "clang-18"):
        path = shutil.which(name)
        if path:
            return path
    return None


def _conversions() -> str:
    """OpenCL C definitions of the vector conversions the kernels call (convert_T<n>,
    default rounding), as __builtin_convertvector: what a kernel library compiled for the
    same CPU inlines them to (sitofp/fptosi/...).  Without them the conversions stay calls
    (clang has no OpenCL library) and the vectors spill around every call."""
    out = []
    for n in (2, 4, 8, 16):
        for dst in ("int", "uint", "float"):
            for src in ("int", "uint", "float"):
                if src != dst:
                    out.append(f"{dst}{n} __attribute__((overloadable)) convert_{dst}{n}"
                               f"({src}{n} x) {{ return __builtin_convertvector(x, {dst}{n}); }}")
    return "\n".join(out) + "\n"


def _tool(name: str, clang: str) -> str:
    """llvm-link / opt / llc of the same LLVM as ``clang`` (clang-14 -> llvm-link-14)."""
    m = re.search(r"clang(-\d+)?$", clang)
    suffix = m.group(1) or "" if m else ""
    for cand in (name + suffix, name):
        path = shutil.which(cand)
        if path:
            return path
    raise FileNotFoundError(f"no {name}{suffix} on PATH (the LLVM tools beside {clang})")


def compile_kernel(march: str, lanes: int, mode: str = "mip", dtype: str = "uint16",
                   clang: str | None = None, **overrides) -> str:
    """Assembly of raycast_ndrange.cl for ``-march=march`` with lscem's build options for
    ``mode`` and ``dtype`` (this device's preset, GATHER=1, ON_SLICES=0) and
    ``LANES=lanes``: clang to LLVM bitcode, linked with the conversions
    (:func:`_conversions`), ``opt -O3``,
    ``llc -O3 -mcpu=march``, as PoCL links its kernel library before optimising."""
    import numpy as np

    from lscem.render import Renderer
    from lscem.runtime import kernel_dir

    clang = clang or find_clang()
    if clang is None:
        raise FileNotFoundError("no clang on PATH (apt-get install clang, or clang-14)")
    # ON_SLICES=0: the one loop of a frame whose samples are off slices (the oblique
    # views this studies; the axis view's build adds the one-slice loop, sample.h)
    r = Renderer(LANES=lanes, GATHER=1, **{"ON_SLICES": 0, **overrides})
    values = r.params_for(mode, np.dtype(dtype))
    defines = [o for o in r.rt.options(values) if o.startswith("-D")]
    front = [clang, "-x", "cl", "-cl-std=CL1.2", "-target", "x86_64-unknown-linux-gnu",
             f"-march={march}", "-O2", "-Xclang", "-finclude-default-header", "-Wno-psabi",
             "-emit-llvm", "-c"]

    def run(cmd):
        p = subprocess.run(cmd, capture_output=True, text=True)
        if p.returncode:
            raise RuntimeError(f"{' '.join(cmd)} failed:\n{p.stderr[-3000:]}")

    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        (d / "conv.cl").write_text(_conversions())
        run(front + ["-I", str(kernel_dir() / "include"), "-o", str(d / "k.bc"),
                     str(kernel_dir() / "raycast_ndrange.cl"), *defines])
        run(front + ["-o", str(d / "conv.bc"), str(d / "conv.cl")])
        run([_tool("llvm-link", clang), "-o", str(d / "l.bc"), str(d / "k.bc"), str(d / "conv.bc")])
        run([_tool("opt", clang), "-O3", "-o", str(d / "o.bc"), str(d / "l.bc")])
        run([_tool("llc", clang), "-O3", f"-mcpu={march}", "-o", str(d / "k.s"), str(d / "o.bc")])
        return (d / "k.s").read_text()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m lscem.bench.loopasm", description=__doc__.split("\n\n")[0])
    ap.add_argument("--march", nargs="+", default=["haswell", "skylake-avx512"])
    ap.add_argument("--lanes", nargs="+", type=int, default=[8, 16])
    ap.add_argument("--mode", nargs="+", default=["mip", "alpha"])
    ap.add_argument("--dtype", default="uint16")
    a = ap.parse_args(argv)
    print("| mode | -march | LANES | loop instructions | per sample | spills | reloads | gathers "
          "| llvm-mca cycles per sample |")
    print("|---|---|---|---|---|---|---|---|---|")
    for mode in a.mode:
        for march in a.march:
            for lanes in a.lanes:
                try:
                    asm = compile_kernel(march, lanes, mode, a.dtype)
                    st = hot_loop(asm)
                    cyc = mca_cycles(loop_body(asm), march)
                except (ValueError, RuntimeError, FileNotFoundError) as e:
                    print(f"{march} LANES={lanes} {mode}: {e}", file=sys.stderr)
                    return 1
                mca = "–" if cyc is None else f"{cyc / lanes:.2f}"
                print(f"| {mode} | {march} | {lanes} | {st.instructions} | {st.per_sample(lanes):.1f} "
                      f"| {st.spills} | {st.reloads} | {st.gathers} | {mca} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
