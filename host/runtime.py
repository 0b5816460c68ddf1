"""OpenCL runtime: device choice, program build and cache, emulated-channel checks.

Device choice, the pyopencl way:

1. an explicit ``device`` argument (``--device`` on the command line): ``"P:D"``
   (platform and device index, as in ``PYOPENCL_CTX``) or a case-insensitive substring
   of ``"platform name / device name"``;
2. else the ``PYOPENCL_CTX`` environment variable, handed to pyopencl;
3. else the PoCL CPU device.  Two PoCL builds can be installed at once (the
   ``pocl-binary-distribution`` wheel, PoCL 3.0, and Debian's ``pocl-opencl-icd``,
   PoCL 3.1); the highest PoCL version that can compile here wins, ties going to the
   first platform listed, so the choice is deterministic.  A PoCL whose LLVM is older
   than the CPU lists a device but fails every build ("unknown target CPU 'generic'":
   the wheel's LLVM 14 on AMD Zen 5); a one-line probe build (:func:`build_failure`)
   passes over it, and when no PoCL can build, the error says why and what to install.

The device's platform decides the build target (:func:`platform_target`): Intel's FPGA
platforms (the FPGA emulator from ``lscem[intel]``, a board's runtime) build the kernels
with ``-DINTEL_FPGA``, AMD-Xilinx's with ``-DXILINX_FPGA``, every other device in
emulation (no define).  :mod:`lscem.launch` picks the launch strategy to match.

Build logs.  pyopencl reports a non-empty build log as a ``CompilerWarning``, which the
test suite makes an error, so that a vendor attribute leaking into the PoCL build fails.
Intel's runtimes always return a log ("Compilation started", vectorisation remarks, the
options used); :meth:`Runtime.build_log_filter` drops the lines known to be benign on
the platform at hand (:data:`BENIGN_LOG`) and re-issues the warning with whatever else
the log said.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import re
import threading
import warnings
from pathlib import Path

import numpy as np
import pyopencl as cl

from . import params as _params

__all__ = [
    "NoDeviceError",
    "ChannelError",
    "RuntimeBroken",
    "BENIGN_LOG",
    "PLATFORM_OPTIONS",
    "PLATFORM_PARAMS",
    "CPU_PARAMS",
    "platform_target",
    "DeviceInfo",
    "list_devices",
    "select_device",
    "build_failure",
    "Runtime",
    "kernel_dir",
]

_POCL_HELP = (
    "no OpenCL device found. lscem needs an OpenCL platform: for a CPU device without "
    "root, `pip install pocl-binary-distribution` (PoCL from PyPI); or, on Debian/Ubuntu, "
    "`apt-get install pocl-opencl-icd`. `lscem devices` lists what is visible."
)


class NoDeviceError(RuntimeError):
    """No usable OpenCL platform or device."""


class ChannelError(RuntimeError):
    """An emulated channel's producer and consumer counts disagree, or it overflowed."""


class RuntimeBroken(RuntimeError):
    """The runtime is unusable: a pipeline stage stalled and its task cannot be cancelled."""


#: Build-log lines that carry no diagnostic, by platform-name pattern.  Intel's FPGA
#: emulator and CPU runtime log their build phases, the options used and loop
#: vectorisation remarks for every build.
BENIGN_LOG = {
    r"^Intel\(R\) (OpenCL|FPGA)": [
        r"Compilation (started|done)\.?",
        r"Linking (started|done)\.?",
        r"Device build (started|done)\.?",
        r"Options used by backend compiler: .*",
        r"Kernel [<\"]\w+[>\"] was (successfully vectorized.*|not vectorized.*)",
        r"Done\.",
        r"Reload Program Binary Object\.",
        r"remark: .*(vectoriz|Vectoriz).*",
        r"remark: <unknown>:\d+:\d+: \d+ instructions in function",
    ],
}

#: Build options a platform needs, by platform-name pattern, with the reason.
PLATFORM_OPTIONS = {
    # Oclgrind 21.10 aborts on the LLVM intrinsic llvm.experimental.noalias.scope.decl,
    # which clang's optimiser emits for restrict pointers; unoptimised code has none
    r"^Oclgrind$": ["-cl-opt-disable"],
}

#: Build-parameter defaults a platform needs (a value the caller gives wins).
PLATFORM_PARAMS = {
    # Oclgrind 21.10 cannot execute the vector intrinsics (llvm.floor.v8f32, ...) that
    # the compiler built-ins of kernels/include/builtins.h lower to
    r"^Oclgrind$": {"INLINE_BUILTINS": 0},
}

#: Build-parameter defaults for a CPU, by the device's vendor (a value the caller gives
#: wins), each measured on such a CPU.
CPU_PARAMS = {
    # AMD Zen 5 (2-core EPYC, Debian PoCL 3.1): alpha's transfer-function rows read by
    # eight 16-lane gathers per sample took 80 ms for the bench's 512^2 oblique alpha frame,
    # one load per lane 65 ms; the linear layout's voxel gathers still pay there (MIP 34.4
    # vs 36.1 ms), the pair entries' and cubic cells' do not (MIP 46 vs 41 ms pair, 140
    # vs 94 ms cubic; alpha 74 vs 64, 170 vs 110)
    r"AMD|AuthenticAMD": {"GATHER_TF": 0, "GATHER_CELLS": 0},
}

# pyopencl's own framing of build logs in its warnings
_PYOPENCL_FRAMING = [
    r"Build on <pyopencl\.Device .*> succeeded, but said:",
    r"Built kernel retrieved from cache\. Original from-source build had warnings:",
    r"(From-source |From-binary |From-IL )?[Bb]uild succeeded, but resulted in non-empty logs:",
    r"Non-empty compiler output encountered\. Set the environment variable "
    r"PYOPENCL_COMPILER_OUTPUT=1 to see more\.",
    r"_{5,}",
]


def platform_target(platform_name: str) -> str | None:
    """The kernels' build target on a platform: ``"INTEL_FPGA"`` for Intel's FPGA
    platforms (the FPGA emulator, a board's runtime), ``"XILINX_FPGA"`` for
    AMD-Xilinx's, else None (emulation: channels as buffers)."""
    n = platform_name.lower()
    if "fpga" in n and ("intel" in n or "altera" in n):
        return "INTEL_FPGA"
    if "xilinx" in n:
        return "XILINX_FPGA"
    return None


def _meaningful_log(text: str, platform_name: str) -> str:
    """``text`` less pyopencl's framing and the platform's benign lines."""
    pats = [re.compile(p) for p in _PYOPENCL_FRAMING]
    for plat, lines in BENIGN_LOG.items():
        if re.search(plat, platform_name):
            pats += [re.compile(p) for p in lines]
    keep = []
    for line in text.splitlines():
        t = line.strip()
        if t and not any(p.fullmatch(t) for p in pats):
            keep.append(line)
    return "\n".join(keep)


def kernel_dir() -> Path:
    """Folder holding the ``.cl`` files (installed package data, or the source tree)."""
    try:
        from importlib.resources import files

        d = Path(str(files("lscem.kernels")))
        if (d / "include" / "target.h").is_file():
            return d
    except (ImportError, ModuleNotFoundError, TypeError):
        pass
    d = Path(__file__).resolve().parent.parent / "kernels"
    if (d / "include" / "target.h").is_file():
        return d
    raise FileNotFoundError("lscem kernels not found: the package is incomplete")


def _platforms():
    try:
        return cl.get_platforms()
    except cl.Error as e:  # PLATFORM_NOT_FOUND_KHR and friends
        raise NoDeviceError(f"{_POCL_HELP} (pyopencl said: {e})") from None


def _pocl_version(platform) -> tuple[int, ...] | None:
    m = re.search(r"PoCL (\d+)\.(\d+)", platform.version) or re.search(
        r"pocl (\d+)\.(\d+)", platform.version, re.I)
    if "Portable Computing Language" not in platform.name and not m:
        return None
    return tuple(int(g) for g in m.groups()) if m else (0, 0)


@dataclasses.dataclass(frozen=True)
class DeviceInfo:
    """What a record or a user needs to know about the device that ran a kernel."""

    platform: str
    platform_version: str
    device: str
    device_version: str
    driver_version: str
    compute_units: int
    global_mem: int
    max_alloc: int
    index: str

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)

    def __str__(self) -> str:
        return f"{self.device} [{self.platform_version}] (platform:device {self.index})"


def _info(pi: int, di: int, p, d) -> DeviceInfo:
    return DeviceInfo(platform=p.name, platform_version=p.version, device=d.name,
                      device_version=d.version, driver_version=d.driver_version,
                      compute_units=d.max_compute_units, global_mem=d.global_mem_size,
                      max_alloc=d.max_mem_alloc_size, index=f"{pi}:{di}")


def list_devices() -> list[tuple[DeviceInfo, object]]:
    """All (info, device) pairs, in platform order."""
    out = []
    for pi, p in enumerate(_platforms()):
        try:
            devs = p.get_devices()
        except cl.Error:
            continue
        for di, d in enumerate(devs):
            out.append((_info(pi, di, p, d), d))
    return out


def _intel_hint(spec: str, devs) -> str:
    """Why an Intel device asked for by name may be missing."""
    from . import icd

    if not re.search(r"intel|fpga|emulat", spec, re.I):
        return ""
    if any("Intel(R) FPGA" in i.platform or i.platform == "Intel(R) OpenCL" for i, _ in devs):
        return ""
    if not icd.intel_libraries():
        return (". Intel's FPGA emulator and CPU runtime come with `pip install "
                "'lscem[intel]'`")
    if os.environ.get("LSCEM_NO_INTEL_ICD", "") not in ("", "0"):
        return ". Intel's runtimes are installed but LSCEM_NO_INTEL_ICD is set"
    return (". Intel's runtimes are installed but not listed: the ICD loader had already "
            "read its list when lscem registered them (import lscem before the first OpenCL "
            "call), or they failed to load (OCL_ICD_DEBUG=15 tells)")


def select_device(spec: str | None = None):
    """The device to use, by the rules in the module docstring; returns (info, device)."""
    devs = list_devices()
    if not devs:
        raise NoDeviceError(_POCL_HELP)
    if spec is None:
        spec = os.environ.get("PYOPENCL_CTX") or None
    if spec is not None:
        spec = spec.strip()
        m = re.fullmatch(r"(\d+)(?::(\d+))?", spec)
        if m:
            pi, di = int(m.group(1)), int(m.group(2) or 0)
            for info, d in devs:
                if info.index == f"{pi}:{di}":
                    return info, d
            raise NoDeviceError(f"no OpenCL device {pi}:{di}; visible: "
                                + "; ".join(f"{i.index} {i.platform} / {i.device}" for i, _ in devs))
        for info, d in devs:
            if spec.lower() in f"{info.platform} / {info.device}".lower():
                return info, d
        raise NoDeviceError(f"no OpenCL device matches {spec!r}; visible: "
                            + "; ".join(f"{i.index} {i.platform} / {i.device}" for i, _ in devs)
                            + _intel_hint(spec, devs))
    pocl = []
    for order, (info, d) in enumerate(devs):
        v = _pocl_version(d.platform)
        if v is not None and d.type & cl.device_type.CPU:
            pocl.append((v, -order, info, d))
    if pocl:
        pocl.sort(key=lambda t: (t[0], t[1]), reverse=True)
        failed = []
        for _v, _o, info, d in pocl:
            why = build_failure(d)
            if why is None:
                return info, d
            failed.append(f"{info}: {why}")
        raise NoDeviceError(
            "no PoCL CPU device here can compile a kernel: " + "; ".join(failed)
            + ". " + _POCL_CPU_HELP)
    return devs[0]


_POCL_CPU_HELP = (
    "A PoCL built on an LLVM older than the CPU cannot name it ('unknown target CPU "
    "generic': the pocl-binary-distribution wheel's LLVM 14 on AMD Zen 4/5, say); "
    "Debian's `apt-get install pocl-opencl-icd` (PoCL 3.1) names such a CPU by its "
    "features, or choose another device with --device / PYOPENCL_CTX (`lscem devices`)")

_BUILD_PROBE = "__kernel void lscem_probe(__global float* a) { a[get_global_id(0)] += 1.0f; }"
_build_failures: dict[tuple, str | None] = {}


def build_failure(device) -> str | None:
    """None if ``device`` compiles a one-line kernel, else the first line of why not
    (cached per process).  A PoCL whose LLVM does not know the CPU lists the device
    and then fails every build; the default choice passes over it."""
    p = device.platform
    key = (p.name, p.version, device.name)
    if key not in _build_failures:
        why = None
        try:
            ctx = cl.Context([device])
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                cl.Program(ctx, _BUILD_PROBE).build()
        except cl.Error as e:
            lines = [ln.strip() for ln in str(e).splitlines()]
            errs = [ln for ln in lines if ln.startswith("error:")]
            why = errs[0] if errs else (lines[0] if lines else type(e).__name__)
        _build_failures[key] = why
    return _build_failures[key]


#: The Intel CPU runtime's context made before the process's first FPGA-emulator one
#: (:func:`intel_cpu_runtime_first`), kept for the process's life.
_intel_cpu_context: list = []


def _is_fpga_emulator(device) -> bool:
    return "FPGA Emulation" in device.platform.name


def intel_cpu_runtime_first(device) -> None:
    """Before the first context on Intel's FPGA emulator, make one on Intel's CPU runtime
    (when it is installed) and keep it.

    The two runtimes load into one process with shared libraries (TBB among them).
    Measured with the 2025.0.5 wheels (libraries 2024.18): once the emulator has run,
    the CPU runtime's first context leaves every later multi-task emulator design
    stalled -- its stages never start, and the watchdog reports a PipelineStall with
    none finished -- while the other order (the CPU runtime first) runs both any number
    of times.  Which shared state breaks is not known.  A process that uses both (a
    bench over devices, the test suite) therefore makes the CPU runtime's context
    first."""
    if _intel_cpu_context or not _is_fpga_emulator(device):
        return
    for p in _platforms():
        if p.name.startswith("Intel(R) OpenCL") and "FPGA" not in p.name:
            try:
                cpus = p.get_devices(cl.device_type.CPU)
                if cpus:
                    _intel_cpu_context.append(cl.Context(cpus[:1]))
            except cl.Error:
                pass
            return


class Runtime:
    """A context and in-order profiling queue on one device, with a program cache.

    Programs are cached per (file, build options); PoCL adds its own on-disk cache of
    the compiled code, pyopencl one for other platforms.  A prebuilt binary registered
    with :meth:`use_binary` replaces the build of its kernel file (a board cannot
    compile at run time).

    After a pipeline stall (:class:`lscem.launch.PipelineStall`) the runtime is
    *broken*: the stalled tasks cannot be cancelled and hold the device's queues, so
    every later use raises :class:`RuntimeBroken`; only a new process recovers.
    """

    def __init__(self, device: str | None = None):
        self.info, self.device = select_device(device)
        if _pocl_version(self.device.platform) is not None:
            why = build_failure(self.device)      # cached: the default choice probed it
            if why is not None:
                raise NoDeviceError(f"{self.info} cannot compile a kernel on this machine "
                                    f"({why}). {_POCL_CPU_HELP}")
        self.target = platform_target(self.device.platform.name)
        intel_cpu_runtime_first(self.device)
        self.context = cl.Context([self.device])
        self.queue = cl.CommandQueue(
            self.context, properties=cl.command_queue_properties.PROFILING_ENABLE)
        self._programs: dict[tuple, cl.Program] = {}
        self._kernels: dict[tuple, cl.Kernel] = {}
        self._queues: dict[tuple, cl.CommandQueue] = {}
        self._lock = threading.Lock()
        self.binaries: dict[str, object] = {}     # kernel file -> lscem.binary.Binary
        self.broken: str | None = None
        #: held by a device pipeline for a whole frame: frames of one program share its
        #: channels, so they must not interleave (lscem.launch.DevicePipeline)
        self.device_pipeline_lock = threading.Lock()

    @property
    def target_define(self) -> str | None:
        """``-DINTEL_FPGA``, ``-DXILINX_FPGA`` or None (emulation)."""
        return f"-D{self.target}" if self.target else None

    def options(self, values: dict) -> list[str]:
        """Every build option for parameter ``values`` on this device (without -I)."""
        opts = list(_params.build_options(values))
        if self.target:
            opts.append(self.target_define)
        return opts + self.platform_options()

    def platform_options(self) -> list[str]:
        """The options this device's platform needs (:data:`PLATFORM_OPTIONS`)."""
        return [o for plat, extra in PLATFORM_OPTIONS.items()
                if re.search(plat, self.device.platform.name) for o in extra]

    def platform_params(self) -> dict:
        """The build-parameter defaults this device's platform needs (:data:`PLATFORM_PARAMS`)
        and, on a CPU in emulation, those measured for its vendor's CPUs (:data:`CPU_PARAMS`)."""
        out = {}
        for plat, values in PLATFORM_PARAMS.items():
            if re.search(plat, self.device.platform.name):
                out.update(values)
        if self.target is None and self.device.type & cl.device_type.CPU:
            for vendor, values in CPU_PARAMS.items():
                if re.search(vendor, f"{self.device.vendor} {self.device.name}"):
                    out.update(values)
        return out

    def check_usable(self) -> None:
        if self.broken:
            raise RuntimeBroken(f"this OpenCL runtime is unusable: {self.broken}; "
                                f"start a new process")

    @contextlib.contextmanager
    def build_log_filter(self):
        """Build inside this to have the platform's benign build-log lines dropped; a
        log with anything else left is re-issued as a ``pyopencl.CompilerWarning``."""
        saved = os.environ.get("PYOPENCL_COMPILER_OUTPUT")
        os.environ["PYOPENCL_COMPILER_OUTPUT"] = "1"      # the log in the warning's text
        try:
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always", cl.CompilerWarning)
                yield
        finally:
            if saved is None:
                os.environ.pop("PYOPENCL_COMPILER_OUTPUT", None)
            else:
                os.environ["PYOPENCL_COMPILER_OUTPUT"] = saved
        for w in caught:
            if issubclass(w.category, cl.CompilerWarning):
                rest = _meaningful_log(str(w.message), self.device.platform.name)
                if rest:
                    warnings.warn(f"build on {self.info.device} [{self.info.platform}] said:\n"
                                  f"{rest}", cl.CompilerWarning, stacklevel=3)
            else:
                warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)

    def use_binary(self, binary) -> None:
        """Load ``binary`` (:class:`lscem.binary.Binary`) for its kernel file instead of
        building that file from source."""
        self.binaries[binary.kernel_file] = binary

    def program(self, filename: str, values: dict) -> cl.Program:
        """Build (or fetch from the cache) ``kernels/filename`` with parameter ``values``,
        or load the binary registered for it (whose parameters must be ``values``)."""
        self.check_usable()
        opts = tuple(self.options(values))
        key = (filename, opts)
        with self._lock:
            prg = self._programs.get(key)
            if prg is None:
                binary = self.binaries.get(filename)
                with self.build_log_filter():
                    if binary is not None:
                        binary.check_values(values, self)
                        prg = cl.Program(self.context, [self.device], [binary.data]).build()
                    else:
                        kd = kernel_dir()
                        src = (kd / filename).read_text()
                        prg = cl.Program(self.context, src).build(
                            options=list(opts) + ["-I", str(kd / "include")])
                self._programs[key] = prg
            return prg

    def kernel(self, filename: str, values: dict, name: str) -> cl.Kernel:
        """The kernel ``name`` of :meth:`program` (cached: one object per build and name)."""
        key = (filename, tuple(self.options(values)), name)
        k = self._kernels.get(key)
        if k is None:
            prg = self.program(filename, values)
            names = prg.get_info(cl.program_info.KERNEL_NAMES).split(";")
            if name not in names:
                raise KeyError(f"{filename} built for {self.target or 'emulation'} has no kernel "
                               f"{name!r}; it has {', '.join(sorted(n for n in names if n))}")
            k = self._kernels[key] = cl.Kernel(prg, name)
        return k

    def stage_queue(self, stage: str, replica: int) -> cl.CommandQueue:
        """A profiling in-order queue of its own for a pipeline stage's replica: task
        kernels joined by real channels must run concurrently, so each gets a queue."""
        key = (stage, replica)
        q = self._queues.get(key)
        if q is None:
            q = self._queues[key] = cl.CommandQueue(
                self.context, properties=cl.command_queue_properties.PROFILING_ENABLE)
        return q

    def check_alloc(self, nbytes: int, what: str) -> None:
        """Raise MemoryError naming ``what`` if a buffer of nbytes cannot fit the device."""
        d = self.device
        if nbytes > d.max_mem_alloc_size or nbytes > d.global_mem_size:
            raise MemoryError(
                f"{what} needs {nbytes / 2**20:.1f} MiB, more than the device "
                f"{d.name!r} allows ({d.max_mem_alloc_size / 2**20:.0f} MiB per buffer, "
                f"{d.global_mem_size / 2**20:.0f} MiB in all); use a smaller stack, the "
                f"linear layout (1/8 the memory) or the MPI renderer")


class EmulatedChannel:
    """Buffers of one emulated channel: data segments per compute unit and the counts of
    its two ends (see kernels/include/target.h)."""

    def __init__(self, rt: Runtime, name: str, itemsize: int, capacity: int, num_cu: int):
        self.name, self.capacity, self.num_cu = name, int(capacity), num_cu
        mf = cl.mem_flags
        self.data = cl.Buffer(rt.context, mf.READ_WRITE, size=max(itemsize * self.capacity * num_cu, 4))
        self.wcount = cl.Buffer(rt.context, mf.READ_WRITE, size=8 * num_cu)
        self.rcount = cl.Buffer(rt.context, mf.READ_WRITE, size=8 * num_cu)

    def writer_args(self):
        return [self.data, self.wcount, np.uint32(self.capacity)]

    def reader_args(self):
        return [self.data, self.rcount, np.uint32(self.capacity)]

    def reset(self, queue):
        z = np.zeros(2 * self.num_cu, np.uint32)
        cl.enqueue_copy(queue, self.wcount, z)
        cl.enqueue_copy(queue, self.rcount, z)

    def check(self, queue, expected_total: int | None = None) -> int:
        """Check counts after a frame; return the total moved.  Raises ChannelError."""
        w = np.empty(2 * self.num_cu, np.uint32)
        r = np.empty(2 * self.num_cu, np.uint32)
        cl.enqueue_copy(queue, w, self.wcount)
        cl.enqueue_copy(queue, r, self.rcount).wait()
        n = self.num_cu
        if w[n:].max(initial=0) > self.capacity:
            raise ChannelError(f"channel {self.name!r} overflowed: a tile wrote "
                               f"{int(w[n:].max())} elements, capacity {self.capacity}")
        if not np.array_equal(w[:n], r[:n]):
            raise ChannelError(f"channel {self.name!r}: producers wrote {w[:n].tolist()} "
                               f"elements per compute unit, consumers read {r[:n].tolist()}")
        total = int(w[:n].sum())
        if expected_total is not None and total != expected_total:
            raise ChannelError(f"channel {self.name!r} moved {total} elements, expected "
                               f"{expected_total}")
        return total
