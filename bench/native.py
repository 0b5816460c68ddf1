"""The native C baseline: built at run time with the system C compiler, called by ctypes.

:func:`load` compiles ``bench/native/raycast.c`` (once per source and flags, cached in
``$LSCEM_BENCH_CACHE`` or ``~/.cache/lscem-bench``) with
``-O3 -march=native -fopenmp -ffp-contract=off`` and returns a :class:`Native` handle, or
raises :class:`NativeUnavailable` with the reason (no compiler, compile failure).

The baseline does the kernels' ray geometry (same float32 operations, see the C file's
header) on the linear layout; modes ``mip`` and ``alpha``.  Schedules:
``vectorised=True`` (adjacent rays in lockstep: 16 with AVX-512 gathers where the CPU has
AVX-512F, 8 with AVX2 gathers where it has AVX2 and FMA, else a generic lockstep loop;
:attr:`Native.isa` names the widest), ``vectorised=True, narrow=True`` (the 8-lane path
even on an AVX-512 CPU, for comparison) and ``vectorised=False`` (one ray at a time).
All use OpenMP over image rows.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["Native", "NativeUnavailable", "load", "cpu_flags", "SOURCE", "CFLAGS"]

SOURCE = Path(__file__).resolve().parent / "native" / "raycast.c"
CFLAGS = ["-O3", "-march=native", "-fopenmp", "-ffp-contract=off", "-shared", "-fPIC"]
_VTYPES = {np.dtype(np.uint8): 0, np.dtype(np.uint16): 1, np.dtype(np.float32): 2}
_MODES = {"mip": 0, "alpha": 1}
MODES = tuple(_MODES)


class NativeUnavailable(RuntimeError):
    """The native baseline cannot be built here (the message says why)."""


def cpu_flags() -> set[str]:
    """The CPU's feature flags from /proc/cpuinfo (empty where there is none)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def _compiler() -> str | None:
    env = os.environ.get("CC")
    for c in ([env] if env else []) + ["cc", "gcc", "clang"]:
        if c and shutil.which(c):
            return shutil.which(c)
    return None


def _cache_dir() -> Path:
    d = os.environ.get("LSCEM_BENCH_CACHE")
    p = Path(d) if d else Path.home() / ".cache" / "lscem-bench"
    try:
        p.mkdir(parents=True, exist_ok=True)
        probe = p / ".probe"
        probe.write_text("")
        probe.unlink()
        return p
    except OSError:
        import tempfile

        p = Path(tempfile.gettempdir()) / f"lscem-bench-{os.getuid()}"
        p.mkdir(parents=True, exist_ok=True)
        return p


@dataclass
class Native:
    """A loaded native baseline."""

    lib: ctypes.CDLL
    path: str
    compiler: str
    compiler_version: str
    cflags: list
    isa: str
    omp_wait_policy: str = ""     #: OMP_WAIT_POLICY when libgomp loaded

    def describe(self) -> dict:
        return {"library": self.path, "compiler": self.compiler,
                "compiler_version": self.compiler_version, "cflags": list(self.cflags),
                "isa": self.isa, "omp_wait_policy": self.omp_wait_policy,
                "cpu_avx2": "avx2" in cpu_flags(),
                "cpu_avx512f": "avx512f" in cpu_flags()}

    @staticmethod
    def prepare(stack: np.ndarray) -> np.ndarray:
        """A C-contiguous copy of ``stack`` with 64 padding bytes after it (the gathers
        read up to 4 bytes past the last voxel).  Returns the padded 1-D byte buffer's
        typed view of the voxels; keep it alive while rendering."""
        stack = np.asarray(stack)
        if stack.dtype not in _VTYPES:
            raise ValueError(f"native baseline takes uint8, uint16 or float32, got {stack.dtype}")
        raw = np.zeros(stack.nbytes + 64, np.uint8)
        view = raw[: stack.nbytes].view(stack.dtype).reshape(stack.shape)
        view[...] = stack
        return view

    def render(self, prepared: np.ndarray, geometry, mode: str, *, cp=None, tf_table=None,
               threads: int = 0, vectorised: bool = True,
               narrow: bool = False) -> tuple[np.ndarray, float]:
        """Render; returns (partial (H, W, 4) float32, ms of the parallel region).

        ``prepared``: from :meth:`prepare`.  ``geometry``: a :class:`lscem.view.RayGeometry`
        (its float32 rounding is the kernels').  ``cp`` = (lo, scale, threshold, ert) and
        ``tf_table`` (TF_SIZE, 4) float32 as the renderer passes them (alpha only).
        """
        if mode not in _MODES:
            raise ValueError(f"native baseline renders {', '.join(_MODES)}, not {mode!r}")
        nz, ny, nx = prepared.shape
        n = np.array([nx, ny, nz], np.int32)
        g = np.concatenate([np.asarray(getattr(geometry, k), np.float64)
                            for k in ("p00", "du", "dv", "dstep")]).astype(np.float32)
        w, h = geometry.width, geometry.height
        cpa = np.zeros(4, np.float32) if cp is None else np.asarray(cp, np.float32)
        tf = (np.zeros((2, 4), np.float32) if tf_table is None
              else np.ascontiguousarray(tf_table, np.float32))
        out = np.empty((h, w, 4), np.float32)
        ptr = ctypes.c_void_p
        ms = self.lib.lscem_native_render(
            prepared.ctypes.data_as(ptr), _VTYPES[prepared.dtype], n.ctypes.data_as(ptr),
            g.ctypes.data_as(ptr), int(w), int(h), _MODES[mode], cpa.ctypes.data_as(ptr),
            tf.ctypes.data_as(ptr), int(tf.shape[0]), out.ctypes.data_as(ptr), int(threads),
            (2 if narrow else 1) if vectorised else 0)
        if ms < 0:
            raise ValueError("native baseline rejected its arguments")
        return out, float(ms)


_LOADED: dict[tuple, Native] = {}


def _libgomp_loaded() -> bool:
    """Whether this process has libgomp mapped already (then it has read its settings)."""
    try:
        return "libgomp" in Path("/proc/self/maps").read_text()
    except OSError:
        return False


def load(extra_flags: tuple[str, ...] = ()) -> Native:
    """Compile (or reuse) and load the native baseline; raise NativeUnavailable."""
    cc = _compiler()
    if cc is None:
        raise NativeUnavailable("no C compiler found (looked for $CC, cc, gcc, clang): "
                                "the native baseline is skipped")
    flags = CFLAGS + list(extra_flags)
    key = (cc, tuple(flags))
    if key in _LOADED:
        return _LOADED[key]
    try:
        ver = subprocess.run([cc, "--version"], capture_output=True, text=True,
                             timeout=30).stdout.splitlines()[0]
    except (OSError, subprocess.SubprocessError, IndexError):
        ver = "unknown"
    src = SOURCE.read_bytes()
    h = hashlib.sha256(src + "\0".join([cc, ver, *flags]).encode()).hexdigest()[:16]
    so = _cache_dir() / f"raycast-{h}.so"
    if not so.exists():
        tmp = so.with_suffix(f".{os.getpid()}.tmp")
        try:
            r = subprocess.run([cc, *flags, str(SOURCE), "-o", str(tmp), "-lm"],
                               capture_output=True, text=True, timeout=300)
        except (OSError, subprocess.SubprocessError) as e:
            raise NativeUnavailable(f"compiling the native baseline with {cc} failed: {e}") from None
        if r.returncode != 0:
            raise NativeUnavailable(f"compiling the native baseline with {cc} failed:\n{r.stderr.strip()}")
        os.replace(tmp, so)
    # libgomp's default lets its threads spin after every parallel region, taking a core
    # from the OpenCL runtime's threads in the run that follows: alternated pairs measured
    # lscem 5-10 % slower beside native than alone (linear MIP 35.6 vs 33.7 ms on a 2-core
    # Zen 5), native unchanged.  Waiting passively keeps each side's time its own; a
    # user's OMP_WAIT_POLICY wins.  libgomp reads it when it loads (recorded: describe()).
    preloaded = _libgomp_loaded()
    os.environ.setdefault("OMP_WAIT_POLICY", "passive")
    try:
        lib = ctypes.CDLL(str(so))
    except OSError as e:
        raise NativeUnavailable(f"loading the native baseline {so} failed: {e}") from None
    f = lib.lscem_native_render
    f.restype = ctypes.c_double
    f.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int,
                  ctypes.c_int, ctypes.c_int, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int,
                  ctypes.c_void_p, ctypes.c_int, ctypes.c_int]
    lib.lscem_native_isa.restype = ctypes.c_char_p
    nat = Native(lib=lib, path=str(so), compiler=cc, compiler_version=ver, cflags=flags,
                 isa=lib.lscem_native_isa().decode(),
                 omp_wait_policy=("(libgomp loaded before: its own setting)" if preloaded
                                  else os.environ["OMP_WAIT_POLICY"]))
    _LOADED[key] = nat
    return nat
