"""The live page on the command line: ``--serve`` for ``lscem acquire`` and ``lscem view``.

::

    lscem acquire --serve 8080                      # http://127.0.0.1:8080/ while acquiring
    lscem acquire --serve 0.0.0.0:8080              # on the network: a token is printed in the URL
    lscem view lscem-out/recording.tif --serve 0    # the same page for a finished stack
    lscem view stack.tif --json                     # no page: the quality report as JSON

The page and its server are :mod:`lscem.live`; this module feeds it: the live image,
progress and quality rows from a session (or a finished stack), and an
:class:`OverviewViewer` that re-renders the overview for the page on its own OpenCL
context, from a copy of the growing volume, at low priority (it waits for the session's
render thread to be idle, at most ``max_wait_s``), so capture and the live image never
wait on the viewer.  See docs/live.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import threading
import time
from pathlib import Path

import numpy as np

from . import common as _cli

__all__ = ["add_serve_args", "start_server", "OverviewViewer",
           "add_view_parser", "cmd_view", "quality_args"]


# --------------------------------------------------------------------------
# arguments
# --------------------------------------------------------------------------
def _address(text: str):
    from ..live import parse_serve_address

    try:
        return parse_serve_address(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_serve_args(p, *, group=None, view: bool = False) -> None:
    g = group or p.add_argument_group("live page")
    g.add_argument("--serve", type=_address, default=None, metavar="[HOST:]PORT",
                   help="serve the live page at http://HOST:PORT/ (HOST default 127.0.0.1; "
                        "PORT 0 picks a free one); the URL is the first line on stdout. Bound "
                        "beyond loopback, the page needs a token (see --serve-token)")
    g.add_argument("--serve-token", default=None, metavar="TOKEN",
                   help="the page's access token (default: none on loopback, a random one "
                        "printed in the URL elsewhere)")
    g.add_argument("--serve-linger", type=_cli.nonneg, default=None if view else 0.0, metavar="S",
                   help=("serve S seconds, then exit (default: until Ctrl-C)" if view else
                         "keep the page up S seconds after the session ends (default 0)"))


def add_quality_args(p, *, group=None, acquire: bool = True) -> None:
    g = group or p.add_argument_group("quality monitor")
    if acquire:
        g.add_argument("--no-quality", action="store_true",
                       help="no online quality monitor (shift, focus, SNR, saturation, mean "
                            "signal per slice; see docs/quality.md)")
        g.add_argument("--motion-correct", action="store_true",
                       help="shift each slice by its estimated in-plane shift (accumulated "
                            "against slice 0) before compositing; the recording keeps the raw "
                            "slice and stores the shift")
        g.add_argument("--inject-motion", default=None, metavar="DY,DX[,JITTER]",
                       help="emulator: probe motion replayed into the source, drift in pixels "
                            "per slice and random jitter (std, pixels), seeded by --motion-seed")
        g.add_argument("--motion-seed", type=int, default=0, help="seed of --inject-motion's jitter")
    g.add_argument("--quality-thresholds", default=None, metavar="K=V,...",
                   help="warning thresholds, e.g. shift=3,focus=0.5,saturated=0.01,snr=2 "
                        "(docs/quality.md; default: its table)")


def quality_args(args):
    """The Thresholds --quality-thresholds asks for (None: defaults); CliError if bad."""
    text = getattr(args, "quality_thresholds", None)
    if text is None:
        return None
    from ..quality import Thresholds

    try:
        return Thresholds.parse(text)
    except ValueError as exc:
        raise _cli.CliError(f"--quality-thresholds: {exc}") from None


def start_server(args, *, title: str, info: dict, render=None):
    """The LiveServer that ``--serve`` asks for, started, its URL printed first (even
    with --quiet); None without --serve.  CliError if it cannot bind."""
    if getattr(args, "serve", None) is None:
        return None
    from ..live import LiveHub, LiveServer, ServeError

    host, port = args.serve
    hub = LiveHub(title=title, info=info)
    srv = LiveServer(hub, host=host, port=port, token=args.serve_token, render=render)
    try:
        srv.start()
    except ServeError as exc:
        raise _cli.CliError(f"--serve: {exc}") from None
    print(srv.url, flush=True)
    return srv


# --------------------------------------------------------------------------
# the page's overview
# --------------------------------------------------------------------------
class OverviewViewer:
    """Renders the page's turnable overview (``render(request) -> (png, info)`` of
    :class:`lscem.live.LiveServer`).

    Parameters
    ----------
    make_renderer : callable
        Returns the viewer's own Renderer (built on the first request: its own OpenCL
        context and queue, so it never shares a queue with the live image).
    source : lscem.Volume
        The (growing) volume; slices present are copied into the viewer's own volume
        under its lock, so an append never changes what is being rendered.
    base_view : lscem.View
        The overview's view; a request replaces its rotation and zoom.
    mode : str
        Default mode; ``kw_for(mode)`` gives the mode parameters (the session's).
    window : (lo, hi) or None
        Default display window of the grey modes.
    idle : threading.Event, optional
        Set while the session's render thread waits for work; the viewer waits for it
        up to ``max_wait_s`` before each render (low priority).
    """

    def __init__(self, make_renderer, source, base_view, mode: str, kw_for, window, *,
                 z_range_um=None, idle: threading.Event | None = None,
                 max_wait_s: float = 0.25):
        self.make_renderer, self.source, self.base_view = make_renderer, source, base_view
        self.mode, self.kw_for, self.window = mode, kw_for, window
        self.idle, self.max_wait_s = idle, float(max_wait_s)
        self.z_range_um = z_range_um
        self._renderer = None
        self._vol = None
        self.renders = 0

    def _volume(self):
        from ..volume import Volume

        src = self.source
        with src.lock:
            nz = src.nz
            if self._vol is None:
                self._vol = Volume.growing(src.shape[1:], max(2, src.capacity), src.dtype,
                                           src.spacing)
            for k in range(self._vol.nz, nz):
                self._vol.append(src.data[k])
        return self._vol

    def _tf(self, text, spacing):
        try:
            return _cli.parse_tf(text, min(spacing))
        except (_cli.CliError, ValueError, OSError) as exc:
            raise ValueError(f"transfer function {text!r}: {exc}") from None

    def __call__(self, request: dict):
        grey, coded, info = self.pictures(request)
        return (coded if coded is not None else grey), info

    def pictures(self, request: dict):
        """(grey PNG, depth-coded PNG or None, info) of one render."""
        from ..live import png_bytes
        from ..outputs import display_u8
        from ..pictures import depth_coded, with_depth_legend

        if self.idle is not None:
            self.idle.wait(self.max_wait_s)
        vol = self._volume()
        if vol.nz < 1:
            raise ValueError("no slice acquired yet")
        if self._renderer is None:
            self._renderer = self.make_renderer()
        mode = request.get("mode") or self.mode
        view = dataclasses.replace(
            self.base_view,
            rotate=tuple(float(a) for a in (request.get("rotate") or self.base_view.rotate)),
            zoom=float(request.get("zoom") or self.base_view.zoom))
        kw = dict(self.kw_for(mode))
        if mode == "alpha" and request.get("tf"):
            kw["tf"] = self._tf(request["tf"], vol.spacing)
        if mode == "nearest" and kw.get("threshold") is None:
            kw["threshold"] = float(self._renderer.default_threshold(vol))
        if mode == "alpha" and kw.get("tf") is None:
            kw["tf"] = self._renderer.default_tf(vol)
        t = time.perf_counter()
        fr = self._renderer.render(vol, view, mode, **kw)
        ms = 1e3 * (time.perf_counter() - t)
        window = request.get("window") or self.window
        coded = None
        if fr.image.ndim == 3:
            pic = display_u8(fr.image, None)
        else:
            if window is None:
                from ..outputs import default_window

                window = default_window(fr.image)
            window = (float(window[0]), float(window[1]))
            pic = display_u8(fr.image, window)
            if fr.depth is not None and mode in ("mip", "minip") and self.z_range_um:
                z_um = fr.geometry.sample_z(fr.depth) * vol.spacing[0]
                coded = with_depth_legend(depth_coded(fr.image, z_um, window, self.z_range_um),
                                          self.z_range_um)
        self.renders += 1
        return png_bytes(pic), None if coded is None else png_bytes(coded), {"nz": int(vol.nz), "mode": mode, "kernel_ms": float(fr.kernel_ms),
                                "render_ms": ms, "rotate": list(view.rotate),
                                "zoom": view.zoom,
                                "window": None if window is None else list(window)}


class ChannelOverviewViewer(OverviewViewer):
    """:class:`OverviewViewer` of several channels (lscem.multichannel): ``sources`` one
    (growing) volume per channel, ``settings`` their ChannelSettings (or a callable that
    returns the settings in use); every render is every channel's, blended in colour (a
    grey mode; alpha with one channel).  The page's ``window`` does not apply (each
    channel has its own)."""

    def __init__(self, make_renderer, sources, base_view, mode: str, kw_for, settings, **kw):
        super().__init__(make_renderer, sources[0], base_view, mode, kw_for, None, **kw)
        self.sources = list(sources)
        self.settings = settings
        self._vols = None

    def _volumes(self):
        from ..volume import Volume

        srcs = self.sources
        if self._vols is None:
            self._vols = [Volume.growing(s.shape[1:], max(2, s.capacity), s.dtype, s.spacing)
                          for s in srcs]
        nz = min(s.nz for s in srcs)           # a slice counts once every channel has it
        for src, vol in zip(srcs, self._vols):
            with src.lock:
                for k in range(vol.nz, nz):
                    vol.append(src.data[k])
        return self._vols

    def pictures(self, request: dict):
        from ..live import png_bytes
        from ..multichannel import render_channels

        if self.idle is not None:
            self.idle.wait(self.max_wait_s)
        vols = self._volumes()
        if vols[0].nz < 1:
            raise ValueError("no slice acquired yet")
        if self._renderer is None:
            self._renderer = self.make_renderer()
        mode = request.get("mode") or self.mode
        if mode == "alpha" and len(vols) > 1:
            raise ValueError(f"alpha with {len(vols)} channels needs the kernels' "
                             f"multi-channel build (issue 13); choose a grey mode")
        view = dataclasses.replace(
            self.base_view,
            rotate=tuple(float(a) for a in (request.get("rotate") or self.base_view.rotate)),
            zoom=float(request.get("zoom") or self.base_view.zoom))
        kw = {k: v for k, v in self.kw_for(mode).items() if k in ("ert", "shading")}
        settings = self.settings() if callable(self.settings) else self.settings
        t = time.perf_counter()
        cf = render_channels(self._renderer, vols, view, mode, settings, **kw)
        ms = 1e3 * (time.perf_counter() - t)
        self.renders += 1
        return png_bytes(cf.rgb8), None, {
            "nz": int(vols[0].nz), "mode": mode, "kernel_ms": float(cf.kernel_ms),
            "render_ms": ms, "rotate": list(view.rotate), "zoom": view.zoom, "window": None,
            "channels": cf.settings.as_dict()["channels"]}


# --------------------------------------------------------------------------
# lscem view
# --------------------------------------------------------------------------
def add_view_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "view", help="the live page (--serve) or the quality report (--json) of a finished stack",
        description="Serve the acquisition page for a finished stack or recording: the full "
                    "render as the live image, a turnable overview, the quality metrics of "
                    "every slice and, beside a recording, its session report. Without "
                    "--serve, print the quality report.")
    p.add_argument("stack", metavar="STACK|recording.tif", nargs="?", default=None,
                   help="TIFF / OME-TIFF / LSM / .npy stack, or an lscem recording (default: "
                        "the built-in phantom)")
    p.add_argument("--json", action="store_true",
                   help="print the quality report (every slice's row and the summary) as JSON")
    p.add_argument("--overview-rotate", type=_cli._rotate, default=(30.0, 20.0, 0.0),
                   metavar="AX,AY,AZ", help="the overview's first rotation (default 30,20,0)")
    add_serve_args(p, view=True)
    add_quality_args(p, acquire=False)
    _cli.add_input_args(p)
    _cli.add_view_args(p)
    _cli.add_render_args(p)
    p.set_defaults(func=cmd_view)
    return p


def cmd_view(args) -> int:
    from ..session import mode_kw_for
    from ..view import View

    thresholds = quality_args(args)
    _recording_channels(args)
    if getattr(args, "channels", None) is not None:
        return _view_channels(args, thresholds)
    vol, desc = _cli.load_input(args)
    # the mode's options checked as lscem render checks them, before any work
    opts = _cli.mode_options(args, vol, default_window=False)
    data = vol.data
    nz = int(vol.nz if not vol.single_plane else 1)
    bits = _cli.bits_for(data)
    src = Path(args.stack) if args.stack else Path("phantom")
    report = _session_report_beside(args, src)
    rows, summary = _quality_rows(data[:nz], vol.spacing, bits, thresholds)
    if not getattr(args, "serve", None):
        print(json.dumps({"source": desc, "quality": {**summary, "rows": rows}}, indent=1,
                         default=float))
        return 0

    view = _cli.view_from_args(args)
    mode = args.mode
    kw = {k: v for k, v in opts.items() if k != "window" and v is not None}
    window = opts["window"]
    if window is None and mode != "alpha" and data.dtype.kind == "u":
        window = (0.0, float((1 << bits) - 1))

    def kw_for(m):
        return mode_kw_for(kw, m)

    renderer = _cli.renderer_from_args(args)
    z_range = (0.0, max(1e-6, (nz - 1) * vol.spacing[0]))
    viewer = OverviewViewer(lambda: _cli.renderer_from_args(args), vol,
                            View(rotate=args.overview_rotate, size=tuple(args.size)), mode,
                            kw_for, window, z_range_um=z_range)
    info = {"source": desc, "slices": nz, "step_um": vol.spacing[0], "mode": mode,
            "window": None if window is None else list(window), "view": list(view.rotate),
            "size": list(view.size), "device": renderer.device_info.device,
            "modes": ["mip", "minip", "average", "nearest", "alpha"],
            "thresholds": summary.get("thresholds"), "finished": True,
            "overview_view": {"rotate": list(args.overview_rotate), "zoom": 1.0, "mode": mode,
                              "window": None if window is None else list(window)}}
    srv = start_server(args, title=f"lscem view: {src.name}", info=info, render=viewer)
    hub = srv.hub
    try:
        live = OverviewViewer(lambda: renderer, vol, view, mode, kw_for, window,
                              z_range_um=z_range)
        grey, coded, linfo = live.pictures({"rotate": list(view.rotate), "zoom": view.zoom})
        hub.live(grey, nz, linfo)
        if coded is not None:
            hub.coded(coded, nz, linfo)
        png, oinfo = viewer({"rotate": list(args.overview_rotate), "zoom": 1.0})
        hub.overview(png, nz, oinfo)
        for row in rows:
            hub.quality(row)
        hub.progress({"slice": nz, "of": nz, "depth_um": (nz - 1) * vol.spacing[0],
                      "state": "done", "faults": [], "retries": 0})
        hub.report(report if report is not None else
                   {"source": desc, "quality": summary, "note": "a finished stack: no session "
                    "report (lscem acquire writes one beside recording.tif)"})
        print(f"serving {src.name} ({nz} slices); Ctrl-C to stop", file=sys.stderr, flush=True)
        try:
            if args.serve_linger is not None:
                srv.linger(args.serve_linger)
            else:
                while srv.running:
                    srv.linger(3600.0)
        except KeyboardInterrupt:
            pass
    finally:
        srv.stop()
    return 0


def _session_report_beside(args, src: Path) -> dict | None:
    """The session report (session.json) beside a recording.tif, or None."""
    beside = src.parent / "session.json"
    if args.stack and beside.is_file() and src.name == "recording.tif":
        try:
            return json.loads(beside.read_text())
        except (OSError, ValueError):
            return None
    return None


def _quality_rows(data: np.ndarray, spacing, bits, thresholds) -> tuple[list, dict]:
    """The quality monitor's rows and summary of every slice of ``data`` (z, y, x); float
    stacks are scaled to 16 bits' range for the metrics."""
    qdata = data
    if data.dtype.kind == "f":
        lo, hi = float(data.min()), float(data.max())
        qdata = np.rint((data - lo) / ((hi - lo) or 1.0) * 65535.0).astype(np.uint16)
    from ..quality import QualityMonitor

    nz = int(data.shape[0])
    mon = QualityMonitor(bits=bits, pixel_um=(spacing[1], spacing[2]),
                         thresholds=thresholds, maxsize=max(2, nz + 1))
    for k in range(nz):
        mon.submit(k, k * spacing[0], qdata[k])
    mon.close()
    return list(mon.rows), dict(mon.summary())


def _recording_channels(args) -> None:
    """A multi-channel lscem recording viewed without --channel/--channels: all of its
    channels, in the colours its session used (session.json beside it) unless --colors."""
    if args.stack is None or getattr(args, "channels", None) is not None \
            or getattr(args, "channel", None) is not None:
        return
    from ..recording import RecordingError, recording_channels

    try:
        n = recording_channels(args.stack)
    except (RecordingError, OSError, ValueError):
        return
    if n <= 1:
        return
    args.channels = tuple(range(n))
    beside = Path(args.stack).parent / "session.json"
    if args.colors is None and beside.is_file():
        try:
            chans = (json.loads(beside.read_text()).get("config") or {}).get("channels") or []
            cols = tuple(tuple(float(v) for v in c["rgb"]) for c in chans)
            if len(cols) == n:
                args.colors = cols
            wins = [c.get("window") for c in chans]
            if len(wins) == n and all(wins) and args.window is None and args.mode != "alpha":
                args.window_all = [tuple(float(v) for v in w) for w in wins]
                args.window = args.window_all[-1]
        except (OSError, ValueError, KeyError, TypeError):
            pass


def _view_channels(args, thresholds) -> int:
    """``lscem view`` of several channels: the blend as the live image and the overview;
    quality on the first channel in --channels order."""
    from ..session import mode_kw_for
    from ..view import View
    from ..volume import Volume
    from .channels import channel_meta

    cs, settings = _cli.load_channels(args)
    first = cs.data[0]
    nz = int(first.shape[0])
    bits = _cli.bits_for(first)
    src = Path(args.stack) if args.stack else Path("phantom")
    desc = {"input": str(src), "shape": list(cs.shape), "dtype": str(cs.data.dtype),
            "spacing": list(cs.spacing), **channel_meta(settings),
            "quality_channel": settings.indices[0]}
    report = _session_report_beside(args, src)
    rows, summary = _quality_rows(first, cs.spacing, bits, thresholds)
    if not getattr(args, "serve", None):
        print(json.dumps({"source": desc, "channels": settings.as_dict()["channels"],
                          "quality": {**summary, "rows": rows}}, indent=1, default=float))
        return 0
    view = _cli.view_from_args(args)
    mode = args.mode
    kw = {"shading": _cli.shading_from_args(args)}
    kw = {k: v for k, v in kw.items() if v is not None}

    def kw_for(m):
        return mode_kw_for(kw, m)

    vols = [Volume(cs.data[k], cs.spacing) for k in range(cs.n_channels)]
    renderer = _cli.renderer_from_args(args)
    z_range = (0.0, max(1e-6, (nz - 1) * cs.spacing[0]))
    viewer = ChannelOverviewViewer(lambda: _cli.renderer_from_args(args), vols,
                                   View(rotate=args.overview_rotate, size=tuple(args.size)),
                                   mode, kw_for, settings, z_range_um=z_range)
    info = {"source": desc, "slices": nz, "step_um": cs.spacing[0], "mode": mode,
            "window": None, "view": list(view.rotate), "size": list(view.size),
            "device": renderer.device_info.device,
            "modes": ["mip", "minip", "average", "nearest"] + (
                ["alpha"] if cs.n_channels == 1 else []),
            "thresholds": summary.get("thresholds"), "finished": True,
            "channels": settings.as_dict()["channels"],
            "overview_view": {"rotate": list(args.overview_rotate), "zoom": 1.0, "mode": mode,
                              "window": None}}
    srv = start_server(args, title=f"lscem view: {src.name}", info=info, render=viewer)
    hub = srv.hub
    try:
        live = ChannelOverviewViewer(lambda: renderer, vols, view, mode, kw_for, settings,
                                     z_range_um=z_range)
        rgb, _, linfo = live.pictures({"rotate": list(view.rotate), "zoom": view.zoom})
        hub.live(rgb, nz, linfo)
        png, oinfo = viewer({"rotate": list(args.overview_rotate), "zoom": 1.0})
        hub.overview(png, nz, oinfo)
        for row in rows:
            hub.quality(row)
        hub.progress({"slice": nz, "of": nz, "depth_um": (nz - 1) * cs.spacing[0],
                      "state": "done", "faults": [], "retries": 0})
        hub.report(report if report is not None else
                   {"source": desc, "quality": summary, "note": "a finished stack: no session "
                    "report (lscem acquire writes one beside recording.tif)"})
        print(f"serving {src.name} ({nz} slices, {cs.n_channels} channels); Ctrl-C to stop",
              file=sys.stderr, flush=True)
        try:
            if args.serve_linger is not None:
                srv.linger(args.serve_linger)
            else:
                while srv.running:
                    srv.linger(3600.0)
        except KeyboardInterrupt:
            pass
    finally:
        srv.stop()
    return 0
