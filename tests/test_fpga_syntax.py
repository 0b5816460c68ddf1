"""Offline checks of the vendor paths: every .cl parses as OpenCL 2.0 with clang for
INTEL_FPGA, XILINX_FPGA and emulation, warning-free under -Wall.

No vendor compiler (aoc, v++) installs here, so the Intel channel and Vitis pipe
extensions are mapped to plain program-scope variables by kernels/check/vendor_stubs.h;
what is checked is that the vendor branches of target.h and every kernel are well-formed
with the right types.  Vendor attributes and pragmas unknown to clang are the only
diagnostics allowed (listed below).  Skips where clang is absent
(`apt-get install clang`)."""

from __future__ import annotations

import re
import shutil
import subprocess

import pytest

from lscem import params
from lscem.runtime import kernel_dir

CLANG = shutil.which("clang")
pytestmark = pytest.mark.skipif(CLANG is None, reason="clang not installed (apt-get install clang)")

# vendor syntax clang does not know, and only that
ALLOWED = [
    r"unknown attribute '(max_global_work_dim|depth|xcl_reqd_pipe_depth|xcl_pipeline_loop)' ignored",
    r"unknown pragma ignored",                       # Intel's #pragma ii
    r"unknown OpenCL extension 'cl_intel_channels'",
]


def _check(name, target, values):
    kd = kernel_dir()
    defs = [o for o in params.build_options(values)]
    cmd = [CLANG, "-cl-std=CL2.0", "-Xclang", "-finclude-default-header", "-fsyntax-only",
           "-target", "spir64", "-Wall"]
    if target != "emulation":
        cmd += [f"-D{target}", "-include", str(kd / "check" / "vendor_stubs.h")]
    cmd += defs + ["-I", str(kd / "include"), str(kd / name)]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    diags = [l for l in r.stderr.splitlines() if re.search(r"(warning|error):", l)]
    bad = [d for d in diags if not any(re.search(a, d) for a in ALLOWED)]
    assert r.returncode == 0 and not bad, "\n".join(bad) or r.stderr


@pytest.mark.parametrize("target", ["INTEL_FPGA", "XILINX_FPGA", "emulation"])
@pytest.mark.parametrize("name", sorted(p.name for p in kernel_dir().glob("*.cl")))
def test_vendor_paths_parse(name, target):
    preset = {"INTEL_FPGA": "stratix10", "XILINX_FPGA": "alveo-u280"}.get(target, "pocl")
    for mode in params.MODES:
        values = params.resolve(preset, MODE=mode, SKIP=1, COUNT_ACCESS=0)
        _check(name, target, values)
    _check(name, target, params.resolve(preset, LAYOUT="linear", VOXEL_TYPE="uint8",
                                        COUNT_ACCESS=1, MARCH="float"))
    _check(name, target, params.resolve(preset, NUM_CU=1, LANES=1, MODE="alpha"))
    for vt in params.VOXEL_TYPES:          # the slice-pair layout's read of two entries
        _check(name, target, params.resolve(preset, LAYOUT="pair", VOXEL_TYPE=vt,
                                            COUNT_ACCESS=1, SHADE=1, MODE="alpha"))


@pytest.mark.parametrize("depth,ok", [(8, False), (16, True), (32768, True)])
def test_vitis_pipe_depths_are_checked(depth, ok):
    values = params.resolve("alveo-u280", CHANNEL_DEPTH=depth)
    if ok:
        _check("raycast_pipeline.cl", "XILINX_FPGA", values)
        params.validate_for_target(values, "XILINX_FPGA")
    else:
        with pytest.raises(AssertionError, match="Vitis pipe depths"):
            _check("raycast_pipeline.cl", "XILINX_FPGA", values)
        with pytest.raises(params.ParamError, match="16..32768"):
            params.validate_for_target(values, "XILINX_FPGA")
