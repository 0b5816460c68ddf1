"""Driver of the LSCEM imaging device.

:meth:`Imager.capture` returns the next slice as a validated :class:`Frame`,
in strict sequence order, or raises a :class:`~lscem.devices.errors.
DeviceError`.  It never returns a missing or corrupted slice:

* the header is checked (magic, version, size, header CRC, geometry, channel
  count) and the payload length compared with ``channels * width * height *
  bytes_per_sample`` *before* any buffer is allocated;
* the payload is checked against its CRC-32 (and, for 12-bit data, its range);
* a timeout, stall (after ``clear_halt``), short payload, CRC error or bad
  header is answered by RESEND of the expected frame, at most `max_retries`
  times per slice;
* a duplicate (sequence already delivered) is drained and discarded;
* a frame ahead of the expected one is kept (reordering) and the expected
  one re-requested.

Each fault met is appended to :attr:`Imager.fault_events`.
"""

from __future__ import annotations

import array
import time
from dataclasses import dataclass

import numpy as np
import usb.core

from . import _usb
from . import protocol as P
from .errors import (CaptureTimeoutError, DeviceError, FaultEvent, FaultKind, FrameError,
                     ProtocolError, is_stall, is_timeout)

__all__ = ["Frame", "Imager", "find_imager"]

LABEL = "imager"


@dataclass(frozen=True)
class Frame:
    """One validated slice.

    Attributes
    ----------
    sequence : int
        Frame sequence number (0 = first after :meth:`Imager.configure`).
    depth_um : float
        Focal depth at the start of the capture, µm.
    timestamp : float
        Start of the capture, seconds since configure (device clock).
    data : numpy.ndarray
        ``(height, width)`` uint8 (8-bit) or uint16 (12/16-bit) samples; with the
        imager configured for C > 1 channels (protocol 2), ``(C, height, width)``.
    depth_nm : int
        The same depth in integer nm, as sent.
    flags : int
        :class:`~lscem.devices.protocol.FrameFlag` bits.
    """

    sequence: int
    depth_um: float
    timestamp: float
    data: np.ndarray
    depth_nm: int
    flags: int = 0

    @property
    def channels(self) -> int:
        """Channels in :attr:`data` (1 for a 2-D slice)."""
        return 1 if self.data.ndim == 2 else int(self.data.shape[0])


class _BadFrame(Exception):
    """A frame failed validation; recoverable by RESEND."""

    def __init__(self, kind: str, detail: str):
        super().__init__(detail)
        self.kind = kind
        self.detail = detail


class Imager:
    """Driver for the imager on a configured ``usb.core.Device``.

    Parameters
    ----------
    device : usb.core.Device
        The imager, e.g. from :func:`find_imager`.
    timeout_ms : int, optional
        Timeout of each bulk read.  Should exceed the acquisition cadence.
    max_retries : int, optional
        Re-requests allowed per slice before :class:`FrameError`.
    max_wait_s : float, optional
        Longest :meth:`capture` waits for a frame still being captured.
    chunk_bytes : int, optional
        Bulk read size for payloads (a multiple of 512).
    max_payload_bytes : int, optional
        Largest payload :meth:`configure` accepts.
    reorder_window : int, optional
        Frames ahead of the expected one that are buffered while waiting for
        it before it is re-requested (a timeout re-requests it too).
    """

    def __init__(self, device: usb.core.Device, *, timeout_ms: int = 3000,
                 max_retries: int = 4, max_wait_s: float = 30.0,
                 chunk_bytes: int = 1 << 20, max_payload_bytes: int = 1 << 28,
                 reorder_window: int = 2):
        if chunk_bytes <= 0 or chunk_bytes % P.BULK_MAX_PACKET:
            raise ValueError(f"chunk_bytes must be a positive multiple of "
                             f"{P.BULK_MAX_PACKET}")
        self.device = device
        self.timeout_ms = int(timeout_ms)
        self.max_retries = int(max_retries)
        self.max_wait_s = float(max_wait_s)
        self.max_payload_bytes = int(max_payload_bytes)
        self.reorder_window = int(reorder_window)
        self.info = _usb.read_info(device, LABEL, P.DeviceKind.IMAGER,
                                   P.ImagerRequest.GET_INFO)
        #: Faults met so far (recovered or not), for the session report.
        self.fault_events: list[FaultEvent] = []
        self._header_buf = array.array("B", bytes(P.BULK_MAX_PACKET))
        self._chunk = array.array("B", bytes(chunk_bytes))
        self._config: P.ImagerConfig | None = None
        self._expected = 0
        self._armed = 0
        self._stash: dict[int, Frame] = {}
        #: frames re-requested after a timeout: a later copy of one arrived out of order
        self._timed_out: set[int] = set()

    # lifecycle -----------------------------------------------------------------
    def close(self) -> None:
        """Release the USB resources (the device can be reopened)."""
        _usb.dispose(self.device)

    def __enter__(self) -> "Imager":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # commands ------------------------------------------------------------------
    @property
    def config(self) -> P.ImagerConfig | None:
        """The configuration last sent, or None."""
        return self._config

    @property
    def next_sequence(self) -> int:
        """Sequence number the next :meth:`capture` returns."""
        return self._expected

    @property
    def max_channels(self) -> int:
        """Channels per slice the imager can send (1 for a protocol-1 device)."""
        return int(self.info.max_channels) if self.info.protocol_version >= 2 else 1

    def configure(self, width: int, height: int, bits: int = 12, channels: int = 1) -> None:
        """Set the slice geometry and channel count; resets the sequence to 0.

        Parameters
        ----------
        width, height : int
            Slice size in pixels (at most ``info.max_width`` x ``max_height``).
        bits : int
            8, 12 or 16.
        channels : int
            Channels per slice, 1..:attr:`max_channels` (the device's first
            ``channels`` detectors); more than 1 needs a protocol-2 imager.
            :meth:`capture` then returns ``(channels, height, width)`` frames.

        Raises
        ------
        ValueError
            Values the device cannot take (checked here first).
        DeviceError
            The device refused the configuration.
        """
        if isinstance(channels, bool) or not isinstance(channels, (int, np.integer)) \
                or not 1 <= channels <= P.MAX_CHANNELS:
            raise ValueError(f"channels must be an integer 1..{P.MAX_CHANNELS}, got {channels!r}")
        channels = int(channels)
        if channels > self.max_channels:
            raise ValueError(f"the imager (protocol {self.info.protocol_version}) sends "
                             f"{self.max_channels} channel(s) per slice; {channels} asked for")
        size = P.payload_size(width, height, bits, channels)       # validates bits
        if not (1 <= width <= self.info.max_width and 1 <= height <= self.info.max_height):
            raise ValueError(f"{width}x{height} outside the sensor's "
                             f"{self.info.max_width}x{self.info.max_height}")
        if size > self.max_payload_bytes:
            raise ValueError(f"{size}-byte slices exceed max_payload_bytes")
        cfg = P.ImagerConfig(width, height, bits, channels)
        try:
            _usb.vendor_out(self.device, LABEL, P.ImagerRequest.CONFIGURE, data=cfg.pack())
        except usb.core.USBError as exc:
            what = f" x {channels} channels" if channels > 1 else ""
            raise DeviceError(f"imager refused {width}x{height}x{bits}-bit{what}: {exc}") from exc
        self._config = cfg
        self._expected = 0
        self._armed = 0
        self._stash.clear()
        self._timed_out.clear()

    def start(self, count: int) -> None:
        """Arm `count` captures; the device captures them at its cadence.

        :meth:`capture` then reads them in order.  Without :meth:`start`,
        each :meth:`capture` arms one capture itself (host-paced mode).
        """
        self._require_config()
        if not 1 <= count <= 0xFFFF:
            raise ValueError("count must be in 1..65535")
        self._out(P.ImagerRequest.CAPTURE, count)
        self._armed += count

    def stop(self) -> None:
        """Disarm captures not yet started; frames already captured stay readable."""
        self._out(P.ImagerRequest.STOP)
        st = self.status()
        self._armed = max(0, st.captured - self._expected)

    def status(self) -> P.ImagerStatus:
        """Read GET_STATUS."""
        data = _usb.vendor_in(self.device, LABEL, P.ImagerRequest.GET_STATUS,
                              P.ImagerStatus.SIZE)
        return P.ImagerStatus.unpack(data)

    # capture -------------------------------------------------------------------
    def capture(self) -> Frame:
        """Return the next slice, validated, in sequence order.

        Raises
        ------
        FrameError
            The slice could not be received intact within `max_retries`
            re-requests, or the device can no longer resend it.
        CaptureTimeoutError
            Nothing arrived within `max_wait_s`.
        DeviceDisconnectedError
            The imager left the bus.
        """
        self._require_config()
        seq = self._expected
        if seq in self._stash:
            return self._deliver(self._stash.pop(seq))
        if self._armed == 0:
            self._out(P.ImagerRequest.CAPTURE, 1)
            self._armed = 1
        retries = 0
        discarded = 0
        deadline = time.monotonic() + self.max_wait_s
        while True:
            try:
                with _usb.translate(LABEL):
                    frame = self._receive_frame()
            except _BadFrame as bad:
                retries = self._recover(bad.kind, seq, retries, bad.detail)
                continue
            except usb.core.USBError as exc:
                if is_stall(exc):
                    self._clear_halt()
                    retries = self._recover(FaultKind.STALL, seq, retries, str(exc))
                elif is_timeout(exc):
                    retries = self._on_timeout(seq, retries, deadline)
                else:
                    raise DeviceError(f"imager USB error on frame {seq}: {exc}") from exc
                continue
            if frame is None:                         # duplicate, drained
                discarded += 1
                if discarded > self.info.fifo_depth + 16 + self.max_retries:
                    raise FrameError(f"frame {seq}: too many duplicates in a row")
                continue
            if frame.flags & P.FrameFlag.AFTER_HOLD:
                self._event(FaultKind.SLOW_CONSUMER, frame.sequence, "none needed",
                            "device FIFO was full and held capture (back-pressure); "
                            "no slice lost")
            if frame.sequence == seq:
                return self._deliver(frame)
            # ahead of the expected frame: keep it; the missing one usually
            # follows (reordering), else re-request it
            self._stash[frame.sequence] = frame
            detail = f"frame {frame.sequence} arrived before frame {seq}; kept it"
            if len(self._stash) <= self.reorder_window:
                self._event(FaultKind.OUT_OF_ORDER, seq, "reordered", detail)
            elif len(self._stash) > self.info.fifo_depth + 16:
                raise FrameError(f"frame {seq} missing and {len(self._stash)} later frames "
                                 f"already buffered")
            else:
                retries = self._recover(FaultKind.OUT_OF_ORDER, seq, retries, detail)

    # internals -----------------------------------------------------------------
    def _require_config(self) -> None:
        if self._config is None:
            raise DeviceError("imager not configured: call configure() first")

    def _out(self, request, w_value=0, w_index=0, data=b"") -> None:
        try:
            _usb.vendor_out(self.device, LABEL, request, w_value, w_index, data)
        except usb.core.USBError as exc:
            if is_stall(exc):
                raise ProtocolError(f"imager refused request {request.name}: {exc}") from exc
            raise

    def _event(self, kind, seq, action, detail="") -> None:
        self.fault_events.append(FaultEvent(kind, seq, action, detail))

    def _deliver(self, frame: Frame) -> Frame:
        self._expected = frame.sequence + 1
        self._armed = max(0, self._armed - 1)
        return frame

    def _clear_halt(self) -> None:
        try:
            self.device.clear_halt(P.BULK_IN_EP)
        except (usb.core.USBError, NotImplementedError):
            pass                                 # RESEND clears the halt too

    def _recover(self, kind: str, seq: int, retries: int, detail: str) -> int:
        """Record `kind` on frame `seq` and RESEND it; return the new retry count."""
        retries += 1
        if retries > self.max_retries:
            self._event(kind, seq, "raised", detail)
            raise FrameError(f"frame {seq}: {kind} ({detail}); still failing after "
                             f"{self.max_retries} re-requests")
        lo, hi = P.split_u32(seq)
        try:
            _usb.vendor_out(self.device, LABEL, P.ImagerRequest.RESEND, lo, hi)
        except usb.core.USBError as exc:
            self._event(kind, seq, "raised", f"{detail}; RESEND refused: {exc}")
            raise FrameError(f"frame {seq}: {kind} ({detail}) and the device can no "
                             f"longer resend it ({exc})") from exc
        self._event(kind, seq, "re-requested", detail)
        return retries

    def _on_timeout(self, seq: int, retries: int, deadline: float) -> int:
        st = self.status()
        if st.captured > seq:                       # captured but never arrived
            self._timed_out.add(seq)
            return self._recover(FaultKind.TIMEOUT, seq, retries,
                                 f"frame captured but no transfer within {self.timeout_ms} ms")
        if not st.flags & P.ImagerFlag.ARMED:
            raise CaptureTimeoutError(f"frame {seq}: no capture armed on the device "
                                      f"(captured {st.captured})")
        if time.monotonic() > deadline:
            raise CaptureTimeoutError(f"frame {seq}: not captured within "
                                      f"{self.max_wait_s} s")
        return retries                             # still capturing: keep waiting

    def _read(self, buf: array.array) -> int:
        return self.device.read(P.BULK_IN_EP, buf, self.timeout_ms)

    def _receive_frame(self) -> Frame | None:
        """Read one frame; None for a drained duplicate; _BadFrame if invalid."""
        n = self._read(self._header_buf)
        for _ in range(2):                 # zero-length packet ending a payload
            if n:
                break
            n = self._read(self._header_buf)
        if n != P.FrameHeader.SIZE:
            raise _BadFrame(FaultKind.BAD_HEADER,
                            f"header transfer of {n} bytes, expected {P.FrameHeader.SIZE}")
        try:
            header = P.FrameHeader.unpack(memoryview(self._header_buf)[:n])
        except ValueError as exc:
            raise _BadFrame(FaultKind.BAD_HEADER, str(exc)) from None
        expected = self._check_header(header)
        if header.sequence < self._expected or header.sequence in self._stash:
            self._drain(expected)
            if header.sequence in self._timed_out:
                # the original of a frame that timed out and was re-sent: it was held
                # back and delivered after later traffic, i.e. out of order
                self._timed_out.discard(header.sequence)
                self._event(FaultKind.OUT_OF_ORDER, header.sequence, "discarded",
                            f"frame {header.sequence} arrived after its re-request "
                            f"(expecting {self._expected}): delivered out of order")
            else:
                self._event(FaultKind.DUPLICATE, header.sequence, "discarded",
                            f"already received (expecting {self._expected})")
            return None
        payload = np.empty(expected, np.uint8)      # only after the length check
        got = self._read_payload(memoryview(payload))
        if got != expected:
            raise _BadFrame(FaultKind.SHORT, f"payload ended after {got} of {expected} "
                                             f"bytes")
        crc = P.payload_crc(payload)
        if crc != header.payload_crc:
            raise _BadFrame(FaultKind.CRC, f"payload CRC {crc:#010x} != header "
                                           f"{header.payload_crc:#010x}")
        cfg = self._config
        shape = (cfg.height, cfg.width) if cfg.channels == 1 else (cfg.channels, cfg.height, cfg.width)
        data = payload.view(P.dtype_for_bits(cfg.bits)).reshape(shape)
        if cfg.bits == 12 and data.size and int(data.max()) > 0x0FFF:
            raise _BadFrame("bad_sample", "12-bit frame has samples above 4095")
        return Frame(header.sequence, header.depth_um, header.timestamp_us / 1e6, data,
                     header.depth_nm, header.flags)

    def _check_header(self, h: P.FrameHeader) -> int:
        """Check version, channel count, geometry and payload length; return the expected
        length."""
        cfg = self._config
        if h.version != self.info.protocol_version:
            raise _BadFrame(FaultKind.BAD_HEADER,
                            f"frame {h.sequence} has a version-{h.version} header; the imager "
                            f"speaks protocol {self.info.protocol_version}")
        if h.channels != cfg.channels:
            raise _BadFrame(FaultKind.BAD_HEADER,
                            f"frame {h.sequence} carries {h.channels} channel(s), configured "
                            f"{cfg.channels}")
        expected = P.payload_size(cfg.width, cfg.height, cfg.bits, cfg.channels)
        if h.payload_length != expected:
            kind = FaultKind.HUGE_PAYLOAD if h.payload_length > expected \
                else FaultKind.BAD_HEADER
            planes = f" x {cfg.channels} channel planes" if cfg.channels > 1 else ""
            raise _BadFrame(kind, f"header of frame {h.sequence} claims a "
                                  f"{h.payload_length}-byte payload, expected {expected} "
                                  f"for {cfg.width}x{cfg.height}x{cfg.bits}-bit{planes}; not "
                                  f"allocated")
        if (h.width, h.height, h.bits) != (cfg.width, cfg.height, cfg.bits) or \
                h.sample_bytes != P.bytes_per_sample(cfg.bits):
            raise _BadFrame(FaultKind.BAD_HEADER,
                            f"frame {h.sequence} is {h.width}x{h.height}x{h.bits}-bit, "
                            f"configured {cfg.width}x{cfg.height}x{cfg.bits}-bit")
        return expected

    def _read_payload(self, out: memoryview) -> int:
        """Read a payload transfer into `out`; return the bytes received."""
        got = 0
        chunk = memoryview(self._chunk)
        while got < len(out):
            n = self._read(self._chunk)
            take = min(n, len(out) - got)
            out[got:got + take] = chunk[:take]
            got += take
            if n < len(self._chunk):              # short packet: transfer ended
                break
        return got

    def _drain(self, length: int) -> None:
        """Read and drop a payload transfer of `length` bytes."""
        got = 0
        while got < length:
            n = self._read(self._chunk)
            got += n
            if n < len(self._chunk):
                break


def find_imager(backend=None, **options) -> Imager:
    """Find the imager by VID/PID and return its driver.

    Parameters
    ----------
    backend : usb.backend.IBackend, optional
        E.g. an :class:`~lscem.devices.emulator.EmulatedBackend`; None uses
        libusb (real hardware).
    **options
        Passed to :class:`Imager`.

    Raises
    ------
    DeviceNotFoundError
        No imager (the message says how to use the emulator instead).
    """
    return Imager(_usb.find_device(P.IMAGER_PRODUCT_ID, LABEL, backend), **options)
