"""``lscem acquire``: an acquisition session on the command line.

::

    lscem acquire                                  # emulated session on the built-in phantom
    lscem acquire --interval 0 --phantom-shape 40x256x256 --out demo/
    lscem acquire --source stack.tif --fault crc=3,7 --fault disconnect=20
    lscem acquire --source usb --slices 60 --z-step 2.5

Writes to ``--out`` (default ``lscem-out/``): ``recording.tif`` (every slice, crash-safe),
``slices/acc-0001.png`` ... (the live image after each slice), ``overview.png``,
``accumulation.gif`` and ``session.json`` (the report).  See docs/acquisition.md.
"""

from __future__ import annotations

import argparse
import os
import queue
import sys
from pathlib import Path

import numpy as np

from . import common as _cli
from . import serve as _serve

#: Emulator fault kinds taking a set of numbers, and those taking one.
SET_FAULTS = ("timeout", "stall", "short", "crc", "duplicate", "out_of_order",
              "huge_payload", "relay_no_ack")
ONE_FAULTS = ("disconnect", "relay_disconnect")


def _fault(text: str) -> tuple[str, list[int]]:
    kind, sep, nums = text.partition("=")
    kind = kind.strip().replace("-", "_")
    if not sep or kind not in SET_FAULTS + ONE_FAULTS:
        raise argparse.ArgumentTypeError(
            f"--fault must be KIND=N[,N...] with KIND one of {', '.join(SET_FAULTS + ONE_FAULTS)};"
            f" got {text!r}")
    try:
        vals = [int(v) for v in nums.replace(" ", "").split(",") if v != ""]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--fault {kind}= takes frame (or step) numbers, "
                                         f"got {nums!r}") from None
    if not vals or min(vals) < 0:
        raise argparse.ArgumentTypeError(f"--fault {kind}= needs numbers >= 0, got {nums!r}")
    if kind in ONE_FAULTS and len(vals) != 1:
        raise argparse.ArgumentTypeError(f"--fault {kind}= takes one number, got {nums!r}")
    return kind, vals


def _rate(text: str) -> tuple[str, float]:
    from ..devices import WIRE_FAULTS

    kind, sep, p = text.partition("=")
    kind = kind.strip().replace("-", "_")
    try:
        prob = float(p)
    except ValueError:
        prob = -1.0
    if not sep or kind not in WIRE_FAULTS or not 0.0 <= prob <= 1.0:
        raise argparse.ArgumentTypeError(f"--fault-rate must be KIND=P with KIND one of "
                                         f"{', '.join(WIRE_FAULTS)} and 0 <= P <= 1; got {text!r}")
    return kind, prob


def _depth(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        v = 0
    if not 1 <= v <= 1024:
        raise argparse.ArgumentTypeError(f"must be an integer in 1..1024, got {text!r}")
    return v


def _count(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        v = 0
    if not 1 <= v <= 0xFFFF:
        raise argparse.ArgumentTypeError(f"must be an integer in 1..65535, got {text!r}")
    return v


def add_acquire_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``lscem acquire``."""
    p = subparsers.add_parser(
        "acquire", help="run an acquisition session (emulated by default) with online rendering",
        description="Capture slices from the imager (emulated on the built-in phantom by "
                    "default), step the relay after each, record every slice crash-safely, "
                    "and composite each into a live image as it arrives.",
        epilog="Outputs in --out: recording.tif, slices/acc-NNNN.png (the live image), "
               "slices/depth-NNNN.png (depth-coded), newest.png, side.png, overview.png, "
               "accumulation.gif, montage.png, session.json; with --serve, the live page. Exit status 0 when every slice was acquired, "
               "1 on a device (or render) error -- the outputs are still written --, 2 on a "
               "usage error, 130 when interrupted.")
    g = p.add_argument_group("acquisition")
    g.add_argument("--source", default="phantom", metavar="phantom|usb|STACK",
                   help="'phantom' (default): the built-in phantom through the emulator; "
                        "'usb': real hardware found by VID/PID; or a TIFF/.npy stack replayed "
                        "through the emulator")
    g.add_argument("--slices", type=_count, default=None,
                   help="slices to acquire (default: the source's depth; 40 for usb)")
    g.add_argument("--interval", type=_cli.nonneg, default=1.4, metavar="S",
                   help="slice period in s (default 1.4, the real device's cadence; 0: as "
                        "fast as possible, emulated)")
    g.add_argument("--z-step", type=_cli.positive, default=None, metavar="UM",
                   help="relay increment (depth step) in µm (default: the source's z spacing; "
                        "3 for the phantom and usb)")
    g.add_argument("--pacing", choices=("host", "stream"), default="host",
                   help="host: capture, then command the relay step and wait for its "
                        "acknowledgement (default); stream: arm all captures and let the relay "
                        "step on the imager's sync line")
    g.add_argument("--settle-ms", type=int, default=None, metavar="MS",
                   help="relay interval from step command to completed move (default 0 "
                        "emulated; the device's own setting for usb)")
    g.add_argument("--bits", type=int, choices=(8, 12, 16), default=None,
                   help="sample depth (default: from the source's dtype and range; 12 for usb)")
    g.add_argument("--out", default=str(_cli.DEFAULT_OUT), metavar="DIR",
                   help="output folder (default %(default)s/)")
    g.add_argument("--overwrite", action="store_true",
                   help="replace an existing recording (and images) in --out")
    g.add_argument("--quiet", action="store_true", help="no per-slice lines")
    g.add_argument("--mpi", action="store_true",
                   help="composite the live image over MPI ranks, each holding a z slab "
                        "(run under mpiexec; rank 0 runs the devices and the recording; "
                        "see docs/mpi.md)")
    _cli.add_attenuation_arg(p, group=g)

    f = p.add_argument_group("emulator faults (robustness demo)")
    f.add_argument("--fault", type=_fault, action="append", default=[], metavar="KIND=N,...",
                   help="inject KIND on frames (or relay steps) N,...; KIND: "
                        + ", ".join(SET_FAULTS + ONE_FAULTS) + " (repeatable)")
    f.add_argument("--fault-repeat", type=int, default=1, metavar="K",
                   help="attempts each listed fault affects (default 1: recoverable; large: "
                        "permanent)")
    f.add_argument("--fault-rate", type=_rate, action="append", default=[], metavar="KIND=P",
                   help="random wire faults: probability per transmission (repeatable)")
    f.add_argument("--fault-seed", type=int, default=0, help="seed of the random faults")
    f.add_argument("--fifo-depth", type=_depth, default=4,
                   help="emulated imager's frame FIFO (default 4)")

    o = p.add_argument_group("overview and outputs")
    o.add_argument("--overview-rotate", type=_cli._rotate, default=(30.0, 20.0, 0.0),
                   metavar="AX,AY,AZ", help="overview view rotation (default 30,20,0)")
    o.add_argument("--overview-size", type=_cli._size, default=(512, 512), metavar="WxH",
                   help="overview image size (default 512x512)")
    o.add_argument("--raw", action="store_true",
                   help="also write the live image after every slice as float32 (live.tif, a "
                        "page per slice, crash-safe like the recording)")
    o.add_argument("--no-overview", action="store_true", help="no overview render")
    o.add_argument("--no-backfill", action="store_true",
                   help="do not replay slices whose live render was coalesced (their "
                        "slices/acc-NNNN.png is then missing)")
    o.add_argument("--frame-ms", type=int, default=120,
                   help="animation frame duration in ms (default 120)")

    _serve.add_serve_args(p)
    _serve.add_quality_args(p)
    _cli.add_input_args(p)
    _cli.add_view_args(p)
    _cli.add_render_args(p)
    p.set_defaults(func=cmd_acquire)
    return p


# --------------------------------------------------------------------------
# sources
# --------------------------------------------------------------------------
def _load_source(args):
    """(stack or None, spacing, description) for --source."""
    src = args.source
    if src == "usb":
        sp = args.spacing or (3.0, 0.5, 0.5)
        return None, sp, {"source": "usb"}
    if src == "phantom":
        from ..phantom import PHANTOM_SPACING, phantom

        if args.dtype == "float32":
            raise _cli.CliError("the emulated imager replays detector counts: --dtype uint16 "
                                "or uint8")
        sp = args.spacing or PHANTOM_SPACING
        shape = tuple(args.phantom_shape)
        if not args.quiet:
            print(f"building the phantom {shape[0]}x{shape[1]}x{shape[2]} {args.dtype} ...",
                  flush=True)
        data = phantom(shape, dtype=np.dtype(args.dtype), spacing=sp)
        return data, sp, {"source": "phantom", "shape": list(shape), "dtype": args.dtype}
    from ..io import read_channels, read_stack

    chans = getattr(args, "channels", None)
    if chans is not None:
        # (c, z, y, x) in --channels order: the emulated imager's detector k is channel
        # chans[k] of the file
        st = read_channels(src, chans, spacing=args.spacing)
        args._channels_available = st.metadata.get("channels")
    else:
        st = read_stack(src, channel=args.channel, spacing=args.spacing)
    data = st.data
    notes = list(st.metadata.get("notes", []))
    if data.dtype == np.float32:
        planes = data if data.ndim == 4 else data[None]
        scaled = []
        for k, d in enumerate(planes):
            lo, hi = float(d.min()), float(d.max())
            scaled.append(np.rint((d - lo) / ((hi - lo) or 1.0) * 4095.0).astype(np.uint16))
            notes.append(f"float32 data {lo:g}..{hi:g}"
                         f"{f' (channel {chans[k]})' if chans else ''} scaled to 12-bit counts "
                         "for the emulator")
        data = np.stack(scaled) if data.ndim == 4 else scaled[0]
    if data.ndim == 4 and data.shape[0] == 1:
        data = data[0]                     # one channel: protocol 1, as before
    if data.shape[-2] < 2 or data.shape[-1] < 2:
        raise _cli.CliError(f"{src}: slices of {data.shape[-1]}x{data.shape[-2]} pixels are too "
                            f"small to render")
    sp = st.spacing
    if sp is None:
        raise _cli.CliError(f"{src}: the file records no (complete) voxel size; give --spacing "
                            f"Z,Y,X in µm (known: {st.metadata.get('partial_spacing')})")
    return np.ascontiguousarray(data), sp, {"source": str(src), "shape": list(data.shape),
                                            "dtype": str(data.dtype), "notes": notes}


def _faults(args):
    if not (args.fault or args.fault_rate):
        return None
    from ..devices import Faults

    kw: dict = {}
    for kind, vals in args.fault:
        if kind in ONE_FAULTS:
            kw[kind] = vals[0]
        else:
            kw.setdefault(kind, set()).update(vals)
    if args.fault_repeat < 1:
        raise _cli.CliError("--fault-repeat must be at least 1")
    return Faults(**kw, repeat=args.fault_repeat, rates=dict(args.fault_rate),
                  seed=args.fault_seed)


# --------------------------------------------------------------------------
# the command
# --------------------------------------------------------------------------
def _fmt_faults(faults: list[dict]) -> str:
    if not faults:
        return "-"
    parts = []
    for f in faults:
        parts.append(f"{f['kind']}({f['action']})" if f["device"] == "imager"
                     else f"relay:{f['kind']}({f['action']})")
    return ",".join(parts)


def _check_faults_fit(args, n: int) -> None:
    """Injected faults must fall inside the run: frame (or relay step) numbers 0..n-1."""
    for kind, vals in args.fault:
        late = [v for v in vals if v >= n]
        if late:
            raise _cli.CliError(f"--fault {kind}={','.join(map(str, vals))}: the run has {n} "
                                f"slice(s), frames and relay steps 0..{n - 1}; "
                                f"{','.join(map(str, late))} would never happen")


def cmd_acquire(args, *, renderer=None, accumulator_factory=None,
                channel_accumulator_factory=None, report_extra=None,
                banner: str | None = None) -> int:
    """``lscem acquire``. The keywords are for ``lscem acquire --mpi`` on rank 0
    (lscem.cli.mpi): the renderer to use, the Session's ``accumulator_factory`` and
    ``channel_accumulator_factory`` (with ``--channels``), a callable returning extra
    report entries, and a line printed after the banner."""
    from ..outputs import OutputError
    from ..session_outputs import check_session_folder

    # ---- everything is checked before any work
    try:
        out = check_session_folder(args.out, overwrite=args.overwrite)
    except OutputError as e:
        raise _cli.CliError(str(e)) from None
    rec_path = out / "recording.tif"
    usb = args.source == "usb"
    faults = _faults(args)
    if usb and faults is not None:
        raise _cli.CliError("--fault and --fault-rate inject faults into the emulator; they "
                            "do not apply to --source usb")
    if args.threshold is not None and args.mode != "nearest":
        raise _cli.CliError(f"--threshold is nearest's threshold; it does not apply to --mode {args.mode}")
    if args.tf is not None and args.mode != "alpha":
        raise _cli.CliError(f"--tf is alpha's transfer function; it does not apply to --mode {args.mode}")
    if args.window is not None and args.mode == "alpha":
        raise _cli.CliError("--window sets the grey modes' display window; alpha's picture is "
                            "its own colours (set them with --tf)")
    _cli.check_channel_args(args)
    if args.channels is not None:
        _cli.check_channels_mode(args)
        chans = tuple(args.channels)
        if args.source == "phantom" and chans != (0,):
            raise _cli.CliError(f"--channels {','.join(map(str, chans))}: the built-in phantom "
                                "has one channel (0); give a multi-channel --source STACK")
        if usb and chans != tuple(range(len(chans))):
            raise _cli.CliError(f"--channels {','.join(map(str, chans))}: the imager sends its "
                                f"first C detectors in order; with --source usb give "
                                f"--channels {','.join(map(str, range(len(chans))))}")
        if args.inject_motion is not None:
            raise _cli.CliError("--inject-motion moves one channel's slices; it does not "
                                "apply to --channels yet")
    thresholds = _serve.quality_args(args)
    motion = None
    if args.inject_motion is not None:
        if usb:
            raise _cli.CliError("--inject-motion moves the emulator's replayed slices; it does "
                                "not apply to --source usb")
        from ..quality import parse_motion

        try:
            motion = parse_motion(args.inject_motion)
        except ValueError as exc:
            raise _cli.CliError(f"--inject-motion: {exc}") from None
    # the page first, so it is up (and its URL the first line) while the source loads
    viewer_box: dict = {}

    def page_render(request):
        viewer = viewer_box.get("viewer")
        if viewer is None:
            raise ValueError("the overview is not ready yet (no slice acquired)")
        return viewer(request)

    srv = _serve.start_server(args, title="lscem acquire", render=page_render,
                              info={"state": "preparing", "source": args.source})
    try:
        return _acquire(args, out, rec_path, usb, faults, thresholds, motion, srv, viewer_box,
                        renderer=renderer, accumulator_factory=accumulator_factory,
                        channel_accumulator_factory=channel_accumulator_factory,
                        report_extra=report_extra, banner=banner)
    finally:
        if srv is not None:
            srv.stop()


def _acquire(args, out, rec_path, usb, faults, thresholds, motion, srv, viewer_box, *,
             renderer, accumulator_factory, report_extra, banner,
             channel_accumulator_factory=None) -> int:
    from ..devices import DeviceError, DeviceNotFoundError
    from ..session import Session, SessionConfig, open_emulated, open_usb, replay_accumulation
    from ..session_outputs import SessionOutputs
    from ..view import View, ray_geometry

    hub = srv.hub if srv is not None else None
    if hub is not None:
        from ..live import png_bytes
        from ..quality import Thresholds
    stack, spacing, desc = _load_source(args)
    if motion is not None:
        from ..quality import inject_motion

        stack, truth = inject_motion(stack, drift=motion[0], jitter=motion[1],
                                     seed=args.motion_seed)
        desc["injected_motion"] = {"drift_px": list(motion[0]), "jitter_px": motion[1],
                                   "seed": args.motion_seed,
                                   "truth_px": np.asarray(truth).round(4).tolist()}
    z_step = args.z_step or float(spacing[0])
    nstack = None if stack is None else int(stack.shape[-3])
    n = args.slices or (40 if stack is None else nstack)
    if stack is not None and n > nstack:
        raise _cli.CliError(f"--slices {n}: the source holds {nstack} slice(s); the "
                            f"emulator replays recorded slices and never invents more")
    _check_faults_fit(args, n)
    bits = args.bits or (12 if stack is None else _cli.bits_for(stack))
    if stack is not None and bits == 8 and stack.dtype != np.uint8 or \
            stack is not None and bits != 8 and stack.dtype != np.uint16:
        raise _cli.CliError(f"--bits {bits} does not fit the source's {stack.dtype} samples")
    view = _cli.view_from_args(args)
    mode_kw: dict = {}
    channels = None
    if args.channels is not None:
        full = (0.0, float((1 << bits) - 1))
        channels = _cli.channel_settings_from_args(
            args, available=getattr(args, "_channels_available", None), unit=min(spacing),
            source=str(args.source))
        if args.mode != "alpha" and any(w is None for w in channels.windows):
            channels = channels.with_windows([w or full for w in channels.windows])
    if args.threshold is not None and channels is None:
        mode_kw["threshold"] = float(args.threshold)
    if args.tf is not None and channels is None:
        mode_kw["tf"] = _cli.parse_tf(args.tf, min(spacing))
    shading = _cli.shading_from_args(args)
    if shading is not None:
        mode_kw["shading"] = shading
    window = None if args.mode == "alpha" else (
        tuple(args.window) if args.window is not None else (0.0, float((1 << bits) - 1)))
    if channels is not None and window is not None:
        window = tuple(channels.windows[0])      # the first channel's: newest, side view
    cfg = SessionConfig(
        slices=n, interval_s=float(args.interval), step_um=z_step,
        pixel_um=(float(spacing[1]), float(spacing[2])), bits=bits, pacing=args.pacing,
        settle_ms=(args.settle_ms if args.settle_ms is not None else (None if usb else 0)),
        view=view, mode=args.mode, mode_kw=mode_kw,
        overview_view=None if args.no_overview else View(
            rotate=args.overview_rotate, size=tuple(args.overview_size)),
        metadata={"source": desc}, attenuation=args.attenuation,
        quality=not args.no_quality, quality_thresholds=thresholds,
        motion_correct=args.motion_correct, channels=channels)
    try:
        cfg.check()
    except ValueError as exc:
        raise _cli.CliError(str(exc)) from None
    if renderer is None:
        renderer = _cli.renderer_from_args(args)
    try:
        if usb:
            rig = open_usb()
        else:
            rig = open_emulated(stack, interval_s=cfg.interval_s, step_um=z_step,
                                settle_ms=cfg.settle_ms or 0, faults=faults,
                                fifo_depth=args.fifo_depth)
    except DeviceNotFoundError as exc:
        print(f"lscem: error: {str(exc).splitlines()[0]} (without --source usb, lscem acquire "
              f"uses the emulator)", file=sys.stderr)
        return 1
    except DeviceError as exc:
        print(f"lscem: error: {str(exc).splitlines()[0]}", file=sys.stderr)
        return 1

    events: queue.Queue = queue.Queue()
    session = Session(rig.imager, rig.relay, rec_path, cfg, renderer=renderer,
                      backend=rig.backend, overwrite=args.overwrite,
                      accumulator_factory=None if channels is not None else accumulator_factory,
                      channel_accumulator_factory=channel_accumulator_factory,
                      on_render=lambda ev: events.put(("render", ev)),
                      on_overview=lambda fr, nz: events.put(("overview", fr, nz)),
                      on_slice=lambda rec: events.put(("slice", rec)),
                      on_quality=lambda row: events.put(("quality", row)))
    w, h = view.size
    itemsize = 1 if bits == 8 else 2
    nch = 1 if channels is None else len(channels)
    if stack is not None:
        sh, sw = stack.shape[-2:]
    else:
        sh, sw = (cfg.size[1], cfg.size[0]) if cfg.size else (1024, 1024)
    outs = SessionOutputs(out, window=window, mode=cfg.mode, frame_ms=args.frame_ms,
                          image_shape=(h, w, 3) if channels is not None else
                          (h, w, 4) if cfg.mode == "alpha" else (h, w), slices=n,
                          slice_bytes=sh * sw * itemsize * nch, overwrite=args.overwrite,
                          recorded=lambda: session.recording.count if session.recording else 0,
                          raw=args.raw, spacing=spacing, step_um=z_step,
                          data_window=(0.0, float((1 << bits) - 1)))
    printed: set[int] = set()
    interrupted = aborted = False

    def say(line: str) -> None:
        if not args.quiet:
            print(line, flush=True)

    def slice_line(k: int, batch: list | None) -> str:
        r = session.records[k]
        ren = f"{r.render_ms:7.1f} ms" if r.render_ms is not None else "      - ms"
        co = f" (x{len(batch)})" if batch and len(batch) > 1 else ""
        return (f"slice {k + 1:4d}/{n}  z {r.depth_um:8.2f} µm  capture {r.capture_ms:8.1f} ms"
                f"  transfer {r.transfer_ms:6.1f} ms  render {ren}{co}  faults {_fmt_faults(r.faults)}")

    pending: dict[int, list] = {}                 # rendered, waiting for their relay step

    def settled(k: int) -> bool:
        """A slice's line is final once the relay step after it is done (its faults are
        then known); stream pacing steps on the imager's line, the last slice has none."""
        r = session.records[k]
        return r.t_stepped is not None or cfg.pacing == "stream" or k == n - 1

    def flush() -> None:
        for k in sorted(pending):
            if k not in printed and settled(k):
                printed.add(k)
                say(slice_line(k, pending.pop(k)))

    def live_geometry():
        """The live view's rays over the whole planned stack (as the accumulator's)."""
        if outs.geometry is None and session.volume is not None:
            v = session.volume
            outs.geometry = ray_geometry(cfg.view, (max(2, v.global_shape[0]),)
                                         + tuple(v.global_shape[1:]), v.spacing)
        return outs.geometry

    def page_progress(state: str = "acquiring", k: int | None = None) -> None:
        if hub is None:
            return
        recs = session.records
        k = len(recs) if k is None else k
        r = recs[k - 1] if 0 < k <= len(recs) else None
        faults = [f for rr in recs for f in rr.faults]
        hub.progress({"slice": k, "of": n, "depth_um": None if r is None else r.depth_um,
                      "relay": ("stream: steps on the imager's sync line" if cfg.pacing == "stream"
                                else "stepped" if r is not None and r.t_stepped is not None
                                else "stepping" if r is not None else "idle"),
                      "faults": [{"slice": f.get("slice", None), "device": f["device"],
                                  "kind": f["kind"], "action": f["action"]} for f in faults][-50:],
                      "fault_count": len(faults),
                      # what the drivers re-did: frames re-requested, relay steps re-sent
                      "retries": sum(1 for f in faults if f["action"] in ("re-requested",
                                                                          "re-sent")),
                      "rendered": len(outs.frames), "state": state,
                      "shift_px": None if r is None else r.shift_px})

    def handle(item) -> None:
        if item[0] == "slice":
            page_progress()
            return
        if item[0] == "quality":
            row = item[1]
            for w in row.get("warnings") or []:
                say(f"  quality: {w.get('message', w.get('kind'))}")
            if hub is not None:
                hub.quality(row)
            return
        if item[0] == "render":
            ev = item[1]
            if ev.depth is not None:
                live_geometry()
            outs.live(ev.image, ev.nz, ev.depth)
            if hub is not None and ev.nz in outs.frames:
                hub.live(png_bytes(outs.frames[ev.nz]), ev.nz,
                         {"kernel_ms": ev.kernel_ms, "slices": list(ev.slices)})
                if ev.nz in outs.coded:
                    hub.coded(png_bytes(outs.coded[ev.nz]), ev.nz)
                page_progress()
            data = session.volume.data
            if 0 < ev.nz <= len(data):
                if channels is not None:
                    # the newest slice of every channel, blended as the live image is
                    from ..colour import blend_additive

                    cs = session.channel_settings
                    newest = np.stack([v.data[ev.nz - 1] for v in session.volumes]) \
                        if cfg.mode != "alpha" else None
                    outs.newest(blend_additive(newest, cs.colours, cs.windows)
                                if newest is not None else data[ev.nz - 1], ev.nz - 1)
                else:
                    outs.newest(data[ev.nz - 1], ev.nz - 1)
                outs.side(data, ev.nz)
            for k in ev.slices:
                if k not in printed and k < len(session.records):
                    pending[k] = ev.slices
        elif item[0] == "overview":
            fr = item[1]
            outs.overview(fr.image, item[2], fr.depth, fr.geometry)
            if hub is not None and "overview" in outs.last:
                hub.overview(png_bytes(outs.last["overview"]), item[2],
                             {"kernel_ms": float(fr.kernel_ms), "auto": True})
        flush()

    src_name = desc["source"] if desc["source"] in ("phantom", "usb") else Path(desc["source"]).name
    win = f", window {window[0]:g}..{window[1]:g}" if window else ""
    if channels is not None:
        win = (f", channels {','.join(map(str, channels.indices))} ("
               + ",".join(d["colour"] for d in channels.as_dict()["channels"]) + ")")
    say(f"lscem acquire: {rig.source} ({src_name}), {n} slices every {cfg.interval_s:g} s, "
        f"step {z_step:g} µm, {cfg.pacing} pacing, {cfg.mode}{win} "
        f"{view.size[0]}x{view.size[1]} on {renderer.device_info.device} -> {out}/")
    if banner:
        say(banner)
    if hub is not None:
        hub.set_info({"state": "acquiring", "source": desc, "slices": n, "interval_s": cfg.interval_s,
                      "step_um": z_step, "pacing": cfg.pacing, "mode": cfg.mode,
                      "window": None if window is None else list(window),
                      "view": list(view.rotate), "size": list(view.size),
                      "overview_view": {"rotate": list(args.overview_rotate), "zoom": 1.0,
                                        "mode": cfg.overview_mode or cfg.mode,
                                        "window": None if window is None else list(window)},
                      "device": renderer.device_info.device, "out": str(out),
                      "modes": ["mip", "minip", "average", "nearest", "alpha"],
                      "motion_correct": bool(cfg.motion_correct),
                      "channels": None if channels is None else channels.as_dict()["channels"],
                      # as lscem.quality.Thresholds names them (the page reads them)
                      "thresholds": (cfg.quality_thresholds or Thresholds()).as_dict()
                      if cfg.quality else None})
    try:
        try:
            session.start()
        except DeviceError as exc:
            print(f"lscem: error: {str(exc).splitlines()[0]}", file=sys.stderr)
            return 1
        if hub is not None and channels is not None:
            viewer_box["viewer"] = _serve.ChannelOverviewViewer(
                lambda: _cli.renderer_from_args(args), session.volumes,
                cfg.overview_view or View(rotate=args.overview_rotate,
                                          size=tuple(args.overview_size)),
                cfg.overview_mode or cfg.mode, session.render_kw,
                lambda: session.channel_settings, z_range_um=outs.z_range,
                idle=session.render_idle)
        elif hub is not None:
            viewer_box["viewer"] = _serve.OverviewViewer(
                lambda: _cli.renderer_from_args(args), session.volume,
                cfg.overview_view or View(rotate=args.overview_rotate,
                                          size=tuple(args.overview_size)),
                cfg.overview_mode or cfg.mode, session.render_kw, window,
                z_range_um=outs.z_range, idle=session.render_idle)
        while True:
            try:
                try:
                    item = events.get(timeout=0.1)
                except queue.Empty:
                    flush()
                    if not session.running and events.empty():
                        break
                    continue
                handle(item)
            except KeyboardInterrupt:
                if interrupted:
                    aborted = True
                    print("aborting: writing the report (the recording holds every completed "
                          "slice)", file=sys.stderr, flush=True)
                    session.stop()
                    break
                interrupted = True
                print("interrupted: stopping after the slice in progress "
                      "(Ctrl-C again to abort)", file=sys.stderr, flush=True)
                session.stop()
    finally:
        _close_quietly(session, rig)
    while True:                      # what came after the loop (the last quality rows)
        try:
            handle(events.get_nowait())
        except queue.Empty:
            break

    vol = session.volume
    nz = vol.nz if vol is not None else 0
    backfilled: list[int] = []
    try:
        for k in range(len(session.records)):
            if k not in printed:
                say(slice_line(k, pending.get(k) or session.records[k].render_batch))
        if nz and not aborted:
            missing = [c for c in range(1, nz + 1) if c not in outs.frames]
            if missing and not args.no_backfill and session.render_error is None:
                if channels is not None:
                    from ..multichannel import replay_channels

                    mkw = {k: v for k, v in session.render_kw().items()
                           if k in ("ert", "shading")}
                    imgs = {c: (im, None) for c, im in replay_channels(
                        renderer, np.stack([v.data for v in session.volumes]), vol.spacing,
                        vol.capacity, cfg.view, cfg.mode, missing,
                        session.channel_settings, **mkw).items()}
                else:
                    imgs = replay_accumulation(renderer, vol.data, vol.spacing, vol.capacity,
                                               cfg.view, cfg.mode, missing,
                                               mode_kw=session.render_kw(), with_depth=True)
                for c, (im, dep) in imgs.items():
                    if dep is not None:
                        live_geometry()
                    outs.live(im, c, dep)
                backfilled = sorted(imgs)
            outs.animation()
            if cfg.overview_view is not None and nz >= 2 and session.overview_nz < nz \
                    and session.render_error is None and "overview" not in outs.disabled:
                fr = session.render()
                outs.overview(fr.image, nz, fr.depth, fr.geometry)
            outs.montage()
    except KeyboardInterrupt:
        aborted = interrupted = True
        print("aborting: writing the report", file=sys.stderr, flush=True)
    extra = {"source": desc, "backfilled": backfilled, "interrupted": interrupted,
             "aborted": aborted}
    if report_extra is not None:
        extra.update(report_extra())
    if hub is not None:
        extra["live_page"] = {"url": srv.url.split("?")[0], "viewer_changes": hub.viewer_changes()}
    outs.close()
    report_error = outs.write_report(session, recording=rec_path, extra=extra)
    rep = session.report(outs.outputs(rec_path), {**extra, **outs.report_fields()})
    tot = rep["totals"]
    ren = rep["renders"]
    print(f"{tot['slices']}/{n} slices in {tot['capture_wall_s']:.2f} s "
          f"({tot['slices_per_s']:.2f} slices/s); {tot['faults']} fault events; "
          f"{ren['coalesced_updates']} coalesced renders ({ren['coalesced_slices']} slices"
          f"{', backfilled' if backfilled else ''}); outputs in {out}/", flush=True)
    status = 0
    if report_error:
        print(f"lscem: error: {report_error}", file=sys.stderr)
        status = 1
    for lost in outs.lost:
        print(f"lscem: error: gave up {lost['output']}: {lost['reason']} -- the recording "
              f"keeps every slice", file=sys.stderr)
        status = 1
    err = session.error
    if err is not None:
        print(f"lscem: error: {err['type']}: {err['message']} -- kept the {err['slices_kept']} "
              f"completed slice(s) of {n} in {rec_path}", file=sys.stderr)
        status = 1
    q = rep.get("quality") or {}
    if q.get("dropped"):
        print(f"quality: {q['dropped']} of {q.get('submitted', nz)} slices not measured (the "
              f"monitor fell behind the capture; session.json lists them)", flush=True)
    att = rep.get("attenuation") or {}
    if att.get("mode", "off") != "off":
        gains = att.get("gains") or [1.0]
        mu = att.get("mu_per_um")
        print(f"attenuation {att['mode']}: mu {'-' if mu is None else f'{mu:.4g}'} /µm, gains "
              f"{min(gains):.3g}..{max(gains):.3g}"
              f"{', capped at ' + format(att['max_gain'], 'g') if att.get('capped') else ''}"
              f" (the recording keeps the raw slices)", flush=True)
    if session.render_error is not None:
        print(f"lscem: error: rendering failed: {session.render_error['type']}: "
              f"{session.render_error['message']} -- all {nz} slices are in {rec_path}",
              file=sys.stderr, flush=True)
        if getattr(getattr(renderer, "rt", None), "broken", None):
            # a stalled device pipeline: its blocked tasks would keep a normal exit
            # waiting forever; everything is written, so leave at once
            sys.stdout.flush()
            os._exit(1)
        status = 1
    if interrupted and status == 0:
        print(f"lscem: interrupted after {nz} of {n} slices (kept in {rec_path})",
              file=sys.stderr)
        status = 130
    if hub is not None:
        _page_end(args, srv, hub, page_progress, rep, status, outs, session, rec_path, extra)
    return status


def _page_end(args, srv, hub, page_progress, rep, status, outs, session, rec_path, extra):
    """The report on the page, then --serve-linger; a view changed meanwhile is added to
    session.json."""
    state = "done" if status == 0 else ("stopped" if status == 130 else "error")
    try:
        page_progress(state)
        hub.report(rep)
        linger = float(args.serve_linger or 0.0)
        if linger > 0:
            print(f"the page stays up {linger:g} s: {srv.url}", file=sys.stderr, flush=True)
            seen = len(hub.viewer_changes())
            srv.linger(linger)
            if len(hub.viewer_changes()) != seen:
                extra["live_page"]["viewer_changes"] = hub.viewer_changes()
                outs.write_report(session, recording=rec_path, extra=extra)
    except KeyboardInterrupt:
        pass


def _close_quietly(session, rig) -> None:
    """Close the session and the devices, even through a further Ctrl-C."""
    for close in (session.close, rig.close):
        for _ in range(3):
            try:
                close()
                break
            except KeyboardInterrupt:
                continue
