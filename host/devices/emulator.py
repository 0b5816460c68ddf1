"""Emulated imager and relay switchbox, as a pyusb backend.

:class:`EmulatedBackend` is a :class:`usb.backend.IBackend`, so the normal
pyusb API runs against it unchanged::

    backend = EmulatedBackend(stack, cadence_s=0.0, step_um=2.0)
    dev = usb.core.find(idVendor=VENDOR_ID, idProduct=IMAGER_PRODUCT_ID,
                        backend=backend)
    dev.set_configuration()

The bus holds two devices that follow :mod:`lscem.devices.protocol`:

* an imager that replays `stack` (a 3-D ``zyx`` array, uint8 or uint16; or a 4-D
  ``czyx`` one of 1-4 channels, served over protocol 2).  It serves the slice at
  the relay's current depth, index ``round(depth_nm / step_nm)`` (an all-zero
  slice outside the stack), and captures at most one slice per `cadence_s`
  seconds;
* a relay whose depth moves one interval after a STEP (or, in auto-step mode,
  after each completed capture), and on which the imager waits: no capture
  starts while the relay is moving.

Timing is simulated lazily: every backend call first brings the simulation
up to ``time.monotonic()``, so no thread runs in the background, and a bulk
read that has to wait sleeps only until the next simulated event.

Back-pressure
-------------
The imager has a bounded FIFO of `fifo_depth` frames (a frame leaves it when
its bulk transfer starts).  When it is full, the imager does not capture
(and, in auto-step mode, the relay does not step, since no capture
completed): nothing is dropped.  Each hold is counted in
:attr:`ImagerStatus.holds` and the first frame captured after a hold carries
:attr:`FrameFlag.AFTER_HOLD`.

Protocol versions
-----------------
A 3-D stack is served over protocol 1 (one channel, the bytes of the original
protocol), a 4-D ``(c, z, y, x)`` one over protocol 2 with ``max_channels = c``;
``protocol_version=2`` serves a 3-D stack as a one-channel protocol-2 device.
``misreport`` makes the imager lie on the wire, for the driver's tests: its keys
``protocol_version``, ``max_channels`` and ``info_size`` change the GET_INFO answer,
``header_version`` and ``header_channels`` every frame header, ``payload_planes``
the planes sent (the header's payload length says as many, its channel count the
configured one).

Fault injection
---------------
:class:`Faults` names, per kind, the frame sequence numbers (or, for the
relay, step indices) on which to misbehave, and/or per-transmission
probabilities drawn from a seeded RNG.  Every fault actually injected is
appended to :attr:`EmulatedBackend.injected`, so tests can check that the
fault they asked for happened.  An injected timeout returns at once instead
of waiting out the host's timeout (so tests stay fast).
"""

from __future__ import annotations

import array
import collections
import errno
import math
import random
import struct
import threading
import time
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Iterable

import numpy as np
import usb.backend
import usb.core

from . import protocol as P

__all__ = ["Faults", "InjectedFault", "EmulatedBackend", "EmulatedImager", "EmulatedRelay",
           "WIRE_FAULTS"]

#: Faults injected on a frame transmission, and allowed in :attr:`Faults.rates`.
WIRE_FAULTS = ("timeout", "stall", "short", "crc", "duplicate", "out_of_order",
               "huge_payload")

#: The length a "huge payload" header claims.
HUGE_PAYLOAD_LENGTH = 0xFFFF_FF00

LIBUSB_ERROR_PIPE = -9
LIBUSB_ERROR_TIMEOUT = -7
LIBUSB_ERROR_NO_DEVICE = -4


def _stall(what: str) -> usb.core.USBError:
    return usb.core.USBError(f"Pipe error ({what})", LIBUSB_ERROR_PIPE, errno.EPIPE)


def _gone() -> usb.core.USBError:
    return usb.core.USBError("No such device (it may have been disconnected)",
                             LIBUSB_ERROR_NO_DEVICE, errno.ENODEV)


def _timeout() -> usb.core.USBTimeoutError:
    return usb.core.USBTimeoutError("Operation timed out", LIBUSB_ERROR_TIMEOUT,
                                    errno.ETIMEDOUT)


@dataclass
class Faults:
    """What the emulated devices should get wrong.

    Set-valued fields hold frame sequence numbers (imager) or 0-based step
    indices (relay: the k-th distinct STEP command).  A listed fault affects
    the first `repeat` transmissions (attempts) of that frame or step, so the
    default ``repeat=1`` is recoverable by one retry and a large `repeat`
    makes it permanent.

    Attributes
    ----------
    timeout : set of int
        The frame's transfer is lost: the host's header read times out.
    stall : set of int
        The bulk endpoint halts (EPIPE) after the header; it stays halted
        until ``clear_halt`` or RESEND.
    short : set of int
        The payload transfer ends early (about half the bytes).
    crc : set of int
        One payload byte is flipped (the header CRC field is kept).
    duplicate : set of int
        The frame is sent twice in a row.
    out_of_order : set of int
        The frame is held back at capture and sent after the next frame.
    huge_payload : set of int
        The header (with a valid header CRC) claims a payload of
        :data:`HUGE_PAYLOAD_LENGTH` bytes; the real payload follows.
    disconnect : int or None
        The imager leaves the bus when this frame's transfer would start;
        every later call raises ``USBError`` errno 19 (ENODEV).
    relay_no_ack : set of int
        The relay accepts the STEP but never moves or acknowledges it.
    relay_disconnect : int or None
        The relay leaves the bus on this STEP.
    repeat : int
        Transmissions (attempts) affected per listed number.
    rates : dict of str to float
        Probability per transmission for kinds in :data:`WIRE_FAULTS`, drawn
        from ``random.Random(seed)``.
    seed : int
        Seed of that RNG.

    Notes
    -----
    A slow consumer is not injected: make the FIFO small
    (``EmulatedBackend(fifo_depth=...)``) and read slowly.
    """

    timeout: set[int] = field(default_factory=set)
    stall: set[int] = field(default_factory=set)
    short: set[int] = field(default_factory=set)
    crc: set[int] = field(default_factory=set)
    duplicate: set[int] = field(default_factory=set)
    out_of_order: set[int] = field(default_factory=set)
    huge_payload: set[int] = field(default_factory=set)
    disconnect: int | None = None
    relay_no_ack: set[int] = field(default_factory=set)
    relay_disconnect: int | None = None
    repeat: int = 1
    rates: dict[str, float] = field(default_factory=dict)
    seed: int = 0

    def __post_init__(self):
        for name in WIRE_FAULTS + ("relay_no_ack",):
            setattr(self, name, set(getattr(self, name)))
        unknown = set(self.rates) - set(WIRE_FAULTS)
        if unknown:
            raise ValueError(f"rates for unknown fault kinds {sorted(unknown)}; "
                             f"allowed: {WIRE_FAULTS}")
        for kind, p in self.rates.items():
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"rate of {kind!r} must be in [0, 1], got {p}")
        if self.repeat < 1:
            raise ValueError("repeat must be >= 1")
        self._rng = random.Random(self.seed)

    def fires(self, kind: str, number: int, attempt: int) -> bool:
        """Decide whether fault `kind` hits attempt `attempt` of `number`."""
        if number in getattr(self, kind) and attempt < self.repeat:
            return True
        p = self.rates.get(kind, 0.0)
        return p > 0.0 and self._rng.random() < p

    def rng(self) -> random.Random:
        """The seeded RNG (also used to pick corrupted byte positions)."""
        return self._rng


@dataclass(frozen=True)
class InjectedFault:
    """A fault the emulator actually injected."""

    kind: str
    number: int
    time: float


# --------------------------------------------------------------------------
# Descriptors
# --------------------------------------------------------------------------
def _device_descriptor(vid, pid, address):
    return SimpleNamespace(
        bLength=18, bDescriptorType=1, bcdUSB=0x0200, bDeviceClass=0,
        bDeviceSubClass=0, bDeviceProtocol=0, bMaxPacketSize0=64, idVendor=vid,
        idProduct=pid, bcdDevice=0x0100, iManufacturer=1, iProduct=2, iSerialNumber=3,
        bNumConfigurations=1, address=address, bus=1, port_number=address,
        port_numbers=(address,), speed=3)


def _config_descriptor(n_endpoints):
    return SimpleNamespace(
        bLength=9, bDescriptorType=2, wTotalLength=9 + 9 + 7 * n_endpoints,
        bNumInterfaces=1, bConfigurationValue=1, iConfiguration=0, bmAttributes=0x80,
        bMaxPower=50, extra_descriptors=[])


def _interface_descriptor(n_endpoints):
    return SimpleNamespace(
        bLength=9, bDescriptorType=4, bInterfaceNumber=0, bAlternateSetting=0,
        bNumEndpoints=n_endpoints, bInterfaceClass=0xFF, bInterfaceSubClass=0,
        bInterfaceProtocol=0, iInterface=0, extra_descriptors=[])


def _bulk_in_descriptor(address):
    return SimpleNamespace(
        bLength=7, bDescriptorType=5, bEndpointAddress=address, bmAttributes=0x02,
        wMaxPacketSize=P.BULK_MAX_PACKET, bInterval=0, bRefresh=0, bSynchAddress=0,
        extra_descriptors=[])


def _string_descriptor(text: str) -> bytes:
    body = text.encode("utf-16-le")
    return bytes([2 + len(body), 3]) + body


class _EmulatedDevice:
    """Descriptors, strings, standard requests and connection state."""

    product_id: int
    product_name: str
    endpoints: tuple = ()

    def __init__(self, address: int, serial: str):
        self.device_descriptor = _device_descriptor(P.VENDOR_ID, self.product_id, address)
        self.config_descriptor = _config_descriptor(len(self.endpoints))
        self.interface_descriptor = _interface_descriptor(len(self.endpoints))
        self.endpoint_descriptors = [_bulk_in_descriptor(ep) for ep in self.endpoints]
        self.strings = {1: "LSCEM project (emulated)", 2: self.product_name, 3: serial}
        self.connected = True
        self.configuration = 0
        self.halted: set[int] = set()

    def standard_request(self, bm_request_type, b_request, w_value, w_index, length):
        """Answer a standard request; return IN bytes (b'' for OUT)."""
        if bm_request_type == 0x80 and b_request == 0x06:      # GET_DESCRIPTOR
            dtype, index = w_value >> 8, w_value & 0xFF
            if dtype == 3:
                if index == 0:
                    return bytes([4, 3, 0x09, 0x04])           # LANGID en-US
                if index in self.strings:
                    return _string_descriptor(self.strings[index])
            raise _stall(f"no descriptor type {dtype} index {index}")
        if bm_request_type == 0x02 and b_request == 0x01 and w_value == 0:
            self.halted.discard(w_index)                      # CLEAR_FEATURE(HALT)
            return b""
        raise _stall(f"standard request {b_request:#04x} not supported")

    def vendor_request(self, now, direction_in, b_request, w_value, w_index, data):
        raise NotImplementedError


# --------------------------------------------------------------------------
# Relay
# --------------------------------------------------------------------------
class EmulatedRelay(_EmulatedDevice):
    """The relay switchbox: focal depth, steps, interval, acknowledgements.

    Parameters
    ----------
    step_um : float
        Initial step size in µm.
    interval_ms : int
        Initial interval between a STEP (or completed capture in auto-step
        mode) and the completed move.
    faults : Faults
        Shared fault configuration.
    log : callable
        ``log(kind, number)`` records an injected fault.
    """

    product_id = P.RELAY_PRODUCT_ID
    product_name = "LSCEM relay switchbox (emulated)"

    def __init__(self, *, step_um: float, interval_ms: int, faults: Faults, log,
                 protocol_version: int = 1):
        super().__init__(address=2, serial="EMU-RELAY-0001")
        self.protocol_version = int(protocol_version)
        self.step_nm = int(round(step_um * 1000))
        if self.step_nm <= 0:
            raise ValueError("step_um must be positive")
        self.interval_ms = int(interval_ms)
        self.depth_nm = 0
        self.step_count = 0
        self.last_ack = 0
        self.auto_step = False
        self._faults = faults
        self._log = log
        self._moves: collections.deque = collections.deque()  # (t_done, n, seq)
        self._step_index = -1
        self._last_cmd_seq = None
        self._attempts = 0

    # simulation ------------------------------------------------------------
    def advance(self, now: float) -> None:
        """Apply every move completed by `now`."""
        while self._moves and self._moves[0][0] <= now:
            _, n, seq = self._moves.popleft()
            self.depth_nm += n * self.step_nm
            self.step_count += n
            if seq is not None:
                self.last_ack = seq

    def ready_time(self) -> float:
        """Time at which the last scheduled move completes (-inf if none)."""
        return self._moves[-1][0] if self._moves else -math.inf

    def on_capture_done(self, t: float) -> None:
        """Sync line from the imager: a capture completed at time `t`."""
        if self.auto_step:
            self._moves.append((t + self.interval_ms / 1000.0, 1, None))

    # protocol --------------------------------------------------------------
    def vendor_request(self, now, direction_in, b_request, w_value, w_index, data):
        R = P.RelayRequest
        self.advance(now)
        if direction_in:
            if b_request == R.GET_INFO:
                return P.DeviceInfo(P.INFO_MAGIC, self.protocol_version, P.DeviceKind.RELAY,
                                    0x0100, 0, 0, 0, 0).pack()
            if b_request == R.GET_STATUS:
                flags = (P.RelayFlag.BUSY if self._moves else 0) | (
                    P.RelayFlag.AUTO_STEP if self.auto_step else 0)
                return P.RelayStatus(self.depth_nm, self.step_count, self.last_ack,
                                     int(flags), self.step_nm, self.interval_ms).pack()
            raise _stall(f"relay IN request {b_request:#04x}")
        if b_request == R.STEP:
            self._step(now, w_value - 0x10000 if w_value & 0x8000 else w_value, w_index)
        elif b_request == R.SET_INTERVAL:
            self.interval_ms = w_value
        elif b_request == R.SET_STEP_SIZE:
            if len(data) != 4:
                raise _stall("SET_STEP_SIZE needs 4 bytes")
            (step_nm,) = np.frombuffer(bytes(data), "<i4")
            if step_nm <= 0 or self._moves:
                raise _stall("bad step size or relay busy")
            self.step_nm = int(step_nm)
        elif b_request == R.SET_AUTO_STEP:
            self.auto_step = bool(w_value)
        elif b_request == R.ZERO:
            if self._moves:
                raise _stall("relay busy")
            self.depth_nm = self.step_count = 0
        else:
            raise _stall(f"relay OUT request {b_request:#04x}")
        return b""

    def _step(self, now, n, seq):
        if seq == 0:
            raise _stall("step sequence 0 is reserved")
        if seq != self._last_cmd_seq:
            self._step_index += 1
            self._last_cmd_seq = seq
            self._attempts = 0
        else:
            self._attempts += 1
        if self._moves:
            if any(m[2] == seq for m in self._moves):
                return                                  # already in progress
            raise _stall("relay busy")
        if seq == self.last_ack:
            return                                      # retry of a done step
        index, attempt = self._step_index, self._attempts
        if self._faults.relay_disconnect == index:
            self._log("disconnect", index)
            self.connected = False
            raise _gone()
        if self._faults.fires("relay_no_ack", index, attempt):
            self._log("relay_no_ack", index)
            return
        self._moves.append((now + self.interval_ms / 1000.0, n, seq))


# --------------------------------------------------------------------------
# Imager
# --------------------------------------------------------------------------
@dataclass
class _Frame:
    seq: int
    depth_nm: int
    timestamp_us: int
    flags: int
    payload: bytes


@dataclass
class _Transfer:
    frame: _Frame
    segments: list            # [header bytes, payload buffer]
    stall_after_header: bool
    index: int = 0
    offset: int = 0
    zlp_due: bool = False


class EmulatedImager(_EmulatedDevice):
    """The imaging device: replays `stack` following the relay's depth.

    Parameters
    ----------
    stack : numpy.ndarray
        ``(z, y, x)`` uint8 or uint16 samples, or ``(c, z, y, x)`` for c = 1..4
        channels (protocol 2).
    relay : EmulatedRelay
        Gives the depth of each capture.
    cadence_s : float
        Minimum time from the start of one capture to its completion.
    fifo_depth : int
        Frames buffered before capture is held.
    resend_depth : int
        Frames kept for RESEND once sent (frames not yet sent are always kept).
    faults : Faults
        Shared fault configuration.
    log : callable
        ``log(kind, number)`` records an injected fault.
    protocol_version : int, optional
        1 or 2; default 1 for a 3-D stack, 2 for a 4-D one.
    misreport : dict, optional
        What to get wrong on the wire (module docstring).

    Attributes
    ----------
    stacks : numpy.ndarray
        ``(c, z, y, x)``: every channel.
    stack : numpy.ndarray
        ``(z, y, x)``: channel 0.
    channels : int
        Channels the imager offers (GET_INFO's ``max_channels``).
    """

    product_id = P.IMAGER_PRODUCT_ID
    product_name = "LSCEM imager (emulated)"
    endpoints = (P.BULK_IN_EP,)

    def __init__(self, stack, relay: EmulatedRelay, *, cadence_s: float, fifo_depth: int,
                 resend_depth: int, faults: Faults, log, protocol_version: int | None = None,
                 misreport: dict | None = None):
        super().__init__(address=1, serial="EMU-IMAGER-0001")
        stack = np.asarray(stack)
        if stack.ndim not in (3, 4) or stack.dtype not in (np.uint8, np.uint16) or 0 in stack.shape:
            raise ValueError("stack must be a non-empty 3-D (z, y, x) or 4-D (c, z, y, x) uint8 "
                             f"or uint16 array, got shape {stack.shape} dtype {stack.dtype}")
        stacks = stack if stack.ndim == 4 else stack[None]
        if stacks.shape[0] > P.MAX_CHANNELS:
            raise ValueError(f"the imager sends at most {P.MAX_CHANNELS} channels, the stack has "
                             f"{stacks.shape[0]}")
        if protocol_version is None:
            protocol_version = 1 if stack.ndim == 3 else 2
        if protocol_version not in P.PROTOCOL_VERSIONS:
            raise ValueError(f"protocol_version must be one of {P.PROTOCOL_VERSIONS}, got "
                             f"{protocol_version!r}")
        if protocol_version == 1 and stacks.shape[0] > 1:
            raise ValueError("protocol 1 carries one channel per slice; serve a multi-channel "
                             "stack over protocol 2")
        if stacks.shape[2] > 0xFFFF or stacks.shape[3] > 0xFFFF:
            raise ValueError("slices larger than 65535 pixels a side are not supported")
        if fifo_depth < 1 or resend_depth < 1:
            raise ValueError("fifo_depth and resend_depth must be >= 1")
        unknown = set(misreport or {}) - {"protocol_version", "max_channels", "info_size",
                                          "header_version", "header_channels", "payload_planes"}
        if unknown:
            raise ValueError(f"unknown misreport keys {sorted(unknown)}")
        self.protocol_version = int(protocol_version)
        self.misreport = dict(misreport or {})
        self.stacks = stacks
        self.channels = int(stacks.shape[0])
        self.stack = stacks[0]
        self.relay = relay
        self.cadence_s = float(cadence_s)
        self.fifo_depth = int(fifo_depth)
        self.resend_depth = int(resend_depth)
        self._faults = faults
        self._log = log
        self.config: P.ImagerConfig | None = None
        self._reset(time.monotonic())

    def _reset(self, now):
        self.captured = 0
        self.armed = 0
        self.holds = 0
        self._holding = False
        self._after_hold = False
        self._cap_start = None
        self._cap_depth = 0
        self._t = now
        self._t0 = now
        self.fifo: collections.deque = collections.deque()   # (frame, resent)
        self.ring: collections.OrderedDict = collections.OrderedDict()
        self._unsent: set[int] = set()
        self._held: _Frame | None = None
        self._tx: _Transfer | None = None
        self._attempts: collections.Counter = collections.Counter()
        self.halted.clear()

    # simulation ------------------------------------------------------------
    def advance(self, now: float) -> None:
        """Run captures (and the relay moves they wait for) up to `now`."""
        while True:
            if self._cap_start is not None:
                done = self._cap_start + self.cadence_s
                if done > now:
                    return
                self._complete_capture(done)
                continue
            if self.armed == 0 or self.config is None:
                self._t = max(self._t, now)
                return
            if len(self.fifo) >= self.fifo_depth:
                if not self._holding:
                    self._holding = True
                    self.holds += 1
                self._t = max(self._t, now)
                return
            start = max(self._t, self.relay.ready_time())
            if start > now:
                return
            self.relay.advance(start)
            self._cap_start = start
            self._cap_depth = self.relay.depth_nm
            self.armed -= 1
            if self._holding:
                self._holding = False
                self._after_hold = True

    def next_event_time(self) -> float:
        """Earliest time at which a frame could enter the FIFO."""
        if self._cap_start is not None:
            return self._cap_start + self.cadence_s
        if self.armed and self.config is not None and len(self.fifo) < self.fifo_depth:
            return max(self._t, self.relay.ready_time())
        return math.inf

    def _slice(self, depth_nm: int) -> np.ndarray:
        """The configured channels' planes at this depth, ``(c, height, width)``."""
        cfg = self.config
        nc = int(self.misreport.get("payload_planes", cfg.channels))
        z = int(round(depth_nm / self.relay.step_nm))
        if 0 <= z < self.stack.shape[0]:
            img = self.stacks[np.arange(nc) % self.channels, z, :cfg.height, :cfg.width]
        else:
            img = np.zeros((nc, cfg.height, cfg.width), self.stack.dtype)
        if cfg.bits == 12:
            img = img & np.uint16(0x0FFF)
        return np.ascontiguousarray(img, dtype=P.dtype_for_bits(cfg.bits))

    def _complete_capture(self, done: float) -> None:
        start = self._cap_start
        self._cap_start = None
        self._t = done
        flags = P.FrameFlag.AFTER_HOLD if self._after_hold else 0
        self._after_hold = False
        frame = _Frame(self.captured, self._cap_depth,
                       int(round((start - self._t0) * 1e6)), int(flags),
                       self._slice(self._cap_depth).tobytes())
        self.captured += 1
        self.ring[frame.seq] = frame
        self._unsent.add(frame.seq)
        self.relay.on_capture_done(done)
        if self._faults.fires("out_of_order", frame.seq, 0):
            self._log("out_of_order", frame.seq)
            if self._held is not None:          # two in a row: release the first
                self.fifo.append((self._held, False))
            self._held = frame
            return
        self.fifo.append((frame, False))
        if self._held is not None:
            self.fifo.append((self._held, False))
            self._held = None

    # bulk IN -----------------------------------------------------------------
    def _trim_ring(self) -> None:
        """Keep every unsent frame and the `resend_depth` last sent ones."""
        sent = [seq for seq in self.ring if seq not in self._unsent]
        for seq in sent[:max(0, len(sent) - self.resend_depth)]:
            del self.ring[seq]

    def _begin_transfer(self) -> _Transfer:
        frame, resent = self.fifo.popleft()
        self._unsent.discard(frame.seq)
        self._trim_ring()
        attempt = self._attempts[frame.seq]
        self._attempts[frame.seq] += 1
        f = self._faults
        if f.disconnect == frame.seq:
            self._log("disconnect", frame.seq)
            self.connected = False
            raise _gone()
        if f.fires("timeout", frame.seq, attempt):
            self._log("timeout", frame.seq)
            raise _timeout()
        cfg = self.config
        payload = frame.payload
        claimed = len(payload)
        if f.fires("huge_payload", frame.seq, attempt):
            self._log("huge_payload", frame.seq)
            claimed = HUGE_PAYLOAD_LENGTH
        if f.fires("crc", frame.seq, attempt) and payload:
            self._log("crc", frame.seq)
            bad = bytearray(payload)
            bad[f.rng().randrange(len(bad))] ^= 0x5A
            payload = bytes(bad)
        if f.fires("short", frame.seq, attempt):
            self._log("short", frame.seq)
            payload = payload[:len(payload) // 2]
        stall = f.fires("stall", frame.seq, attempt)
        if stall:
            self._log("stall", frame.seq)
        if f.fires("duplicate", frame.seq, attempt):
            self._log("duplicate", frame.seq)
            self.fifo.appendleft((frame, resent))
        lie = self.misreport
        header = P.FrameHeader(
            frame.seq, frame.flags | (P.FrameFlag.RESENT if resent else 0), cfg.width,
            cfg.height, cfg.bits, P.bytes_per_sample(cfg.bits), frame.depth_nm, claimed,
            P.payload_crc(frame.payload), frame.timestamp_us,
            channels=int(lie.get("header_channels", cfg.channels)),
            version=self.protocol_version)
        header = self._pack_header(header, int(lie.get("header_version", self.protocol_version)))
        return _Transfer(frame, [header, memoryview(payload)], stall)

    @staticmethod
    def _pack_header(h: P.FrameHeader, version: int) -> bytes:
        """The header's wire bytes in `version` (a misreport may say what v1 cannot)."""
        if version == 1 and h.channels != 1:
            body = bytearray(h.pack(version=2))
            struct.pack_into("<H", body, 4, 1)
            struct.pack_into("<I", body, 60, P.payload_crc(bytes(body[:60])))
            return bytes(body)
        return h.pack(version=version)

    def read_into(self, buff: array.array) -> int | None:
        """Copy the next bytes of the current transfer into `buff`.

        Returns the byte count, or None if there is nothing to send yet.
        """
        if P.BULK_IN_EP in self.halted:
            raise _stall("bulk IN endpoint halted")
        if self._tx is None:
            if not self.fifo:
                return None
            self._tx = self._begin_transfer()
        tx = self._tx
        if tx.index == 1 and tx.stall_after_header:
            self._tx = None
            self.halted.add(P.BULK_IN_EP)
            raise _stall("bulk IN endpoint halted")
        seg = tx.segments[tx.index]
        n = min(len(buff), len(seg) - tx.offset)
        memoryview(buff).cast("B")[:n] = seg[tx.offset:tx.offset + n]
        tx.offset += n
        if tx.offset >= len(seg):
            # A transfer ends with a short packet.  If its length is a multiple
            # of wMaxPacketSize that is a zero-length packet, which this read
            # absorbs only if it asked for more than it got.
            if n == len(buff) and len(seg) % P.BULK_MAX_PACKET == 0 and not tx.zlp_due:
                tx.zlp_due = True
                return n
            tx.zlp_due = False
            tx.index += 1
            tx.offset = 0
            if tx.index == len(tx.segments):
                self._tx = None
        return n

    # control -----------------------------------------------------------------
    def status(self) -> P.ImagerStatus:
        """Current GET_STATUS answer."""
        flags = ((P.ImagerFlag.CONFIGURED if self.config else 0)
                 | (P.ImagerFlag.ARMED if self.armed or self._cap_start is not None else 0)
                 | (P.ImagerFlag.HALTED if P.BULK_IN_EP in self.halted else 0)
                 | (P.ImagerFlag.HOLDING if self._holding else 0))
        oldest = next(iter(self.ring)) if self.ring else self.captured
        return P.ImagerStatus(int(flags), min(self.armed, 0xFFFF), self.captured, oldest,
                              len(self.fifo), self.fifo_depth, self.holds)

    def vendor_request(self, now, direction_in, b_request, w_value, w_index, data):
        R = P.ImagerRequest
        self.advance(now)
        if direction_in:
            if b_request == R.GET_INFO:
                _, h, w = self.stack.shape
                lie = self.misreport
                info = P.DeviceInfo(P.INFO_MAGIC, int(lie.get("protocol_version",
                                                              self.protocol_version)),
                                    P.DeviceKind.IMAGER, 0x0100, w, h, self.fifo_depth,
                                    int(lie.get("max_channels", self.channels)))
                raw = info.pack() if self.protocol_version >= 2 else struct.pack(
                    P.DeviceInfo.FORMAT, *(getattr(info, f) for f in (
                        "magic", "protocol_version", "kind", "firmware_version", "max_width",
                        "max_height", "fifo_depth")))
                if "info_size" in lie:
                    raw = struct.pack(P.DeviceInfo.FORMAT_V2, *(getattr(info, f) for f in (
                        "magic", "protocol_version", "kind", "firmware_version", "max_width",
                        "max_height", "fifo_depth", "max_channels")))[:int(lie["info_size"])]
                return raw
            if b_request == R.GET_STATUS:
                return self.status().pack()
            raise _stall(f"imager IN request {b_request:#04x}")
        if b_request == R.CONFIGURE:
            self._configure(now, data)
        elif b_request == R.CAPTURE:
            if self.config is None or w_value == 0:
                raise _stall("CAPTURE before CONFIGURE or with count 0")
            self.armed += w_value
        elif b_request == R.STOP:
            self.armed = 0
        elif b_request == R.RESEND:
            self._resend(P.join_u32(w_value, w_index))
        else:
            raise _stall(f"imager OUT request {b_request:#04x}")
        return b""

    def _configure(self, now, data):
        if len(data) != P.ImagerConfig.SIZE:
            raise _stall("CONFIGURE needs 8 bytes")
        cfg = P.ImagerConfig.unpack(data)
        if self.protocol_version == 1:
            cfg = P.ImagerConfig(cfg.width, cfg.height, cfg.bits)   # byte 5 is reserved in v1
        elif not 1 <= cfg.channels <= self.channels:
            raise _stall(f"{cfg.channels} channels asked, the imager has {self.channels}")
        _, h, w = self.stack.shape
        try:
            container = P.dtype_for_bits(cfg.bits)
        except ValueError:
            raise _stall(f"unsupported bits {cfg.bits}") from None
        if not (1 <= cfg.width <= w and 1 <= cfg.height <= h) or \
                container.itemsize != self.stack.dtype.itemsize:
            raise _stall("configuration does not fit this sensor")
        self.config = cfg
        self._reset(now)

    def _resend(self, seq):
        if seq not in self.ring:
            raise _stall(f"frame {seq} not in the resend ring")
        self.halted.discard(P.BULK_IN_EP)
        if self._tx is not None:
            aborted = self._tx.frame
            self._tx = None
            if aborted.seq != seq:
                self.fifo.appendleft((aborted, False))
        self.fifo.appendleft((self.ring[seq], True))


# --------------------------------------------------------------------------
# Backend
# --------------------------------------------------------------------------
class _Handle:
    def __init__(self, device):
        self.device = device


class EmulatedBackend(usb.backend.IBackend):
    """A pyusb backend whose bus holds an emulated imager and relay.

    Parameters
    ----------
    stack : array_like
        ``(z, y, x)`` uint8 or uint16 stack the imager replays (protocol 1), or
        ``(c, z, y, x)``, c = 1..4 channels (protocol 2).
    cadence_s : float, optional
        Acquisition time per slice (0 allowed).
    step_um : float, optional
        Initial relay step size in µm.
    relay_interval_ms : int, optional
        Initial relay interval in ms.
    fifo_depth : int, optional
        Imager frame FIFO capacity.
    resend_depth : int, optional
        Sent frames the imager keeps for RESEND (besides those not yet sent).
    faults : Faults, optional
        Faults to inject (none by default).
    protocol_version : int, optional
        1 or 2 (default: 1 for a 3-D stack, 2 for a 4-D one), both devices.
    misreport : dict, optional
        Wire lies of the imager, for tests (:class:`EmulatedImager`).

    Attributes
    ----------
    imager : EmulatedImager
    relay : EmulatedRelay
    injected : list of InjectedFault
        Every fault injected so far.
    """

    def __init__(self, stack, *, cadence_s: float = 0.0, step_um: float = 1.0,
                 relay_interval_ms: int = 0, fifo_depth: int = 4, resend_depth: int = 16,
                 faults: Faults | None = None, protocol_version: int | None = None,
                 misreport: dict | None = None):
        super().__init__()
        self.faults = faults if faults is not None else Faults()
        self.injected: list[InjectedFault] = []
        self._cond = threading.Condition(threading.RLock())
        if protocol_version is None:
            protocol_version = 2 if np.ndim(stack) == 4 else 1
        self.relay = EmulatedRelay(step_um=step_um, interval_ms=relay_interval_ms,
                                   faults=self.faults, log=self._log,
                                   protocol_version=protocol_version)
        self.imager = EmulatedImager(stack, self.relay, cadence_s=cadence_s,
                                     fifo_depth=fifo_depth, resend_depth=resend_depth,
                                     faults=self.faults, log=self._log,
                                     protocol_version=protocol_version, misreport=misreport)
        self.devices = (self.imager, self.relay)

    def _log(self, kind: str, number: int) -> None:
        self.injected.append(InjectedFault(kind, number, time.time()))

    def injected_kinds(self) -> list[str]:
        """Kinds of the faults injected so far, in order."""
        return [f.kind for f in self.injected]

    def unplug(self, device: _EmulatedDevice) -> None:
        """Remove `device` (``backend.imager`` or ``backend.relay``) from the bus."""
        with self._cond:
            device.connected = False
            self._cond.notify_all()

    def _advance(self, now: float) -> None:
        self.imager.advance(now)
        self.relay.advance(now)

    @staticmethod
    def _check(device: _EmulatedDevice) -> None:
        if not device.connected:
            raise _gone()

    # enumeration and descriptors ---------------------------------------------
    def enumerate_devices(self) -> Iterable:
        return [d for d in self.devices if d.connected]

    def get_parent(self, dev):
        return None

    def get_device_descriptor(self, dev):
        return dev.device_descriptor

    def get_configuration_descriptor(self, dev, config):
        if config != 0:
            raise IndexError("configuration index out of range")
        return dev.config_descriptor

    def get_interface_descriptor(self, dev, intf, alt, config):
        if (intf, alt, config) != (0, 0, 0):
            raise IndexError("interface index out of range")
        return dev.interface_descriptor

    def get_endpoint_descriptor(self, dev, ep, intf, alt, config):
        if (intf, alt, config) != (0, 0, 0) or not 0 <= ep < len(dev.endpoint_descriptors):
            raise IndexError("endpoint index out of range")
        return dev.endpoint_descriptors[ep]

    # device handles ----------------------------------------------------------
    def open_device(self, dev):
        self._check(dev)
        return _Handle(dev)

    def close_device(self, dev_handle):
        pass

    def set_configuration(self, dev_handle, config_value):
        with self._cond:
            self._check(dev_handle.device)
            if config_value not in (0, 1):
                raise _stall(f"no configuration {config_value}")
            dev_handle.device.configuration = config_value

    def get_configuration(self, dev_handle):
        self._check(dev_handle.device)
        return dev_handle.device.configuration

    def set_interface_altsetting(self, dev_handle, intf, altsetting):
        self._check(dev_handle.device)
        if (intf, altsetting) != (0, 0):
            raise _stall("no such alternate setting")

    def claim_interface(self, dev_handle, intf):
        self._check(dev_handle.device)
        if intf != 0:
            raise usb.core.USBError("Entity not found", -5, errno.ENOENT)

    def release_interface(self, dev_handle, intf):
        self._check(dev_handle.device)

    def clear_halt(self, dev_handle, ep):
        with self._cond:
            self._check(dev_handle.device)
            dev_handle.device.halted.discard(ep)

    # transfers ---------------------------------------------------------------
    def ctrl_transfer(self, dev_handle, bmRequestType, bRequest, wValue, wIndex, data,
                      timeout):
        device = dev_handle.device
        with self._cond:
            self._check(device)
            now = time.monotonic()
            self._advance(now)
            direction_in = bool(bmRequestType & 0x80)
            length = len(data) if direction_in else 0
            if (bmRequestType & 0x60) == 0x00:
                answer = device.standard_request(bmRequestType, bRequest, wValue, wIndex,
                                                 length)
            elif (bmRequestType & 0x60) == 0x40 and (bmRequestType & 0x1F) == 0:
                answer = device.vendor_request(now, direction_in, bRequest, wValue, wIndex,
                                               bytes(data) if not direction_in else b"")
            else:
                raise _stall("only standard and vendor device requests are supported")
            self._cond.notify_all()
            if not direction_in:
                return len(data)
            n = min(len(answer), length)
            data[:n] = array.array("B", answer[:n])
            return n

    def bulk_read(self, dev_handle, ep, intf, buff, timeout):
        device = dev_handle.device
        if device is not self.imager or ep != P.BULK_IN_EP:
            raise _stall(f"no bulk IN endpoint {ep:#04x}")
        deadline = time.monotonic() + timeout / 1000.0 if timeout else math.inf
        with self._cond:
            while True:
                self._check(device)
                now = time.monotonic()
                self._advance(now)
                n = device.read_into(buff)
                if n is not None:
                    return n
                wake = min(deadline, device.next_event_time())
                if now >= deadline:
                    raise _timeout()
                self._cond.wait(None if wake == math.inf else max(0.0, wake - now))

    def bulk_write(self, dev_handle, ep, intf, data, timeout):
        self._check(dev_handle.device)
        raise _stall(f"no bulk OUT endpoint {ep:#04x}")
