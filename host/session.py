"""The acquisition session: capture, record, accumulate and render, online.

One :class:`Session` runs the seed system's loop on an imager and a relay switchbox
(:mod:`lscem.devices`, real hardware or the emulator)::

    rig = open_emulated(stack, interval_s=0.0)           # or open_usb()
    cfg = SessionConfig(slices=40, interval_s=0.0, step_um=3.0)
    with Session(rig.imager, rig.relay, "run.tif", cfg, backend=rig.backend) as s:
        s.wait()                                          # or s.stop() at any time
    report = s.report()                                   # JSON-serialisable dict
    s.set_view(View(rotate=(30, 20, 0)))                  # the volume stays renderable

Threads
-------
*capture* (one per session): asks the imager for the next slice, appends it to the
:class:`~lscem.recording.Recording` (written and ``fsync``-ed before anything else
happens to it), then to the growing :class:`~lscem.volume.Volume`, then (host pacing)
steps the relay and waits for its acknowledgement.  It never waits for rendering.

*render* (one per session): whenever the volume holds slices it has not composited,
runs :meth:`Accumulator.update <lscem.accumulate.Accumulator.update>`, which absorbs
*every* slice appended since the previous update.  So while slice k is composited,
slice k+1 is being captured; if rendering falls behind, several slices are absorbed by
one update ("coalesced") -- none is skipped -- and the report counts it.  Between
updates it refreshes the overview (a full :meth:`Renderer.render
<lscem.render.Renderer.render>` of the volume so far, with its own view) at most every
``overview_every_s`` seconds, and once more at the end.

The caller's thread is free: :meth:`Session.wait`, :meth:`Session.stop` and the
callbacks (``on_slice`` from the capture thread, ``on_render`` and ``on_overview``
from the render thread; keep them short) are how it follows the session.

Faults
------
The drivers recover what they can (re-requests, reordering, relay re-sends) and record
:class:`~lscem.devices.errors.FaultEvent` s, which the report lists per slice.  An
unrecoverable :class:`~lscem.devices.errors.DeviceError` (disconnect, a frame that
cannot be received intact, a relay that never acknowledges) ends the capture: the
report's ``error`` names it, and every slice completed before it is in the recording,
the volume and the rendered images.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import math
import statistics
import shutil
import threading
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from .view import View
from .volume import Volume

__all__ = ["SessionConfig", "Session", "SliceRecord", "Rig", "open_emulated", "open_usb",
           "replay_accumulation", "mode_kw_for", "REPORT_FORMAT"]

#: ``lscem_session`` value of every report.
REPORT_FORMAT = 1


# --------------------------------------------------------------------------
# configuration
# --------------------------------------------------------------------------
@dataclasses.dataclass
class SessionConfig:
    """What a session does.

    Attributes
    ----------
    slices : int
        Slices to acquire (the volume's capacity).
    interval_s : float
        Slice period: the emulator's capture cadence (:func:`open_emulated`), and for
        any device the shortest time between the starts of two captures (the host waits
        if the device is faster; the real imager takes about 1.4 s per slice).
    step_um : float
        Relay increment in µm: the depth step between slices and the volume's z spacing.
    pixel_um : (float, float)
        Pixel size (y, x) in µm: the volume's y and x spacing.
    bits : int
        Imager sample depth: 8 (uint8) or 12 / 16 (uint16).
    size : (int, int) or None
        Slice (width, height); None: the imager's full sensor.
    pacing : {"host", "stream"}
        "host": arm one capture, receive it, command the relay step and wait for its
        acknowledgement, repeat (the seed system's loop; relay faults are detected per
        step).  "stream": arm all captures at once and let the relay step on the
        imager's sync line after each completed capture (auto-step); the imager's FIFO
        absorbs host hiccups.
    settle_ms : int or None
        Relay interval (step command or capture to completed move) in ms; None leaves
        the relay's setting.
    zero_depth : bool
        Make the relay's position at the start depth 0 (ZERO), so slice k is at
        ``k * step_um``.
    view : View
        Accumulation view (the live image).
    mode : str
        Compositing mode (:data:`lscem.params.MODES`).
    mode_kw : dict
        ``threshold`` / ``tf`` / ``ert``; defaults (nearest's Otsu threshold, alpha's
        transfer function) are resolved from the slices present at the first render
        and then kept for the whole session (and reported).
    overview_view : View or None
        View of the overview render; None: no overview.
    overview_mode : str or None
        Its mode (default: ``mode``).
    overview_every_s : float or None
        Shortest time between overview refreshes; None: ``max(interval_s, 0.5)``.
    metadata : dict
        Extra JSON-serialisable information stored in the recording and the report.
    attenuation : {"off", "auto"} or float
        Depth-attenuation compensation (:mod:`lscem.attenuation`): "off" (default: the
        volume holds the data as measured), "auto" (a causal fit of signal against
        depth) or a fixed ``mu`` in 1/µm (gain ``exp(mu * z)``).  The gain is applied as
        each slice enters the volume (so the live image, the overview and MPI ranks see
        compensated slices); the recording keeps the raw slices; each slice's gain is in
        its report record and the report's ``attenuation`` section.
    quality : bool
        Run the online quality monitor (:mod:`lscem.quality`): per slice, on its own
        thread off the capture path, the in-plane shift against the previous slice, a
        focus measure, noise and SNR, the saturated fraction and the mean signal,
        checked against ``quality_thresholds``.  Rows it cannot keep up with are
        dropped (bounded queue) and counted in the report.
    quality_thresholds : lscem.quality.Thresholds or str or None
        The warning thresholds (a Thresholds, its ``parse`` text, or None: defaults).
    motion_correct : bool
        Shift each slice by its estimated in-plane shift, accumulated against slice 0,
        before it enters the volume (so the live image, the overview and MPI ranks see
        registered slices).  The shift is estimated on the capture thread before the
        slice is recorded; the recording keeps the raw slice and stores the shift in
        its slice JSON (``shift_px``, :func:`lscem.recording.read_slice_info`).
    channels : lscem.channels.ChannelSettings or None
        Several channels per slice (issue 13; :mod:`lscem.multichannel`): the imager is
        configured for ``len(channels)`` channels (its first C detectors, which must be
        within its ``max_channels``), the recording holds C pages per slice, there is one
        growing volume per channel (:attr:`Session.volumes`), the live image and the
        overview are the channels blended in colour (grey modes only: alpha needs one
        channel), and quality and motion are measured on the first channel in
        ``channels`` order.  None (default): one channel, as before.
    """

    slices: int = 40
    interval_s: float = 1.4
    step_um: float = 3.0
    pixel_um: tuple[float, float] = (0.5, 0.5)
    bits: int = 12
    size: tuple[int, int] | None = None
    pacing: str = "host"
    settle_ms: int | None = 0
    zero_depth: bool = True
    view: View = dataclasses.field(default_factory=lambda: View(size=(512, 512)))
    mode: str = "mip"
    mode_kw: dict = dataclasses.field(default_factory=dict)
    overview_view: View | None = dataclasses.field(
        default_factory=lambda: View(rotate=(30.0, 20.0, 0.0), size=(512, 512)))
    overview_mode: str | None = None
    overview_every_s: float | None = None
    metadata: dict = dataclasses.field(default_factory=dict)
    attenuation: str | float = "off"
    quality: bool = True
    quality_thresholds: Any = None
    motion_correct: bool = False
    channels: Any = None

    def check(self) -> None:
        from . import params as _params
        from .attenuation import parse_mode

        self.attenuation = parse_mode(self.attenuation)   # ValueError on a bad value
        if isinstance(self.quality_thresholds, str):
            from .quality import Thresholds

            self.quality_thresholds = Thresholds.parse(self.quality_thresholds)

        if not 1 <= int(self.slices) <= 0xFFFF:
            raise ValueError(f"slices must be in 1..65535, got {self.slices}")
        if not (math.isfinite(self.interval_s) and self.interval_s >= 0):
            raise ValueError(f"interval_s must be >= 0, got {self.interval_s}")
        if not (math.isfinite(self.step_um) and self.step_um > 0):
            raise ValueError(f"step_um must be > 0, got {self.step_um}")
        # the relay reports depths as int32 nanometres (devices/protocol.py)
        deepest_nm = self.step_um * 1000.0 * int(self.slices)
        if deepest_nm >= 2 ** 31:
            raise ValueError(f"a z step of {self.step_um:g} µm over {int(self.slices)} slices "
                             f"reaches {deepest_nm / 1000:g} µm, beyond the relay's depth range "
                             f"({(2 ** 31 - 1) / 1000:g} µm: depths are int32 nanometres)")
        if self.bits not in (8, 12, 16):
            raise ValueError(f"bits must be 8, 12 or 16, got {self.bits}")
        if self.pacing not in ("host", "stream"):
            raise ValueError(f"pacing must be 'host' or 'stream', got {self.pacing!r}")
        if self.settle_ms is not None and not 0 <= int(self.settle_ms) <= 0xFFFF:
            raise ValueError(f"settle_ms must be in 0..65535, got {self.settle_ms}")
        for m in (self.mode, self.overview_mode or self.mode):
            if m not in _params.MODES:
                raise ValueError(f"unknown mode {m!r}; choose from {', '.join(_params.MODES)}")
        unknown = set(self.mode_kw) - {"threshold", "tf", "ert", "shading"}
        if unknown:
            raise ValueError(f"unknown mode parameters {sorted(unknown)}")
        if self.channels is not None:
            from .channels import ChannelSettings

            if not isinstance(self.channels, ChannelSettings):
                raise ValueError("channels must be a lscem.channels.ChannelSettings")
            if len(self.channels) > 1 and self.mode_kw.get("shading") is not None:
                raise ValueError(f"shading takes one channel, not {len(self.channels)}: the "
                                 f"kernels build no per-channel gradients (docs/channels.md)")
        if not isinstance(self.view, View) or not (
                self.overview_view is None or isinstance(self.overview_view, View)):
            raise ValueError("view and overview_view must be lscem.View objects")

    @property
    def overview_period_s(self) -> float:
        if self.overview_every_s is not None:
            return max(0.0, float(self.overview_every_s))
        return max(float(self.interval_s), 0.5)

    def as_dict(self) -> dict:
        return {
            "slices": int(self.slices), "interval_s": float(self.interval_s),
            "step_um": float(self.step_um), "pixel_um": [float(p) for p in self.pixel_um],
            "bits": int(self.bits), "size": list(self.size) if self.size else None,
            "pacing": self.pacing, "settle_ms": self.settle_ms, "zero_depth": self.zero_depth,
            "mode": self.mode, "mode_kw": _jsonable_kw(self.mode_kw),
            "view": _view_dict(self.view),
            "overview_view": _view_dict(self.overview_view) if self.overview_view else None,
            "overview_mode": self.overview_mode or self.mode,
            "overview_every_s": self.overview_period_s,
            "attenuation": self.attenuation,
            "quality": bool(self.quality), "motion_correct": bool(self.motion_correct),
            "channels": None if self.channels is None else self.channels.as_dict()["channels"],
        }


def _view_dict(v: View) -> dict:
    return {"rotate": list(v.rotate), "size": list(v.size), "zoom": v.zoom,
            "pan": list(v.pan), "step": v.step}


def _jsonable_kw(kw: dict) -> dict:
    out = {}
    for k, v in kw.items():
        if v is None or isinstance(v, (int, float, str, bool)):
            out[k] = v
        elif k == "tf" and hasattr(v, "to_json"):
            out[k] = v.to_json()              # the whole transfer function (--tf FILE.json)
        elif k == "shading" and hasattr(v, "as_dict"):
            out[k] = v.as_dict()
        else:
            out[k] = repr(v)
    return out


# --------------------------------------------------------------------------
# devices
# --------------------------------------------------------------------------
@dataclasses.dataclass
class Rig:
    """An imager and a relay (and the emulator backend, if emulated)."""

    imager: Any
    relay: Any
    backend: Any = None
    source: str = "usb"

    def close(self) -> None:
        for d in (self.imager, self.relay):
            try:
                d.close()
            except Exception:  # noqa: BLE001 - a gone device cannot be released
                pass

    def __enter__(self) -> "Rig":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def open_emulated(stack, *, interval_s: float = 1.4, step_um: float = 3.0,
                  settle_ms: int = 0, faults=None, fifo_depth: int = 4,
                  imager_opts: dict | None = None, relay_opts: dict | None = None) -> Rig:
    """The emulated imager and relay (:class:`lscem.devices.EmulatedBackend`) replaying
    `stack` (``(z, y, x)`` uint8 or uint16) at `interval_s` per slice.

    Driver options default to ones that suit the emulator's timing (bulk timeout a
    little over two periods, a short relay acknowledgement margin).
    """
    from .devices import EmulatedBackend, find_imager, find_relay

    backend = EmulatedBackend(np.asarray(stack), cadence_s=float(interval_s), step_um=step_um,
                              relay_interval_ms=int(settle_ms), fifo_depth=int(fifo_depth),
                              faults=faults)
    period_ms = 1000.0 * float(interval_s) + int(settle_ms)
    io = {"timeout_ms": int(max(250.0, 2.0 * period_ms + 100.0)),
          "max_wait_s": max(10.0, 5.0 * period_ms / 1000.0)} | (imager_opts or {})
    ro = {"ack_margin_s": 0.1, "poll_s": 0.002} | (relay_opts or {})
    imager = find_imager(backend=backend, **io)
    try:
        relay = find_relay(backend=backend, **ro)
    except BaseException:
        imager.close()
        raise
    return Rig(imager, relay, backend, "emulator")


def open_usb(imager_opts: dict | None = None, relay_opts: dict | None = None) -> Rig:
    """The real imager and relay, found by VID/PID through libusb."""
    from .devices import find_imager, find_relay

    imager = find_imager(**(imager_opts or {}))
    try:
        relay = find_relay(**(relay_opts or {}))
    except BaseException:
        imager.close()
        raise
    return Rig(imager, relay, None, "usb")


def _usb_strings(dev) -> dict:
    out = {}
    for name in ("manufacturer", "product", "serial_number"):
        try:
            out[name] = getattr(dev, name)
        except Exception:  # noqa: BLE001 - strings are informative only
            out[name] = None
    for name in ("idVendor", "idProduct", "bus", "address"):
        out[name] = getattr(dev, name, None)
    return out


def _info_dict(info) -> dict:
    d = dataclasses.asdict(info) if dataclasses.is_dataclass(info) else dict(vars(info))
    return {k: (v.decode("ascii", "replace") if isinstance(v, bytes) else v) for k, v in d.items()}


class _TimedDevice:
    """Wraps the imager's ``usb.core.Device`` to note when the first bytes of a frame
    arrive (so a capture splits into waiting for the frame and transferring it)."""

    def __init__(self, dev):
        self._dev = dev
        self.first_data: float | None = None

    def __getattr__(self, name):
        return getattr(self._dev, name)

    def read(self, *args, **kw):
        n = self._dev.read(*args, **kw)
        if self.first_data is None:
            got = n if isinstance(n, int) else len(n)
            if got:
                self.first_data = time.perf_counter()
        return n


# --------------------------------------------------------------------------
# records
# --------------------------------------------------------------------------
@dataclasses.dataclass
class SliceRecord:
    """Everything about one acquired slice (times in s since the session's start, on
    the host's monotonic clock, unless named otherwise)."""

    index: int
    sequence: int
    depth_um: float
    depth_nm: int
    flags: int
    device_time_s: float          #: capture start, device clock (s since configure)
    timestamp: float              #: capture start as POSIX time (recorded with the slice)
    t_request: float              #: capture() called
    t_frame: float                #: first bytes of the frame arrived
    t_received: float             #: validated frame returned by the driver
    t_recorded: float | None      #: durable in the recording (None: writing failed)
    t_appended: float | None      #: in the volume
    t_stepped: float | None = None  #: relay acknowledged the step after this slice
    t_rendered: float | None = None  #: composited into the live image
    render_ms: float | None = None   #: kernel time of the update that absorbed it
    render_wall_ms: float | None = None  #: wall time of that update
    render_batch: list | None = None     #: slices absorbed by that update
    faults: list = dataclasses.field(default_factory=list)
    gain: float | None = None     #: depth-attenuation gain applied in the volume
    #: motion correction: this slice's shift against the previous one and the cumulative
    #: shift against slice 0 (px, (dy, dx), lscem.quality's convention), None without it
    step_shift_px: list | None = None
    shift_px: list | None = None
    shift_ms: float | None = None  #: time to estimate the shift (capture thread)
    #: the quality monitor's warnings for this slice (filled in when its row arrives)
    warnings: list = dataclasses.field(default_factory=list)

    @property
    def capture_ms(self) -> float:
        """Waiting for the frame: exposure (and relay settle, device FIFO)."""
        return 1e3 * (self.t_frame - self.t_request)

    @property
    def transfer_ms(self) -> float:
        """USB transfer, validation and any re-requests."""
        return 1e3 * (self.t_received - self.t_frame)

    @property
    def record_ms(self) -> float | None:
        """Writing the slice to the recording, flushed and fsync-ed."""
        return None if self.t_recorded is None else 1e3 * (self.t_recorded - self.t_received)

    @property
    def append_ms(self) -> float | None:
        if self.t_appended is None or self.t_recorded is None:
            return None
        return 1e3 * (self.t_appended - self.t_recorded)

    @property
    def step_ms(self) -> float | None:
        """Relay step after the slice (host pacing): from the slice being durable in the
        recording, then handed to the render thread, to the relay's acknowledgement.
        (Appending to the volume happens on the render thread, concurrently.)"""
        if self.t_stepped is None or self.t_recorded is None:
            return None
        return 1e3 * (self.t_stepped - self.t_recorded)

    @property
    def latency_ms(self) -> float | None:
        """From the frame's arrival to its display."""
        return None if self.t_rendered is None else 1e3 * (self.t_rendered - self.t_frame)

    def as_dict(self) -> dict:
        d = dataclasses.asdict(self)
        for k in ("capture_ms", "transfer_ms", "record_ms", "append_ms", "step_ms",
                  "latency_ms"):
            d[k] = getattr(self, k)
        return d


@dataclasses.dataclass
class RenderEvent:
    """One live-image update (passed to ``on_render``)."""

    slices: list          #: slice indices absorbed
    nz: int               #: slices in the image
    image: np.ndarray     #: the finished display image (do not modify)
    kernel_ms: float
    wall_ms: float
    t: float              #: seconds since the session's start
    #: depth along the ray (µm) of each pixel's extremum or hit (AccumUpdate.depth)
    depth: np.ndarray | None = None


def _fault_dict(ev, device: str, index: int, completed: bool) -> dict:
    return {"device": device, "kind": ev.kind, "sequence": ev.sequence, "action": ev.action,
            "detail": ev.detail, "time": ev.time, "slice": index,
            "slice_completed": completed}


# --------------------------------------------------------------------------
# the session
# --------------------------------------------------------------------------
class Session:
    """Acquire, record and render one stack online.

    Parameters
    ----------
    imager, relay : lscem.devices.Imager, lscem.devices.Relay
        The devices (not closed by the session; see :class:`Rig`).
    recording : path
        TIFF file for the :class:`~lscem.recording.Recording`.
    config : SessionConfig, optional
    renderer : lscem.Renderer, optional
        Default: ``Renderer()`` (PoCL CPU unless PYOPENCL_CTX says otherwise).
    backend : EmulatedBackend, optional
        Reported (injected faults) when given.
    overwrite : bool
        Replace an existing recording file.
    accumulator_factory : callable, optional
        ``factory(renderer, volume, view, mode, **mode_kw)``; default
        :class:`lscem.accumulate.Accumulator`.  One channel only (with
        ``config.channels`` it is refused: give ``channel_accumulator_factory``).
    channel_accumulator_factory : callable, optional
        With ``config.channels``: ``factory(renderer, volumes, view, mode, settings,
        **mode_kw)`` (``volumes`` one growing Volume per channel, ``mode_kw`` ``ert``
        and ``shading``); default :class:`lscem.multichannel.ChannelAccumulator`.  E.g.
        :meth:`lscem.cluster.online.OnlineRoot.channel_accumulator` (``lscem acquire
        --mpi --channels``).
    on_slice : callable, optional
        ``on_slice(SliceRecord)``, from the capture thread, after the slice is recorded
        and in the volume.
    on_render : callable, optional
        ``on_render(RenderEvent)``, from the render thread, after each live update.
    on_overview : callable, optional
        ``on_overview(frame, nz)``, from the render thread (``frame``: a
        :class:`lscem.Frame`).
    on_quality : callable, optional
        ``on_quality(row)``, from the quality monitor's thread, with each slice's row
        (:class:`lscem.quality.QualityMonitor`).

    Attributes
    ----------
    volume : Volume
        The growing volume (after :meth:`start`).
    records : list of SliceRecord
        One per slice acquired, in order.
    """

    def __init__(self, imager, relay, recording, config: SessionConfig | None = None, *,
                 renderer=None, backend=None, overwrite: bool = False,
                 accumulator_factory: Callable | None = None,
                 channel_accumulator_factory: Callable | None = None,
                 on_slice: Callable | None = None, on_render: Callable | None = None,
                 on_overview: Callable | None = None, on_quality: Callable | None = None):
        self.config = config or SessionConfig()
        self.config.check()
        self.imager, self.relay, self.backend = imager, relay, backend
        self.recording_path = Path(recording)
        self.overwrite = overwrite
        self._renderer = renderer
        self._factory = accumulator_factory
        self._channel_factory = channel_accumulator_factory
        self.on_slice, self.on_render, self.on_overview = on_slice, on_render, on_overview
        self.on_quality = on_quality
        self.quality_monitor = None
        self._motion = None                # lscem.quality.MotionCorrector with motion_correct
        #: set while the render thread waits for work (a viewer may render then)
        self.render_idle = threading.Event()
        self.volume: Volume | None = None
        #: one growing volume per channel (``[volume]`` for one channel); ``volume`` is
        #: the first (quality, motion, the side view)
        self.volumes: list[Volume] = []
        self.recording = None
        self.accumulator = None
        self.records: list[SliceRecord] = []
        self.faults: list[dict] = []
        self.error: dict | None = None
        self.render_error: dict | None = None
        self.render_updates: list[dict] = []
        self.overviews = 0
        self.overview_frame = None
        self.overview_nz = 0
        self.mode_kw: dict = dict(self.config.mode_kw)
        self.devices: dict = {}
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._stop = threading.Event()
        self._capture_done = False
        self._render_done = False
        self._started = False
        self._closed = False
        self._threads: list[threading.Thread] = []
        self._t0 = 0.0
        self._t0_wall = 0.0
        self._t_end: float | None = None
        self._absorbed = 0
        self._inbox: list = []            # (SliceRecord, data) recorded, not yet in the volume
        self._render_failed = False
        self._view_requests: list = []    # (view, event, result holder) for the render thread
        self._stop_requested_at: float | None = None
        from .attenuation import Compensator

        #: per-slice depth-attenuation gains (lscem.attenuation), given on the render thread
        self.compensator = Compensator(self.config.attenuation,
                                       max_value=float((1 << int(self.config.bits)) - 1))

    # ------------------------------------------------------------------ public
    @property
    def renderer(self):
        if self._renderer is None:
            from .render import Renderer

            self._renderer = Renderer()
        return self._renderer

    @property
    def n_channels(self) -> int:
        """Channels per slice (1 without ``config.channels``)."""
        return 1 if self.config.channels is None else len(self.config.channels)

    @property
    def channel_settings(self):
        """The channels' settings in use (windows and nearest's thresholds resolved once
        the first update ran); None for a one-channel session without ``channels``."""
        if self.config.channels is None:
            return None
        acc = self.accumulator
        return acc.settings if acc is not None and hasattr(acc, "settings") \
            else self.config.channels

    @property
    def running(self) -> bool:
        """True until capture has ended and every slice is rendered."""
        return self._started and not (self._capture_done and self._render_done)

    @property
    def capturing(self) -> bool:
        return self._started and not self._capture_done

    def __enter__(self) -> "Session":
        if not self._started:
            self.start()
        return self

    def __exit__(self, *exc) -> None:
        if exc[0] is not None:
            self.stop()
        self.close()

    def start(self) -> "Session":
        """Configure the devices, open the recording and start the threads."""
        if self._started:
            raise RuntimeError("session already started")
        from .recording import Recording

        cfg = self.config
        im, rl = self.imager, self.relay
        if cfg.size is None:
            width, height = im.info.max_width, im.info.max_height
        else:
            width, height = (int(s) for s in cfg.size)
        nch = self.n_channels
        if nch > 1:
            have = int(getattr(im, "max_channels", 1))
            if nch > have:
                raise ValueError(f"the imager sends {have} channel(s) per slice; {nch} channels "
                                 f"were asked for ({','.join(map(str, cfg.channels.indices))})")
            im.configure(width, height, cfg.bits, channels=nch)
        else:
            im.configure(width, height, cfg.bits)
        self._t_configured = time.time()
        before = rl.status()
        if cfg.settle_ms is not None:
            rl.set_interval(int(cfg.settle_ms))
        if cfg.zero_depth:
            rl.zero()
        rl.set_step_size(cfg.step_um)
        rl.set_auto_step(False)
        dtype = np.uint8 if cfg.bits == 8 else np.uint16
        spacing = (float(cfg.step_um), float(cfg.pixel_um[0]), float(cfg.pixel_um[1]))
        self.spacing = spacing
        self.volumes = [Volume.growing((height, width), max(2, int(cfg.slices)), dtype, spacing)
                        for _ in range(nch)]
        self.volume = self.volumes[0]
        r = self.renderer
        self.devices = {
            "imager": {"info": _info_dict(im.info), "usb": _usb_strings(im.device),
                       "config": {"width": width, "height": height, "bits": cfg.bits,
                                  **({"channels": nch} if nch > 1 else {})}},
            "relay": {"info": _info_dict(rl.info), "usb": _usb_strings(rl.device),
                      "status_before": _info_dict(before)},
            "render": _render_info(r),
            "emulated": self.backend is not None,
        }
        self._warm_up(dtype)
        if cfg.quality or cfg.motion_correct:
            from . import quality as _q

            if cfg.motion_correct:
                self._motion = _q.MotionCorrector()
            if cfg.quality:
                self.quality_monitor = _q.QualityMonitor(
                    bits=int(cfg.bits), pixel_um=tuple(float(p) for p in cfg.pixel_um),
                    thresholds=cfg.quality_thresholds, on_row=self._quality_row)
        meta = {"lscem_session": REPORT_FORMAT, "config": cfg.as_dict(),
                "devices": self.devices, **cfg.metadata}
        self.recording = Recording(self.recording_path, shape_yx=(height, width), dtype=dtype,
                                   spacing=spacing, metadata=_json_safe(meta),
                                   overwrite=self.overwrite, channels=nch)
        self._t0 = time.perf_counter()
        self._t0_wall = time.time()
        self._started = True
        self._threads = [threading.Thread(target=self._capture_loop, name="lscem-capture",
                                          daemon=True),
                         threading.Thread(target=self._render_loop, name="lscem-render",
                                          daemon=True)]
        for t in self._threads:
            t.start()
        return self

    def stop(self) -> None:
        """End the capture after the slice in progress (which is kept); rendering then
        absorbs every slice captured.  Safe from any thread, idempotent."""
        if self._stop_requested_at is None and self._started:
            self._stop_requested_at = self._now()
        self._stop.set()
        with self._cond:
            self._cond.notify_all()

    def wait(self, timeout: float | None = None) -> bool:
        """Wait until capture has ended and every slice is rendered; True if so."""
        deadline = None if timeout is None else time.monotonic() + timeout
        for t in self._threads:
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            t.join(left)
            if t.is_alive():
                return False
        return True

    def close(self) -> None:
        """Stop (if running), wait for the threads and close the recording."""
        if self._closed:
            return
        if self._started and not self._capture_done:
            self.stop()
        self.wait()
        self._closed = True
        self.render_idle.set()
        if self.quality_monitor is not None:
            self.quality_monitor.close()
        if self.recording is not None:
            self.recording.close()
        if self.accumulator is not None and hasattr(self.accumulator, "close"):
            try:
                self.accumulator.close()
            except Exception:  # noqa: BLE001
                pass

    def run(self) -> dict:
        """start(), wait(), close(); return the report."""
        if not self._started:
            self.start()
        try:
            self.wait()
        finally:
            self.close()
        return self.report()

    def display(self):
        """The latest live image and its slice count (never blocks compositing)."""
        if self.accumulator is None:
            return None, 0
        return self.accumulator.display()

    def set_view(self, view: View, timeout: float | None = 60.0):
        """Change the live view: re-renders once from the volume so far and returns the
        accumulator's update (None before the first slice); accumulation continues in
        the new view.  During a session the render thread makes the change between two
        updates (this call waits for it); afterwards it is made at once."""
        if not isinstance(view, View):
            raise TypeError(f"set_view takes a lscem.View, got {type(view).__name__}")
        render_thread = self._threads[1] if len(self._threads) > 1 else None
        if render_thread is not None and render_thread.is_alive() \
                and threading.current_thread() is not render_thread:
            done, box = threading.Event(), {}
            with self._cond:
                self._view_requests.append((view, done, box))
                self._cond.notify_all()
            deadline = None if timeout is None else time.monotonic() + timeout
            while not done.wait(0.02):
                if not render_thread.is_alive():
                    with self._cond:
                        queued = any(r[1] is done for r in self._view_requests)
                        self._view_requests = [r for r in self._view_requests
                                               if r[1] is not done]
                    if queued:                  # the thread ended before serving it
                        return self._set_view_now(view)
                    done.wait(1.0)
                    break
                if deadline is not None and time.monotonic() > deadline:
                    raise TimeoutError("the render thread did not change the view in time")
            if "error" in box:
                raise box["error"]
            return box.get("result")
        return self._set_view_now(view)

    def _set_view_now(self, view: View):
        self.config.view = view
        if self.accumulator is None:
            return None
        return self.accumulator.set_view(view)

    def _apply_view_requests(self) -> None:
        with self._cond:
            reqs, self._view_requests = self._view_requests, []
        for view, done, box in reqs:
            try:
                t0 = time.perf_counter()
                up = box["result"] = self._set_view_now(view)
                if up is not None:
                    self._note_update(up, 1e3 * (time.perf_counter() - t0), "view")
            except Exception as exc:  # noqa: BLE001 - handed to the caller
                box["error"] = exc
            finally:
                done.set()

    def render(self, view: View | None = None, mode: str | None = None):
        """A full render of the volume so far (default: the overview view and mode)."""
        v = view or self.config.overview_view or self.config.view
        m = mode or self.config.overview_mode or self.config.mode
        return self._full_render(v, m)

    def _full_render(self, view: View, mode: str):
        """A Frame of the volume so far; with channels a
        :class:`lscem.multichannel.ChannelFrame` (every channel rendered, blended)."""
        if self.config.channels is None:
            return self.renderer.render(self.volume, view, mode, **self._kw_for(mode))
        from .multichannel import render_channels

        kw = self._kw_for(mode)
        kw.pop("threshold", None)
        kw.pop("tf", None)
        return render_channels(self.renderer, self.volumes, view, mode,
                               self.channel_settings, **kw)

    def render_kw(self, mode: str | None = None) -> dict:
        """The mode parameters this session renders `mode` with (resolved defaults
        included, once the first slice is rendered)."""
        return self._kw_for(mode or self.config.mode)

    # ------------------------------------------------------------------ internals
    def _now(self) -> float:
        return time.perf_counter() - self._t0

    def _kw_for(self, mode: str) -> dict:
        return mode_kw_for(self.mode_kw, mode)

    def _warm_up(self, dtype) -> None:
        """Build the kernels before the first slice (the first build takes seconds)."""
        r = self.renderer
        tiny = Volume(np.zeros((2, 2, 2), dtype), (1.0, 1.0, 1.0))
        modes = {self.config.mode, self.config.overview_mode or self.config.mode}
        for m in modes:
            try:
                r.render(tiny, View(size=(2, 2)), m)
            except Exception:  # noqa: BLE001 - real problems show on the real render
                pass

    # capture ---------------------------------------------------------------
    def _new_faults(self, index: int, completed: bool) -> list[dict]:
        out = []
        for device, drv in (("imager", self.imager), ("relay", self.relay)):
            seen = self._seen.get(device, 0)
            events = drv.fault_events
            for ev in events[seen:]:
                out.append(_fault_dict(ev, device, index, completed))
            self._seen[device] = len(events)
        return out

    def _capture_loop(self) -> None:
        cfg = self.config
        n = int(cfg.slices)
        im, rl = self.imager, self.relay
        self._seen = {"imager": len(im.fault_events), "relay": len(rl.fault_events)}
        clock = _TimedDevice(im.device)
        im.device = clock
        stream = cfg.pacing == "stream"
        k = 0
        last_start = None
        draining = None           # frames still to read after stop() (stream mode)
        phase = (0, False)        # (slice index, completed) faults are attributed to
        previous = None           # the slice before (motion correction)
        try:
            if stream:
                rl.set_auto_step(True)
                im.start(n)
            while k < n:
                if self._stop.is_set() and draining is None:
                    if not stream:
                        break
                    im.stop()
                    draining = max(0, im.status().captured - im.next_sequence)
                if draining is not None:
                    if draining == 0:
                        break
                    draining -= 1
                if not stream and last_start is not None and cfg.interval_s > 0:
                    wait = last_start + cfg.interval_s - time.perf_counter()
                    if wait > 0 and self._stop.wait(wait):
                        break
                t_req = time.perf_counter()
                last_start = t_req
                clock.first_data = None
                frame = im.capture()
                t_recv = time.perf_counter()
                t_frame = clock.first_data or t_recv
                stamp = self._t_configured + frame.timestamp
                rec = SliceRecord(
                    index=k, sequence=frame.sequence, depth_um=frame.depth_um,
                    depth_nm=frame.depth_nm, flags=int(frame.flags),
                    device_time_s=frame.timestamp, timestamp=stamp,
                    t_request=t_req - self._t0, t_frame=t_frame - self._t0,
                    t_received=t_recv - self._t0, t_recorded=None, t_appended=None)
                rec.faults = self._new_faults(k, True)
                with self._cond:
                    self.records.append(rec)
                    self.faults.extend(rec.faults)
                first = self._first_channel(frame.data)
                extra = self._motion_step(rec, first, previous)
                previous = first
                try:
                    # room for the slice and, after it, the report (lscem.session_outputs)
                    self._check_room(frame.data.nbytes)
                    # durable on disk first ...
                    self.recording.append(frame.data, depth_um=frame.depth_um, timestamp=stamp,
                                          extra=extra)
                    rec.t_recorded = self._now()
                finally:
                    # ... then to the render thread, which appends it to the volume (it
                    # gets the slice even if the disk failed)
                    with self._cond:
                        self._inbox.append((rec, frame.data))
                        self._cond.notify_all()
                k += 1
                if self.quality_monitor is not None:
                    self.quality_monitor.submit(rec.index, rec.depth_um, first,
                                                known_shift=rec.step_shift_px)
                if self.on_slice is not None:
                    self._call(self.on_slice, rec)
                if not stream and not self._stop.is_set():
                    phase = (k - 1, True)          # relay faults belong to the step after it
                    rl.step(1)
                    rec.t_stepped = self._now()
                    with self._cond:
                        f = self._new_faults(k - 1, True)
                        rec.faults.extend(f)
                        self.faults.extend(f)
                phase = (k, False)
        except Exception as exc:  # noqa: BLE001 - every error ends the capture, reported
            from .devices import DeviceError

            with self._cond:
                new = self._new_faults(*phase)
                self.faults.extend(new)
                if phase[1] and phase[0] < len(self.records):
                    self.records[phase[0]].faults.extend(new)
                self.error = {
                    "type": type(exc).__name__,
                    "message": str(exc).splitlines()[0] if str(exc) else type(exc).__name__,
                    "detail": str(exc),
                    "device_error": isinstance(exc, DeviceError),
                    "slice": k, "slices_kept": len(self.records), "t": self._now(),
                }
        finally:
            if stream:
                for fn in (lambda: rl.set_auto_step(False), im.stop):
                    try:
                        fn()
                    except Exception:  # noqa: BLE001 - the device may be gone
                        pass
            im.device = clock._dev
            with self._cond:
                self._capture_done = True
                self._t_capture_end = self._now()
                self._cond.notify_all()

    def _first_channel(self, data):
        """The plane quality and motion are measured on: the first channel's."""
        data = np.asarray(data)
        return data[0] if data.ndim == 3 else data

    def _motion_step(self, rec, data, previous) -> dict | None:
        """Motion correction: the slice's shift against the previous one and against
        slice 0 (kept in ``rec``); the recording's extra slice fields."""
        if self._motion is None:
            return None
        from .quality import estimate_shift

        t = time.perf_counter()
        # saturated pixels (a reflection, a clipped patch) are masked: they would pull
        # the correlation to themselves
        step = (0.0, 0.0) if previous is None else estimate_shift(
            previous, data, saturation=(1 << int(self.config.bits)) - 1)
        cum = self._motion.add(step)
        rec.shift_ms = 1e3 * (time.perf_counter() - t)
        rec.step_shift_px = [round(float(step[0]), 4), round(float(step[1]), 4)]
        rec.shift_px = [round(float(cum[0]), 4), round(float(cum[1]), 4)]
        return {"shift_px": [round(v, 3) for v in rec.shift_px]}

    def _quality_row(self, row: dict) -> None:
        k = int(row.get("index", -1))
        with self._cond:
            if 0 <= k < len(self.records):
                self.records[k].warnings = list(row.get("warnings") or [])
        if self.on_quality is not None:
            self._call(self.on_quality, row)

    # render ----------------------------------------------------------------
    def _call(self, fn, *args) -> None:
        try:
            fn(*args)
        except Exception as exc:  # noqa: BLE001 - a callback never stops the session
            with self._cond:
                self.callback_errors = getattr(self, "callback_errors", [])
                self.callback_errors.append(f"{type(exc).__name__}: {exc}")

    def _make_accumulator(self):
        cfg = self.config
        r = self.renderer
        kw = dict(self.mode_kw)
        # resolve data-dependent defaults once, from the slices present now, and keep
        # them (the overview, later renders and the report use the same)
        if cfg.mode == "nearest" and kw.get("threshold") is None and cfg.channels is None:
            kw["threshold"] = float(r.default_threshold(self.volume))
        if cfg.mode == "alpha" and kw.get("tf") is None and cfg.channels is None:
            kw["tf"] = r.default_tf(self.volume)
        if cfg.channels is not None:
            from .multichannel import ChannelAccumulator

            kw.pop("threshold", None)
            kw.pop("tf", None)
            self.mode_kw = kw
            if self._factory is not None:
                raise ValueError("accumulator_factory does not take several channels; give "
                                 "channel_accumulator_factory")
            mkw = self._kw_for(cfg.mode)
            factory = self._channel_factory or ChannelAccumulator
            return factory(r, self.volumes, cfg.view, cfg.mode, cfg.channels,
                           **{k: v for k, v in mkw.items() if k != "threshold"})
        self.mode_kw = kw
        factory = self._factory
        if factory is None:
            from .accumulate import Accumulator as factory
        return factory(r, self.volume, cfg.view, cfg.mode, **self._kw_for(cfg.mode))

    def _render_loop(self) -> None:
        cfg = self.config
        period = cfg.overview_period_s
        last_ov = -math.inf
        ov_nz = 0
        try:
            while True:
                with self._cond:
                    while True:
                        inbox, self._inbox = self._inbox, []
                        nz = self.volume.nz + len(inbox)
                        pending = nz > self._absorbed and not self._render_failed
                        done = self._capture_done
                        since = time.perf_counter() - last_ov
                        ov_wanted = (cfg.overview_view is not None and not self._render_failed
                                     and nz >= 2 and nz > ov_nz)
                        ov_due = ov_wanted and since >= period and (
                            not pending or since >= 4 * period)
                        if inbox or pending or ov_due or done or self._view_requests:
                            break
                        wait = period - since if ov_wanted else None
                        self.render_idle.set()
                        self._cond.wait(None if wait is None else max(0.001, wait))
                        self.render_idle.clear()
                try:
                    # only this thread appends to the volume: nothing changes under a render
                    self._ingest(inbox)
                    self._apply_view_requests()
                    if ov_due:
                        self._overview()
                        ov_nz, last_ov = self.overview_nz, time.perf_counter()
                        continue
                    if pending:
                        self._update()
                        continue
                    if not done:
                        continue
                    with self._cond:
                        if self._inbox:
                            continue
                    # capture ended and everything is composited: final overview
                    if ov_wanted and self.volume.nz > ov_nz:
                        self._overview()
                    break
                except Exception as exc:  # noqa: BLE001 - keep ingesting; report it
                    import traceback

                    with self._cond:
                        self._render_failed = True
                        if self.render_error is not None:   # keep the first: the cause
                            continue
                        self.render_error = {"type": type(exc).__name__,
                                             "message": str(exc).splitlines()[0] if str(exc)
                                             else type(exc).__name__,
                                             "detail": traceback.format_exc(), "t": self._now()}
        finally:
            with self._cond:
                self._render_done = True
                self._t_end = self._now()
                self._cond.notify_all()

    def _ingest(self, inbox) -> None:
        for rec, data in inbox:
            planes = np.asarray(data)
            planes = list(planes) if planes.ndim == 3 else [planes]
            if rec.shift_px is not None and any(rec.shift_px):
                from .quality import apply_shift

                # register onto slice 0: undo the displacement accumulated so far (every
                # channel by the first channel's shift)
                planes = [apply_shift(p, (-rec.shift_px[0], -rec.shift_px[1])) for p in planes]
            # depth-attenuation gain (of the first channel, for all), fixed once given; the
            # recording holds the raw slice
            rec.gain = self.compensator.gain_for(rec.index, rec.depth_um, planes[0])
            # the other channels first: the render thread sees volume (the first) grow last
            for vol, p in list(zip(self.volumes, planes))[::-1]:
                vol.append(self.compensator.apply(p, rec.gain))
            rec.t_appended = self._now()

    def _update(self) -> None:
        if self.accumulator is None:
            self.accumulator = self._make_accumulator()
        t0 = time.perf_counter()
        up = self.accumulator.update()
        wall = 1e3 * (time.perf_counter() - t0)
        if not up.slices:                      # nothing new after all
            time.sleep(0.001)
            return
        self._note_update(up, wall, "update")

    def _note_update(self, up, wall: float, kind: str) -> None:
        """Book an accumulator update (or view change) and tell ``on_render``."""
        slices = [int(s) for s in up.slices]
        if not slices:
            return
        t = self._now()
        nz = int(getattr(up, "nz", max(slices) + 1))
        with self._cond:
            new = [s for s in slices if s >= self._absorbed]
            self._absorbed = max(self._absorbed, max(slices) + 1)
            if kind == "update":
                new = slices
            for s in new:
                if s < len(self.records):
                    r = self.records[s]
                    r.t_rendered, r.render_ms, r.render_wall_ms = t, float(up.kernel_ms), wall
                    r.render_batch = new
            self.render_updates.append({"slices": new, "nz": nz, "kind": kind,
                                        "kernel_ms": float(up.kernel_ms), "wall_ms": wall,
                                        "t": t,
                                        "full_render": bool(getattr(up, "full_render", False))})
        if self.on_render is not None:
            self._call(self.on_render, RenderEvent(new, nz, up.image, float(up.kernel_ms),
                                                   wall, t, getattr(up, "depth", None)))

    def _overview(self) -> None:
        cfg = self.config
        mode = cfg.overview_mode or cfg.mode
        if self.accumulator is None and self.volume.nz:
            self.accumulator = self._make_accumulator()     # resolves mode_kw
        nz = self.volume.nz
        frame = self._full_render(cfg.overview_view, mode)
        with self._cond:
            self.overview_frame, self.overview_nz = frame, nz
            self.overviews += 1
            self._overview_ms = getattr(self, "_overview_ms", []) + [float(frame.kernel_ms)]
        if self.on_overview is not None:
            self._call(self.on_overview, frame, nz)

    # ------------------------------------------------------------------ report
    def _check_room(self, nbytes: int) -> None:
        """Refuse a slice that would leave less free space than the report needs: the
        recording keeps every slice before it and the report can still say why."""
        from .recording import RecordingError
        from .session_outputs import RECORD_PAGE_OVERHEAD, REPORT_RESERVE

        try:
            free = shutil.disk_usage(self.recording_path.parent).free
        except OSError:
            return
        page = nbytes + RECORD_PAGE_OVERHEAD
        if free < page + REPORT_RESERVE:
            raise RecordingError(f"{self.recording_path}: the disk is full ({free} bytes free; "
                                 f"slice {self.recording.count} needs {page} and the report "
                                 f"{REPORT_RESERVE} more): the recording ends here")

    def report(self, outputs: dict | None = None, extra: dict | None = None) -> dict:
        """The session report (JSON-serialisable): configuration, devices, per-slice
        timings, renders and coalescing, faults, error, outputs and totals."""
        with self._cond:
            recs = [r.as_dict() for r in self.records]
            ups = list(self.render_updates)
            faults = list(self.faults)
            err, rerr = self.error, self.render_error
        cfg = self.config
        n = len(recs)
        views = [u for u in ups if u["kind"] == "view"]
        ups = [u for u in ups if u["kind"] == "update"]
        coalesced = [u for u in ups if len(u["slices"]) > 1]
        t_cap_end = getattr(self, "_t_capture_end", None)
        starts = [r["t_request"] for r in recs]
        cap_wall = (t_cap_end if t_cap_end is not None else self._now()) if self._started else 0
        by_kind: dict[str, int] = {}
        for f in faults:
            by_kind[f["kind"]] = by_kind.get(f["kind"], 0) + 1

        def stats(vals):
            vals = [v for v in vals if v is not None]
            if not vals:
                return None
            return {"median": statistics.median(vals), "mean": statistics.fmean(vals),
                    "min": min(vals), "max": max(vals)}

        injected = None
        if self.backend is not None:
            injected = [{"kind": f.kind, "number": f.number, "time": f.time}
                        for f in getattr(self.backend, "injected", [])]
        stopped = self._stop_requested_at is not None
        rep = {
            "lscem_session": REPORT_FORMAT,
            "version": _version(),
            "started": _iso(self._t0_wall) if self._started else None,
            "ended": _iso(self._t0_wall + self._t_end) if self._t_end is not None else None,
            "config": cfg.as_dict(),
            "mode_kw": _jsonable_kw(self.mode_kw),
            "spacing": list(getattr(self, "spacing", ())),
            "devices": _json_safe(self.devices),
            "recording": str(self.recording_path),
            "slices": recs,
            "renders": {
                "updates": len(ups),
                "coalesced_updates": len(coalesced),
                "coalesced_slices": sum(len(u["slices"]) - 1 for u in coalesced),
                "max_batch": max((len(u["slices"]) for u in ups), default=0),
                "full_renders": sum(1 for u in ups if u["full_render"]),
                "view_changes": len(views),
                "kernel_ms": stats([u["kernel_ms"] for u in ups]),
                "wall_ms": stats([u["wall_ms"] for u in ups]),
                "latency_ms": stats([r["latency_ms"] for r in recs]),
                "overviews": self.overviews,
                "overview_kernel_ms": stats(getattr(self, "_overview_ms", [])),
                "overview_slices": self.overview_nz,
                # what the live image held on the device at most (the accumulator's ring;
                # a first render or view change reads more)
                "live_device_bytes": getattr(self.accumulator, "peak_device_bytes", None),
                "log": ups + views,
            },
            "faults": faults,
            "injected": injected,
            "error": err,
            "render_error": rerr,
            "stopped": stopped,
            "stop_requested_at": self._stop_requested_at,
            "callback_errors": getattr(self, "callback_errors", []),
            "attenuation": self.compensator.as_dict(),
            "channels": None if cfg.channels is None else {
                **self.channel_settings.as_dict(), "count": self.n_channels,
                "quality_channel": self.channel_settings.indices[0],
                "blend": "additive (lscem.colour)"},
            "quality": self._quality_report(),
            "motion": {"corrected": self._motion is not None,
                       "shifts_px": [r["shift_px"] for r in recs],
                       "shift_ms": stats([r["shift_ms"] for r in recs])},
            "outputs": outputs or {},
            "totals": {
                "slices": n,
                "recorded": sum(1 for r in recs if r["t_recorded"] is not None),
                "requested": int(cfg.slices),
                "complete": n == int(cfg.slices) and err is None,
                "capture_wall_s": cap_wall,
                "wall_s": self._t_end,
                "slices_per_s": (n / cap_wall) if cap_wall and n else 0.0,
                "mean_period_s": (statistics.fmean(np.diff(starts)) if n >= 2 else None),
                "capture_ms": stats([r["capture_ms"] for r in recs]),
                "transfer_ms": stats([r["transfer_ms"] for r in recs]),
                "record_ms": stats([r["record_ms"] for r in recs]),
                "step_ms": stats([r["step_ms"] for r in recs]),
                "render_ms": stats([r["render_ms"] for r in recs]),
                "faults": len(faults),
                "faults_by_kind": by_kind,
                "rendered": sum(1 for r in recs if r["t_rendered"] is not None),
            },
        }
        if extra:
            rep.update(extra)
        return _json_safe(rep)

    def _quality_report(self) -> dict | None:
        m = self.quality_monitor
        if m is None:
            return None
        out = dict(m.summary())
        out["rows"] = list(m.rows)
        return out

    def write_report(self, path, outputs: dict | None = None, extra: dict | None = None) -> Path:
        """Write :meth:`report` as JSON (atomically: a temporary file renamed)."""
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp = p.with_name(p.name + ".tmp")
        tmp.write_text(json.dumps(self.report(outputs, extra), indent=1, allow_nan=False))
        tmp.replace(p)
        return p


# --------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------
def replay_accumulation(renderer, data, spacing, capacity: int, view: View, mode: str,
                        counts, *, mode_kw: dict | None = None,
                        accumulator_factory: Callable | None = None,
                        with_depth: bool = False) -> dict:
    """The live image after each of `counts` slices, by replaying ``data`` (z, y, x)
    into a fresh growing volume of `capacity` slices and accumulating (``with_depth``:
    ``(image, depth)`` pairs, the depth as AccumUpdate.depth).

    A session's renders coalesce when rendering falls behind, so some slice counts have
    no live image of their own; this gives them (the same images the live accumulation
    would have made: the accumulation equals the full render).
    """
    if accumulator_factory is None:
        from .accumulate import Accumulator as accumulator_factory
    data = np.asarray(data)
    vol = Volume.growing(data.shape[1:], max(2, int(capacity)), data.dtype, spacing)
    acc = accumulator_factory(renderer, vol, view, mode, **(mode_kw or {}))
    out: dict[int, np.ndarray] = {}
    try:
        for n in sorted(set(int(c) for c in counts)):
            if not 1 <= n <= len(data):
                raise ValueError(f"slice count {n} outside 1..{len(data)}")
            while vol.nz < n:
                vol.append(data[vol.nz])
            up = acc.update()
            img = np.array(up.image, copy=True)
            if with_depth:
                dep = getattr(up, "depth", None)
                out[n] = (img, None if dep is None else np.array(dep, copy=True))
            else:
                out[n] = img
    finally:
        if hasattr(acc, "close"):
            acc.close()
    return out


def mode_kw_for(kw: dict, mode: str) -> dict:
    """The mode parameters of ``kw`` (threshold, tf, ert, shading) that ``mode`` takes."""
    kw = dict(kw)
    if mode != "nearest":
        kw.pop("threshold", None)
    if mode != "alpha":
        kw.pop("tf", None)
        kw.pop("ert", None)
    if mode not in ("alpha", "nearest"):
        kw.pop("shading", None)
    return kw


def _render_info(r) -> dict:
    info = r.device_info
    d = info.as_dict() if hasattr(info, "as_dict") else {"device": str(info)}
    d.update(r.describe() if hasattr(r, "describe") else
             {"variant": r.variant, "layout": r.layout, "preset": r.preset})
    return _json_safe(d)


def _version() -> str:
    from ._version import __version__

    return __version__


def _iso(t: float) -> str:
    return _dt.datetime.fromtimestamp(t, _dt.timezone.utc).isoformat()


def _json_safe(x):
    """Plain JSON types (tuples to lists, numpy scalars to Python, NaN/inf to None)."""
    if isinstance(x, dict):
        return {str(k): _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, np.ndarray):
        return _json_safe(x.tolist())
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.floating, float)):
        v = float(x)
        return v if math.isfinite(v) else None
    if isinstance(x, bytes):
        return x.decode("ascii", "replace")
    if x is None or isinstance(x, (str, int, bool)):
        return x
    return repr(x)
