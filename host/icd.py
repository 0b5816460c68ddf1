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

The loader reads these variables once, at the process's first OpenCL call, so
:func:`register` runs when ``lscem`` is imported, before anything asks pyopencl for a
platform: import lscem before making OpenCL calls of your own.  ``LSCEM_NO_INTEL_ICD=1``
leaves the environment alone.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["INTEL_RUNTIMES", "intel_libraries", "register"]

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


def register(environ=os.environ) -> list[str]:
    """Append the installed Intel runtimes to ``OCL_ICD_FILENAMES`` (once); returns the
    libraries added."""
    if environ.get("LSCEM_NO_INTEL_ICD", "") not in ("", "0"):
        return []
    current = [p for p in environ.get("OCL_ICD_FILENAMES", "").split(":") if p]
    have = {os.path.realpath(p) for p in current}
    added = [str(p) for p in intel_libraries() if os.path.realpath(p) not in have]
    if added:
        environ["OCL_ICD_FILENAMES"] = ":".join(current + added)
    return added
