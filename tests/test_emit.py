"""`lscem emit`: self-contained vendor sources that build with no options.

The Intel source is built on Intel's FPGA emulator exactly as written (no options, no
include path), saved as a binary beside the sidecar emit wrote, loaded with
`Renderer(binary=...)` and its image compared with PoCL's NDRange render at the same
parameters (the same tolerance as tests/test_fpga_emulator.py: 1e-5 of the value range).
Both targets' sources parse with clang (vendor stubs only).  Skips where the emulator or
clang is absent."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys

import numpy as np
import pyopencl as cl
import pytest

import lscem
from lscem import emit as emit_mod
from lscem import params
from lscem.runtime import NoDeviceError, Runtime, kernel_dir

from conftest import smooth_volume

CLANG = shutil.which("clang")


def test_emitted_source_is_self_contained(tmp_path):
    files = emit_mod.emit("intel", tmp_path / "i", mode="alpha", dtype="uint8", NUM_CU=2)
    names = {f.name for f in files}
    assert names == {"raycast_pipeline.cl", "raycast_pipeline.aocx.json", "build.sh", "README.md"}
    src = (tmp_path / "i" / "raycast_pipeline.cl").read_text()
    assert not re.search(r'^\s*#\s*include', src, re.M)
    for opt in params.build_options(params.resolve("stratix10", MODE="alpha",
                                                   VOXEL_TYPE="uint8", NUM_CU=2, PAIR_READS=0)):
        name, _, val = opt[2:].partition("=")
        assert re.search(rf"^#define {name}\b(?: {val})?$" if val else rf"^#define {name}$",
                         src, re.M), opt
    side = json.loads((tmp_path / "i" / "raycast_pipeline.aocx.json").read_text())
    assert side["target"] == "INTEL_FPGA" and side["params"]["MODE"] == "alpha"
    assert side["params"]["NUM_CU"] == 2
    sh = (tmp_path / "i" / "build.sh").read_text()
    assert "aoc -board=" in sh and "aoc -march=emulator" in sh


def test_emitted_vitis_build_lines(tmp_path):
    emit_mod.emit("xilinx", tmp_path / "x")
    values = params.resolve("alveo-u280")
    sh = (tmp_path / "x" / "build.sh").read_text()
    cfg = (tmp_path / "x" / "link.cfg").read_text()
    kernels = [f"{s}_{c}" for s in ("ray_setup", "sample_fetch", "composite", "write_out")
               for c in range(values["NUM_CU"])]
    for k in kernels:
        assert f"-k {k} " in sh and f"--max_memory_ports {k} " in sh
        assert f"nk={k}:1:{k}" in cfg
    assert "--platform" in sh and "v++ -l" in sh and "--config link.cfg" in sh
    # every replica's volume on its own group of HBM pseudo-channels
    banks = re.findall(r"sample_fetch_\d+\.vol:HBM\[(\d+):(\d+)\]", cfg)
    assert len(banks) == values["NUM_CU"] and len({b for b in banks}) == values["NUM_CU"]


def test_bad_requests_are_named(tmp_path):
    with pytest.raises(emit_mod.EmitError, match="16..32768"):
        emit_mod.emit("xilinx", tmp_path / "x", CHANNEL_DEPTH=8)
    with pytest.raises(emit_mod.EmitError, match="unknown target"):
        emit_mod.emit("altera", tmp_path / "y")
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(emit_mod.EmitError, match="not a folder"):
        emit_mod.emit("intel", f)
    r = subprocess.run([sys.executable, "-m", "lscem.cli", "emit", "--target", "intel",
                        "--param", "BRICK=3", "-o", str(tmp_path / "z")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "BRICK=3" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.skipif(CLANG is None, reason="clang not installed (apt-get install clang)")
@pytest.mark.parametrize("target,define", [("intel", "INTEL_FPGA"), ("xilinx", "XILINX_FPGA")])
@pytest.mark.parametrize("mode,layout", [("mip", "cubic"), ("alpha", "cubic"), ("mip", "pair")])
def test_emitted_sources_parse_with_clang(tmp_path, target, define, mode, layout):
    emit_mod.emit(target, tmp_path, mode=mode, layout=layout)
    assert f"#define LAYOUT_{layout.upper()}" in (tmp_path / "raycast_pipeline.cl").read_text()
    cmd = [CLANG, "-cl-std=CL2.0", "-Xclang", "-finclude-default-header", "-fsyntax-only",
           # the headers' helpers now stand in the main file, where clang reports the
           # ones this mode does not use
           "-target", "spir64", "-Wall", "-Wno-unused-function", f"-D{define}", "-include",
           str(kernel_dir() / "check" / "vendor_stubs.h"), str(tmp_path / "raycast_pipeline.cl")]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    allowed = r"unknown attribute '(max_global_work_dim|depth|xcl_reqd_pipe_depth|xcl_pipeline_loop)' ignored|unknown pragma ignored|unknown OpenCL extension 'cl_intel_channels'"
    bad = [ln for ln in r.stderr.splitlines() if re.search(r"(warning|error):", ln)
           and not re.search(allowed, ln)]
    assert r.returncode == 0 and not bad, "\n".join(bad) or r.stderr


def test_emitted_intel_source_builds_and_renders_on_the_emulator(tmp_path, runtime):
    try:
        emu = Runtime("FPGA Emulation")
    except NoDeviceError as e:
        pytest.skip(f"Intel's FPGA emulator is not available: pip install 'lscem[intel]' ({e})")
    # a preset the emulator runs quickly, every parameter in the file
    emit_mod.emit("intel", tmp_path, preset="intel-fpga-emu", mode="mip", NUM_CU=2)
    src = (tmp_path / "raycast_pipeline.cl").read_text()
    with emu.build_log_filter():
        prg = cl.Program(emu.context, src).build()          # no options at all
    names = set(prg.get_info(cl.program_info.KERNEL_NAMES).split(";"))
    assert {"ray_setup_0", "ray_setup_1", "write_out_1"} <= names
    (tmp_path / "raycast_pipeline.aocx").write_bytes(
        bytes(prg.get_info(cl.program_info.BINARIES)[0]))
    r = lscem.Renderer(runtime=emu, binary=tmp_path / "raycast_pipeline.aocx")
    assert r.strategy.name == "device-pipeline" and r.binary is not None
    vol = lscem.Volume(smooth_volume((9, 37, 45), np.uint16, seed=3), (2.0, 0.7, 0.6))
    view = lscem.View(rotate=(30, 20, 0), size=(43, 29))
    got = r.render(vol, view, "mip")
    ref = lscem.Renderer(runtime=runtime, layout="cubic", MARCH="fixed").render(vol, view, "mip")
    assert np.max(np.abs(got.image - ref.image)) / 4095 <= 1e-5
    assert got.samples == ref.samples
