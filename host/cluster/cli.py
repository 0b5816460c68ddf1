"""``lscem render ... --mpi``: sort-last rendering over the ranks of ``mpiexec``.

::

    mpiexec -n 4 lscem render STACK --mpi -o out.png --mode mip --rotate 30,20,0 --size 512x512 [--json]
    mpiexec -n 4 lscem render --mpi --phantom-shape 40x1024x1024 ...      (built-in phantom)

Every rank parses the same arguments. Input: with no STACK every rank generates only its
own phantom slices; a 3-D ``.npy`` STACK of a supported dtype is memory-mapped and each
rank reads its own slices; any other file (TIFF, LSM, ...) is read by rank 0 with
:func:`lscem.io.read_stack` and the slabs are sent to the ranks. Rank 0 writes the PNG
(and the depth PNG of ``--mode nearest``) and, with ``--json``, prints one line holding
what ``lscem render --json`` prints plus ``ranks``, per-rank render and compositing times
and bytes exchanged.

The deadline of each exchange (seconds) is ``args.mpi_timeout`` where the parser defines
it, else the environment variable ``LSCEM_MPI_TIMEOUT``, else 60. Errors in the arguments
or the input (seen alike by every rank) are printed once, by rank 0, and every rank exits
with status 2; a rank that fails alone, or finds a peer dead or hung, aborts the job
(``MPI_Abort``): ``mpiexec`` then exits non-zero.
"""

from __future__ import annotations

import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

__all__ = ["run_mpi", "mpi_timeout"]


def mpi_timeout(args=None) -> float | None:
    """The deadline per exchange in seconds (None: wait forever, from a value <= 0)."""
    val = getattr(args, "mpi_timeout", None)
    if val is None:
        val = os.environ.get("LSCEM_MPI_TIMEOUT")
    if val is None or val == "":
        return 60.0
    try:
        t = float(val)
    except ValueError:
        from ..cli import CliError

        raise CliError(f"LSCEM_MPI_TIMEOUT must be a number of seconds, got {val!r}") from None
    return t if t > 0 else None


def _source(args, rank, msg):
    """(data for MPIRenderer.distribute, spacing, description); errors alike on all ranks."""
    from ..cli import CliError
    from ..io import StackError
    from .render import SlabSource

    if args.stack is None:
        from ..phantom import PHANTOM_SPACING

        src = SlabSource.phantom(tuple(args.phantom_shape), dtype=np.dtype(args.dtype))
        sp = tuple(args.spacing or PHANTOM_SPACING)
        return src, sp, {"input": "phantom", "reader": "phantom-slices"}
    path = Path(args.stack)
    if args.channel is None and path.is_file():
        try:
            with open(path, "rb") as fh:
                magic = fh.read(6)
        except OSError:
            magic = b""
        if magic == b"\x93NUMPY":
            try:
                src = SlabSource.from_npy(path)
            except (ValueError, OSError):
                src = None  # read_stack on rank 0 converts or reports it
            if src is not None:
                if args.spacing is None:
                    raise CliError(f"{args.stack}: the file records no (complete) voxel size; "
                                   f"give --spacing Z,Y,X in µm (known: (None, None, None))")
                return src, tuple(args.spacing), {"input": str(args.stack), "reader": "npy-mmap"}
    # rank 0 reads the whole stack and sends the slabs
    header = None
    data = None
    if rank == 0:
        try:
            from ..io import read_stack

            st = read_stack(args.stack, channel=args.channel, spacing=args.spacing)
            if st.spacing is None:
                header = {"error": f"{args.stack}: the file records no (complete) voxel size; "
                                   f"give --spacing Z,Y,X in µm (known: "
                                   f"{st.metadata.get('partial_spacing')})"}
            else:
                data = st.data
                header = {"spacing": list(st.spacing)}
        except StackError as e:
            header = {"error": str(e)}
    from .render import _TAG_INPUT

    header = msg.to_all(header, 0, _TAG_INPUT, "reading the stack on rank 0")
    if "error" in header:
        raise CliError(header["error"])
    return data, tuple(header["spacing"]), {"input": str(args.stack), "reader": "rank0-scatter"}


def run_mpi(args) -> int:
    """Entry point of ``lscem render --mpi`` and ``lscem acquire --mpi`` (under mpiexec);
    returns the exit status."""
    if getattr(args, "command", None) == "acquire":
        from .online import run_acquire_mpi

        return run_acquire_mpi(args)
    from mpi4py import MPI

    from ..cli import CliError
    from ..io import StackError
    from ..render import RenderError
    from ..runtime import NoDeviceError
    from ..view import ViewError
    from ..volume import VolumeError
    from .compositing import abort_job, abort_on_error

    user_errors = (CliError, StackError, VolumeError, ViewError, RenderError, NoDeviceError,
                   MemoryError)
    comm = MPI.COMM_WORLD
    rank = comm.Get_rank()
    state = {"collective": True}  # errors so far are seen alike by every rank
    with abort_on_error(comm):
        try:
            return _run(comm, args, state)
        except user_errors as e:
            if state["collective"] or getattr(e, "lscem_collective", False):
                if rank == 0:
                    print(f"lscem: error: {e}", file=sys.stderr, flush=True)
                return 2
            print(f"lscem: error on rank {rank}: {e}; calling MPI_Abort", file=sys.stderr,
                  flush=True)
            abort_job(comm, 2)
    return 1  # not reached


def _run(comm, args, state) -> int:
    from ..cli import CliError, view_from_args
    from .render import MPIRenderer

    rank, size = comm.Get_rank(), comm.Get_size()
    if args.repeat < 1:
        raise CliError("--repeat must be at least 1")
    timeout = mpi_timeout(args)
    view = view_from_args(args)
    device = args.device.split(",") if args.device and "," in args.device else args.device
    mr = MPIRenderer(comm, device, timeout=timeout, variant=args.variant, layout=args.layout,
                     preset=args.preset, skip=args.skip, binary=args.binary,
                     watchdog_s=args.watchdog)
    data, spacing, desc = _source(args, rank, mr.msg)
    state["collective"] = False  # a slab's own error (e.g. NaN) is seen by one rank
    dv = mr.distribute(data, spacing, description=desc)
    frames = []
    t0 = time.perf_counter()
    for _ in range(args.repeat):
        frames.append(mr.render(dv, view, args.mode, threshold=args.threshold))
    wall = time.perf_counter() - t0
    if rank != 0:
        return 0
    f = frames[-1]
    from ..cli import write_render_outputs

    out, extra = write_render_outputs(args, f.image, f.depth)
    # critical path of a frame: the slowest rank's device time
    ms = [max(r["kernel_ms"] for r in fr.ranks) for fr in frames]
    frame_ms = [fr.frame_ms for fr in frames]
    info = mr.device_info
    if args.json:
        per_rank = []
        for r in range(size):
            rows = [fr.ranks[r] for fr in frames]
            med = {k: statistics.median(x[k] for x in rows)
                   for k in ("render_ms", "kernel_ms", "composite_ms", "composite_wait_ms",
                             "composite_compute_ms")}
            last = rows[-1]
            per_rank.append({**{k: last[k] for k in ("rank", "host", "slices", "samples", "role",
                                                     "vrank", "bytes_sent", "bytes_received",
                                                     "gather_bytes_sent", "gather_bytes_received")},
                             **med})
        rec = {
            "device": info.device, "platform": info.platform_version,
            "mode": args.mode, **mr.renderer.describe(),
            "image": list(view.size), "samples": f.samples,
            "kernel_ms": {"median": statistics.median(ms), "min": min(ms), "max": max(ms),
                          "all": ms},
            "msamples_per_s": f.samples / (statistics.median(ms) * 1e3),
            "repeat": args.repeat, "wall_s": wall, "output": str(out), **extra,
            **{k: v for k, v in dv.description.items()},
            "view": {"rotate": list(view.rotate), "zoom": view.zoom, "pan": list(view.pan),
                     "step": view.step},
            "params": {k: v for k, v in f.local.params.items()},
            # MPI
            "ranks": size, "operator": f.operator, "order": f.order,
            "threads_per_rank": mr.threads, "timeout_s": timeout,
            "frame_ms": {"median": statistics.median(frame_ms), "all": frame_ms},
            "render_ms": [p["kernel_ms"] for p in per_rank],
            "render_wall_ms": [p["render_ms"] for p in per_rank],
            "composite_ms": [p["composite_ms"] for p in per_rank],
            "bytes_per_rank": [p["bytes_sent"] + p["gather_bytes_sent"] for p in per_rank],
            "per_rank": per_rank,
            "parameters": f.parameters,
        }
        print(json.dumps(rec), flush=True)
    else:
        print(f"{dv.description.get('input')} {tuple(dv.global_shape)} {dv.dtype} -> {out} "
              f"({args.mode}, {view.size[0]}x{view.size[1]}, {mr.renderer.strategy.name}/"
              f"{mr.renderer.layout}) on "
              f"{size} MPI ranks x {info.device} [{info.platform_version}]: "
              f"{statistics.median(frame_ms):.1f} ms/frame (slowest rank's kernel "
              f"{statistics.median(ms):.1f} ms, compositing "
              f"{max(p['composite_ms'] for p in f.ranks):.1f} ms)", flush=True)
    return 0
