"""``mpiexec ... lscem render --mpi`` and ``mpiexec ... lscem acquire --mpi``: the command
line over the cluster library (lscem.cluster).

Render: every rank parses the same arguments. Input: with no STACK every rank generates
only its own phantom slices; a 3-D ``.npy`` STACK of a supported dtype is memory-mapped
and each rank reads its own slices; any other file (TIFF, LSM, ...) is read by rank 0
with :func:`lscem.io.read_stack` and the slabs are sent to the ranks. Rank 0 writes the
PNG (and the depth PNG of ``--mode nearest``) and, with ``--json``, prints one line
holding what ``lscem render --json`` prints plus ``ranks``, per-rank render and
compositing times and bytes exchanged. With ``--channels`` every rank renders its slab
of each channel: in the grey modes one launch per channel, the channels' partial images
through one binary swap side by side (lscem.cluster.stack_partials); in alpha one launch
of its slab's channels interleaved (merged per sample), its one RGBA partial through the
alpha swap. Rank 0 blends and writes what ``lscem render --channels`` writes.

Acquire: rank 0 runs ``lscem acquire`` (lscem.cli.acquire) with the cluster's
accumulator (lscem.cluster.online.OnlineRoot); the other ranks serve it.

The deadline of each exchange (seconds) is ``LSCEM_MPI_TIMEOUT`` (default 60). Errors in
the arguments or the input (seen alike by every rank) are printed once, by rank 0, and
every rank exits with status 2; a rank that fails alone, or finds a peer dead or hung,
aborts the job (``MPI_Abort``): ``mpiexec`` then exits non-zero.
"""

from __future__ import annotations

import json
import signal
import statistics
import sys
import time
import traceback
from pathlib import Path

import numpy as np

from .common import CliError, idle_timeout, mpi_timeout

__all__ = ["render_mpi", "acquire_mpi"]


def _mpi_fields(f, mr, size, timeout, frame_ms, per_rank) -> dict:
    """The MPI part of a ``render --mpi --json`` record (one channel or several): ranks,
    compositing, timings and bytes per rank of frame ``f``."""
    return {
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

def _source(args, rank, msg):
    """(data for MPIRenderer.distribute, spacing, description); errors alike on all ranks."""
    from ..io import StackError
    from ..cluster.render import SlabSource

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
    from ..cluster.render import _TAG_INPUT

    header = msg.to_all(header, 0, _TAG_INPUT, "reading the stack on rank 0")
    if "error" in header:
        raise CliError(header["error"])
    return data, tuple(header["spacing"]), {"input": str(args.stack), "reader": "rank0-scatter"}


def render_mpi(args) -> int:
    """Entry point of ``lscem render --mpi`` (under mpiexec); returns the exit status."""
    from mpi4py import MPI

    from ..io import StackError
    from ..render import RenderError
    from ..runtime import NoDeviceError
    from ..view import ViewError
    from ..volume import VolumeError
    from ..cluster.compositing import abort_job, abort_on_error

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
    from ..cluster.render import MPIRenderer
    from .common import mode_options, output_path, view_from_args, write_render_outputs

    rank, size = comm.Get_rank(), comm.Get_size()
    if args.repeat < 1:
        raise CliError("--repeat must be at least 1")
    from .common import check_channel_args, check_channels_mode

    check_channel_args(args)
    check_channels_mode(args)       # --shade with several channels: a usage error, all ranks
    if getattr(args, "attenuation", "off") != "off":
        # the whole-stack fit would need every rank's slice levels on one rank first
        raise CliError("--attenuation is not supported with render --mpi yet: compensate "
                       "with lscem render (one process) or lscem acquire --mpi")
    out = output_path(args)                      # before any work, on every rank alike
    timeout = mpi_timeout(args)
    view = view_from_args(args)
    device = args.device.split(",") if args.device and "," in args.device else args.device
    mr = MPIRenderer(comm, device, timeout=timeout, variant=args.variant, layout=args.layout,
                     preset=args.preset, skip=args.skip, binary=args.binary,
                     watchdog_s=args.watchdog)
    if getattr(args, "channels", None) is not None:
        return _run_channels(comm, args, state, mr, out, view, timeout)
    data, spacing, desc = _source(args, rank, mr.msg)
    state["collective"] = False  # a slab's own error (e.g. NaN) is seen by one rank
    dv = mr.distribute(data, spacing, description=desc)
    opts = mode_options(args, dv.volume, default_window=False)
    frames = []
    t0 = time.perf_counter()
    for _ in range(args.repeat):
        frames.append(mr.render(dv, view, args.mode, threshold=opts["threshold"], tf=opts["tf"],
                                shading=opts["shading"]))
    window = opts["window"]
    if window is None and args.mode != "alpha":
        window = tuple(mr.parameters(dv)["window"])       # collective
    wall = time.perf_counter() - t0
    if rank != 0:
        return 0
    f = frames[-1]
    extra = write_render_outputs(out, args.mode, f, window, {"input": desc.get("input")},
                                 spacing=spacing)
    out = out if out is not None else "/dev/null"
    # critical path of a frame: the slowest rank's device time
    ms = [max(r["kernel_ms"] for r in fr.ranks) for fr in frames]
    frame_ms = [fr.frame_ms for fr in frames]
    info = mr.device_info
    if args.json:
        per_rank = _per_rank(frames, size)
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
            "window": list(window) if window else None,
            **_mpi_fields(f, mr, size, timeout, frame_ms, per_rank),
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
def _per_rank(frames, size, extra=()) -> list:
    """Per rank over the repeats: the last frame's counts, the median times."""
    per_rank = []
    for r in range(size):
        rows = [fr.ranks[r] for fr in frames]
        med = {k: statistics.median(x[k] for x in rows)
               for k in ("render_ms", "kernel_ms", "composite_ms", "composite_wait_ms",
                         "composite_compute_ms")}
        last = rows[-1]
        per_rank.append({**{k: last[k] for k in ("rank", "host", "slices", "samples", "role",
                                                 "vrank", "bytes_sent", "bytes_received",
                                                 "gather_bytes_sent", "gather_bytes_received")
                            + tuple(extra)},
                         **med})
    return per_rank


def _channel_source(args, rank, msg):
    """(data for MPIRenderer.distribute_channels, spacing, description, channels in the
    file) of ``--channels``; errors alike on every rank. The phantom has one channel; a
    ``.npy`` of a supported dtype is memory-mapped (4-D: ``(z, c, y, x)``, each rank
    reading its slices of each channel); any other file is read by rank 0
    (:func:`lscem.io.read_channels`), which sends every channel's slabs."""
    from ..channels import ChannelError, check_channels
    from ..cluster.render import SlabSource, _TAG_INPUT
    from ..io import StackError

    chans = tuple(args.channels)
    if args.stack is None:
        if chans != (0,):
            raise CliError(f"--channels {','.join(map(str, chans))}: the built-in phantom has "
                           "one channel (0); give a multi-channel STACK")
        data, sp, desc = _source(args, rank, msg)
        return [data], sp, desc, 1
    path = Path(args.stack)
    magic = b""
    if path.is_file():
        try:
            with open(path, "rb") as fh:
                magic = fh.read(6)
        except OSError:
            pass
    if magic == b"\x93NUMPY":
        try:
            mm = np.load(path, mmap_mode="r", allow_pickle=False)
        except (ValueError, OSError):
            mm = None                       # read_channels on rank 0 reports it
        if isinstance(mm, np.ndarray) and mm.ndim in (3, 4):
            nc = mm.shape[1] if mm.ndim == 4 else 1
            try:
                check_channels(chans, nc, source=str(args.stack))
            except ChannelError as e:
                raise CliError(str(e)) from None
            try:
                srcs = [SlabSource.from_npy(path, channel=c) for c in chans]
            except (ValueError, OSError):
                srcs = None                 # converted or reported by read_channels
            if srcs is not None:
                if args.spacing is None:
                    raise CliError(f"{args.stack}: the file records no (complete) voxel size; "
                                   f"give --spacing Z,Y,X in µm (known: (None, None, None))")
                return (srcs, tuple(args.spacing),
                        {"input": str(args.stack), "reader": "npy-mmap"}, nc)
    header, data = None, None
    if rank == 0:
        try:
            from ..io import read_channels

            cs = read_channels(args.stack, chans, spacing=args.spacing)
            if cs.spacing is None:
                header = {"error": f"{args.stack}: the file records no (complete) voxel size; "
                                   f"give --spacing Z,Y,X in µm (known: "
                                   f"{cs.metadata.get('partial_spacing')})"}
            else:
                data = cs.data
                header = {"spacing": list(cs.spacing),
                          "available": cs.metadata.get("channels")}
        except StackError as e:
            header = {"error": str(e)}
    header = msg.to_all(header, 0, _TAG_INPUT, "reading the stack on rank 0")
    if "error" in header:
        raise CliError(header["error"])
    return (data, tuple(header["spacing"]), {"input": str(args.stack), "reader": "rank0-scatter"},
            header.get("available"))


def _run_channels(comm, args, state, mr, out, view, timeout) -> int:
    """``lscem render --mpi --channels``: every rank renders its slab of each channel, the
    channels' partial images go through one binary swap, rank 0 blends and writes as
    ``lscem render --channels`` does (lscem.cli.channels)."""
    from .channels import channel_meta, write_outputs
    from .common import channel_settings_from_args, json_record, shading_from_args

    rank, size = comm.Get_rank(), comm.Get_size()
    chans = tuple(args.channels)
    data, spacing, desc, available = _channel_source(args, rank, mr.msg)
    # every channel option checked alike on every rank (windows left unset: they are
    # resolved from the whole channels, MPIRenderer.channel_settings)
    settings = channel_settings_from_args(args, available=available, unit=min(spacing),
                                          source=str(args.stack or "phantom"))
    shading = shading_from_args(args)
    state["collective"] = False  # a slab's own error (e.g. NaN) is seen by one rank
    dvs = mr.distribute_channels(data, spacing, n_channels=len(chans), description=desc)
    frames = []
    t0 = time.perf_counter()
    for _ in range(args.repeat):
        frames.append(mr.render_channels(dvs, view, args.mode, settings, shading=shading))
    wall = time.perf_counter() - t0
    if rank != 0:
        return 0
    cf = frames[-1]
    src = str(args.stack) if args.stack is not None else "phantom"
    extra = write_outputs(out, args.mode, cf, {"input": src})
    shown = str(out) if out is not None else "/dev/null"
    # critical path of a frame: the slowest rank's device time, all channels
    ms = [max(r["kernel_ms"] for r in fr.ranks) for fr in frames]
    frame_ms = [fr.frame_ms for fr in frames]
    if args.json:
        per_rank = _per_rank(frames, size, extra=("channel_samples", "channel_kernel_ms"))
        dv = dvs[0]
        chan_rows = []
        for k, s in enumerate(cf.settings):
            cms = [max(r["channel_kernel_ms"][k] for r in fr.ranks) for fr in frames]
            med = statistics.median(cms)
            d = s.as_dict()
            d.update({"kernel_ms": {"median": med, "min": min(cms), "max": max(cms),
                                    "all": cms},
                      "samples": cf.channel_samples[k],
                      "msamples_per_s": cf.channel_samples[k] / (med * 1e3) if med > 0 else None})
            chan_rows.append(d)
        rec = {
            **json_record(mr.renderer, args, view, cf.samples, ms, wall, shown, extra,
                          {**dv.description, "shape": [len(chans)] + list(dv.global_shape)}),
            "n_channels": len(chans), "channels": chan_rows,
            "settings": cf.settings.as_dict(), "channel_indices": list(chans),
            "blend": "additive" if args.mode != "alpha" else (
                "alpha (merged per sample)" if len(chans) > 1 else "alpha (one channel)"),
            "channel_path": cf.path,
            "params": {k: v for k, v in cf.frames[0].local.params.items()},
            **_mpi_fields(cf, mr, size, timeout, frame_ms, per_rank),
        }
        print(json.dumps(rec, default=float), flush=True)
    else:
        meta = channel_meta(cf.settings)
        info = mr.device_info
        print(f"{src} {tuple(dvs[0].global_shape)} {dvs[0].dtype} channels "
              f"{','.join(map(str, chans))} ({','.join(meta['colours'])}) -> {shown} "
              f"({args.mode}, {view.size[0]}x{view.size[1]}, {mr.renderer.strategy.name}/"
              f"{mr.renderer.layout}) on {size} MPI ranks x {info.device} "
              f"[{info.platform_version}]: {statistics.median(frame_ms):.1f} ms/frame "
              f"(slowest rank's kernel {statistics.median(ms):.1f} ms for {len(chans)} "
              f"channels, {'one swap of the merged RGBA' if cf.path != 'per-channel launches' else 'one swap of all channels'} "
              f"{max(p['composite_ms'] for p in cf.ranks):.1f} ms)", flush=True)
    return 0


def acquire_mpi(args) -> int:
    """Entry point of ``lscem acquire --mpi`` (under mpiexec); returns the exit status."""
    from .common import check_channel_args, check_channels_mode

    from mpi4py import MPI

    from ..cluster.compositing import abort_on_error
    from ..cluster.online import _TAG_AGREE, _warm_up, serve
    from ..cluster.render import MPIRenderer, _Messenger
    from ..io import StackError
    from ..render import RenderError
    from ..runtime import NoDeviceError
    from ..view import ViewError
    from ..volume import VolumeError

    user_errors = (CliError, StackError, VolumeError, ViewError, RenderError, NoDeviceError,
                   MemoryError)
    comm = MPI.COMM_WORLD
    rank = comm.Get_rank()
    with abort_on_error(comm):
        # start-up: every rank builds its renderer; errors are agreed on, printed once
        err, mr, timeout, idle = None, None, None, None
        try:
            # every rank alike, before any work: the channel options together, and what
            # several channels cannot take (--shade in alpha). Alpha with several channels
            # runs: each rank one ChannelVolume merged per sample (lscem.cluster.online)
            check_channel_args(args)
            check_channels_mode(args)
            timeout = mpi_timeout(args)
            idle = idle_timeout(timeout)
            device = args.device.split(",") if args.device and "," in args.device else args.device
            mr = MPIRenderer(comm, device, timeout=timeout, abort=False, variant=args.variant,
                             layout=args.layout, preset=args.preset, binary=args.binary,
                             watchdog_s=args.watchdog)
            if rank != 0:
                eight = getattr(args, "bits", None) == 8 or (
                    getattr(args, "source", "phantom") == "phantom" and args.dtype == "uint8")
                _warm_up(mr.renderer, args.mode, np.uint8 if eight else np.uint16)
        except user_errors as exc:
            err = str(exc)
        agree = _Messenger(comm, 60.0 if timeout is None else max(timeout, 60.0), abort=True)
        errs = agree.to_root(err, 0, _TAG_AGREE, "the start-up")
        verdict = None
        if rank == 0:
            bad = [(r, e) for r, e in enumerate(errs) if e]
            if bad:
                same = len({e for _, e in bad}) == 1 and len(bad) == len(errs)
                verdict = [f"lscem: error: {bad[0][1]}"] if same else \
                    [f"lscem: error on rank {r}: {e}" for r, e in bad]
        verdict = agree.to_all(verdict, 0, _TAG_AGREE, "the start-up", factor=2.0)
        if verdict:
            if rank == 0:
                for line in verdict:
                    print(line, file=sys.stderr, flush=True)
            return 2
        if rank != 0:
            # Ctrl-C reaches every rank: rank 0 stops the session and ends the job
            signal.signal(signal.SIGINT, signal.SIG_IGN)
            return serve(mr, idle_timeout=idle)
        return _run_root(mr, args, user_errors)
    return 1  # not reached


def _run_root(mr, args, user_errors) -> int:
    from ..cluster.online import OnlineRoot
    from .acquire import cmd_acquire

    online = OnlineRoot(mr)
    status = 1
    try:
        status = cmd_acquire(args, renderer=mr.renderer,
                             accumulator_factory=online.accumulator,
                             channel_accumulator_factory=online.channel_accumulator,
                             report_extra=online.report,
                             banner=f"MPI: {mr.size} ranks ({mr.threads or 'default'} "
                                    f"PoCL threads each), compositing timeout {mr.timeout} s")
    except user_errors as exc:
        print(f"lscem: error: {exc}", file=sys.stderr, flush=True)
        status = 2
    except KeyboardInterrupt:
        status = 130
    except BaseException:  # noqa: BLE001 - end the job cleanly whatever happened
        traceback.print_exc()
        sys.stderr.flush()
        status = 1
    finally:
        online.end(status)
    return status
