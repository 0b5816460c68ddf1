"""Make Intel's OpenCL runtimes from PyPI visible to the ICD loader (``lscem[intel]``).

``pip install 'lscem[intel]'`` brings three wheels, pinned to the FPGA emulator's last
release (2025.0.5):

* ``intel-opencl-fpga-emu-rt``: Intel's FPGA emulator ("Intel(R) FPGA Emulation
  Platform for OpenCL(TM)", Intel FPGA SDK for OpenCL 20.3): channels are real FIFOs of
  their declared depth and every task kernel runs on a thread of its own, so the
  ``-DINTEL_FPGA`` design runs as it would on a board (:mod:`lscem.launch`);
* ``intel-opencl-rt``: Intel's CPU runtime ("Intel(R) OpenCL"), another CPU device;
* ``intel-cmplr-lib-rt``: the compiler runtime libraries both need.

They put their shared libraries in the environment's ``lib/`` folder, where no ICD
loader looks.  :func:`register` appends them to ``OCL_ICD_FILENAMES``, which the ICD
loaders (ocl-icd, bundled with pyopencl's wheels and shipped by Debian, and the Khronos
loader) read *in addition to* the vendors folder (``/etc/OpenCL/vendors``, or
``OCL_ICD_VENDORS`` where set).  So nothing else disappears: Debian's
``pocl-opencl-icd``, the PoCL that pyopencl's wheel bundles, a board's own runtime
registered by its BSP, and whatever the user put in ``OCL_ICD_FILENAMES`` stay listed,
and the default device stays PoCL (:func:`lscem.runtime.select_device`).

A board's runtime is used the same way: its BSP installs an ``.icd`` file in
``/etc/OpenCL/vendors`` (``aocl install``, or Xilinx's XRT), or name its library in
``OCL_ICD_FILENAMES`` yourself; then ``lscem devices`` lists it and ``--device NAME``
picks it (with ``--binary`` for the design compiled for it, see docs/fpga.md).

Intel's runtimes know Intel CPUs by name; on others ("SYCL CPU RT Warning: Unknown host
CPU") they guess the instruction set from CPUID, and on AMD Zen 5 the FPGA emulator's
compiler then aborts the whole process on the kernels ("Internal compiler error: Do not
know how to split the result of this operator!").  So :func:`register` names the target
itself on a non-Intel x86 CPU, by its features, through the runtimes' own variable
``CL_CONFIG_CPU_TARGET_ARCH`` (:func:`cpu_target_arch`): ``skx`` (AVX-512 F/CD/BW/DQ/VL)
or ``core-avx2``.  A value already set wins.

The loader reads these variables once, at the process's first OpenCL call, so
:func:`register` runs when ``lscem`` is imported, before anything asks pyopencl for a
platform: import lscem before making OpenCL calls of your own.  ``LSCEM_NO_INTEL_ICD=1``
leaves the environment alone.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["INTEL_RUNTIMES", "intel_libraries", "cpu_target_arch", "register"]

#: distribution -> the ICD library it ships
INTEL_RUNTIMES = {
    "intel-opencl-fpga-emu-rt": "libintelocl_emu.so",
    "intel-opencl-rt": "libintelocl.so",
}


def intel_libraries() -> list[Path]:
    """Absolute paths of the Intel ICD libraries installed in this environment."""
    from importlib import metadata

    found = []
    for dist_name, lib in INTEL_RUNTIMES.items():
        try:
            dist = metadata.distribution(dist_name)
        except metadata.PackageNotFoundError:
            continue
        for f in dist.files or ():
            if f.name == lib:
                path = Path(str(dist.locate_file(f))).resolve()
                if path.is_file():
                    found.append(path)
                break
    return found


_SKX = {"avx512f", "avx512cd", "avx512bw", "avx512dq", "avx512vl"}


def cpu_target_arch(cpuinfo: str | None = None) -> str | None:
    """The ``CL_CONFIG_CPU_TARGET_ARCH`` Intel's runtimes get on this CPU: None on Intel
    CPUs (they know them) and where /proc/cpuinfo cannot be read, else ``skx`` or
    ``core-avx2`` by the first CPU's flags (None below AVX2)."""
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text(errors="replace")
        except OSError:
            return None
    vendor, flags = None, set()
    for line in cpuinfo.splitlines():
        key, _, val = line.partition(":")
        key = key.strip()
        if key == "vendor_id" and vendor is None:
            vendor = val.strip()
        elif key == "flags" and not flags:
            flags = set(val.split())
    if vendor in (None, "GenuineIntel"):
        return None
    if _SKX <= flags:
        return "skx"
    if "avx2" in flags:
        return "core-avx2"
    return None


def register(environ=os.environ) -> list[str]:
    """Append the installed Intel runtimes to ``OCL_ICD_FILENAMES`` (once), and name
    their target on a CPU they do not know (module text); returns the libraries added."""
    if environ.get("LSCEM_NO_INTEL_ICD", "") not in ("", "0"):
        return []
    if intel_libraries() and "CL_CONFIG_CPU_TARGET_ARCH" not in environ:
        arch = cpu_target_arch()
        if arch is not None:
            environ["CL_CONFIG_CPU_TARGET_ARCH"] = arch
    current = [p for p in environ.get("OCL_ICD_FILENAMES", "").split(":") if p]
    have = {os.path.realpath(p) for p in current}
    added = [str(p) for p in intel_libraries() if os.path.realpath(p) not in have]
    if added:
        environ["OCL_ICD_FILENAMES"] = ":".join(current + added)
    return added
