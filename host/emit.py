"""Self-contained kernel sources for the vendor compilers (``lscem emit``).

A vendor flow (aoc, v++) compiles for hours, on another machine, from files: it should
need nothing of lscem but what :func:`emit` writes into one folder:

* ``raycast_pipeline.cl``: the FPGA design with every ``#include`` inlined (each header
  once, marked) and, at the top, the target define and every build parameter as a
  ``#define`` -- it builds with no options, and the parameters it was made with are in
  the file itself;
* ``raycast_pipeline.<aocx|xclbin>.json``: the sidecar of the binary to come
  (:mod:`lscem.binary`), so that ``lscem render --binary`` can load the result;
* ``build.sh``: the complete compiler lines -- ``aoc`` with the board (and the emulator
  build), or ``v++ -c`` per kernel with the platform and ``--max_memory_ports``, and the
  ``v++ -l`` link with its connectivity file ``link.cfg`` (one compute unit per
  replica kernel, each replica's volume on its own group of HBM pseudo-channels);
* ``README.md``: what the folder holds and how it was made.

Board and platform names come from the FPGA model's targets (bench/model.py); they are
the names of one BSP and one platform release and must match what is installed.
"""

from __future__ import annotations

import re
from pathlib import Path

from ._version import __version__
from . import binary as _binary
from . import params as _params
from .runtime import kernel_dir

__all__ = ["TARGETS", "emit", "inline_source", "EmitError"]

#: --target -> (build define, default preset, binary suffix, model target)
TARGETS = {
    "intel": ("INTEL_FPGA", "stratix10", "aocx", "stratix10"),
    "xilinx": ("XILINX_FPGA", "alveo-u280", "xclbin", "alveo-u280"),
}

_INCLUDE = re.compile(r'^\s*#\s*include\s+"([^"]+)"\s*$')


class EmitError(ValueError):
    """An emit request that cannot be served (bad target, parameter or folder)."""


def inline_source(name: str, seen: set | None = None) -> str:
    """``kernels/name`` with its ``#include "..."`` lines replaced by the headers (each
    once; a header already inlined is left out)."""
    seen = set() if seen is None else seen
    kd = kernel_dir()
    path = kd / name if (kd / name).is_file() else kd / "include" / name
    out = []
    for line in path.read_text().splitlines():
        m = _INCLUDE.match(line)
        if not m:
            out.append(line)
            continue
        inc = m.group(1)
        if inc in seen:
            out.append(f"/* ({inc}: inlined above) */")
            continue
        seen.add(inc)
        out.append(f"/* ---------------------------------------- begin include/{inc} */")
        out.append(inline_source(inc, seen))
        out.append(f"/* ------------------------------------------ end include/{inc} */")
    return "\n".join(out)


def _defines(define: str, values: dict) -> list[str]:
    lines = [f"#ifndef {define}", f"#define {define} 1", "#endif"]
    for opt in _params.build_options(values):
        name, _, val = opt[2:].partition("=")
        lines.append(f"#define {name} {val}".rstrip())
    return lines


def _kernel_names(values: dict) -> list[str]:
    return [f"{s}_{c}" for s in ("ray_setup", "sample_fetch", "composite", "write_out")
            for c in range(values["NUM_CU"])]


def _build_script(target: str, values: dict, suffix: str, model_target) -> tuple[str, dict]:
    define = TARGETS[target][0]
    files = {}
    if target == "intel":
        board = model_target.aoc_board
        script = f"""#!/bin/sh
# Build the lscem FPGA design with the Intel FPGA SDK for OpenCL (aoc).
# -board: the board of the BSP installed ({model_target.board}); `aoc -list-boards`
# lists yours. The source defines {define} and every build parameter itself.
set -e
cd "$(dirname "$0")"
# the FPGA emulator build (minutes): run it with `lscem render --binary
# raycast_pipeline_emu.{suffix} --device "FPGA Emulation"` after copying the sidecar
aoc -march=emulator -v raycast_pipeline.cl -o raycast_pipeline_emu.{suffix}
# the hardware build (hours); the report is in raycast_pipeline/reports/report.html
aoc -board={board} -v -report raycast_pipeline.cl -o raycast_pipeline.{suffix}
"""
        return script, files
    platform = model_target.vitis_platform
    names = _kernel_names(values)
    ncu = values["NUM_CU"]
    hbm = 32 // max(ncu, 1)
    cfg = ["[connectivity]"]
    cfg += [f"nk={k}:1:{k}" for k in names]
    for c in range(ncu):
        lo, hi = c * hbm, (c + 1) * hbm - 1
        cfg.append(f"sp=sample_fetch_{c}.vol:HBM[{lo}:{hi}]")
        cfg.append(f"sp=sample_fetch_{c}.frame:HBM[{lo}]")
        for k in ("ray_setup", "composite"):
            cfg.append(f"sp={k}_{c}.frame:HBM[{lo}]")
            cfg.append(f"sp={k}_{c}.prev:HBM[{lo}]")
        cfg.append(f"sp=write_out_{c}.out:HBM[{lo}]")
    files["link.cfg"] = "\n".join(cfg) + "\n"
    compiles = "\n".join(
        f"v++ -c -t \"$TARGET\" --platform \"$PLATFORM\" --max_memory_ports {k} -k {k} "
        f"-o {k}.xo raycast_pipeline.cl" for k in names)
    objs = " ".join(f"{k}.xo" for k in names)
    script = f"""#!/bin/sh
# Build the lscem FPGA design with AMD-Xilinx Vitis (v++): one compile per replica
# kernel (each argument on its own AXI port: --max_memory_ports), then one link.
# PLATFORM: the platform installed ({model_target.board}); TARGET: hw, hw_emu or sw_emu.
# The source defines {define} and every build parameter itself.
set -e
cd "$(dirname "$0")"
PLATFORM=${{PLATFORM:-{platform}}}
TARGET=${{TARGET:-hw}}
{compiles}
v++ -l -t "$TARGET" --platform "$PLATFORM" --config link.cfg -o raycast_pipeline.{suffix} {objs}
"""
    return script, files


def emit(target: str, out_dir, *, preset: str | None = None, mode: str = "mip",
         dtype: str = "uint16", layout: str = "cubic", **overrides) -> list[Path]:
    """Write the self-contained sources, sidecar, build script and README for ``target``
    (``"intel"`` or ``"xilinx"``) into ``out_dir``; returns the files written."""
    from lscem.bench import model

    if target not in TARGETS:
        raise EmitError(f"unknown target {target!r}; choose from {', '.join(TARGETS)}")
    define, default_preset, suffix, model_name = TARGETS[target]
    preset = preset or default_preset
    try:
        values = _params.resolve(preset, MODE=mode, VOXEL_TYPE=dtype, LAYOUT=layout,
                                 PAIR_READS=0, **overrides)
        _params.validate_for_target(values, define)
    except _params.ParamError as e:
        raise EmitError(str(e)) from None
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise EmitError(f"{out} exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    head = [
        "/*",
        f" * raycast_pipeline.cl for {define}, written by lscem {__version__} (lscem emit",
        f" * --target {target} --preset {preset} --mode {mode} --dtype {dtype} --layout "
        f"{layout}).",
        " * Self-contained: every header of lscem/kernels inlined below, the target and every",
        " * build parameter defined here, so it builds with no options.  Kernels: "
        + ", ".join(_kernel_names(values)[:4]) + (", ..." if values["NUM_CU"] > 1 else "") + ".",
        " */",
    ]
    src = "\n".join(head + _defines(define, values) + ["", inline_source("raycast_pipeline.cl")]) + "\n"
    written = []
    cl_path = out / "raycast_pipeline.cl"
    cl_path.write_text(src)
    written.append(cl_path)
    written.append(_binary.write_sidecar(out / f"raycast_pipeline.{suffix}", variant="pipeline",
                                         values=values, target=define))
    script, extra = _build_script(target, values, suffix, model.TARGETS[model_name])
    sh = out / "build.sh"
    sh.write_text(script)
    sh.chmod(0o755)
    written.append(sh)
    for name, text in extra.items():
        (out / name).write_text(text)
        written.append(out / name)
    readme = out / "README.md"
    readme.write_text(
        f"# lscem FPGA design for {define}\n\n"
        f"Written by `lscem emit --target {target} --preset {preset} --mode {mode} --dtype "
        f"{dtype} --layout {layout}` (lscem {__version__}).\n\n"
        f"- `raycast_pipeline.cl`: the design, self-contained (builds with no options); "
        f"kernels {', '.join(_kernel_names(values))}.\n"
        f"- `build.sh`: the compiler lines ({'aoc' if target == 'intel' else 'v++'}).\n"
        f"- `raycast_pipeline.{suffix}.json`: the sidecar of the binary `build.sh` makes; keep "
        f"them together and run `lscem render --binary raycast_pipeline.{suffix} --device "
        f"\"<the board's platform>\"`.\n\n"
        "Build parameters:\n\n"
        + "\n".join(f"- `{k}` = `{v}`" for k, v in sorted(values.items())) + "\n")
    written.append(readme)
    return written
