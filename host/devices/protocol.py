"""Wire protocol of the LSCEM imager and relay switchbox (USB).

This module is the single source of every number that crosses the bus: the
vendor/product ids, the vendor control requests, the layouts of their data
stages, and the header of the bulk IN frames.  ``docs/usb-protocol.md``
describes the same protocol for people; keep the two in step.

Everything is little-endian.  Only :mod:`struct` and :func:`zlib.crc32` are
used, so the layouts are exactly what the format strings say.

Overview
--------
Both devices have one configuration (value 1) and one vendor-class interface
(number 0).  The imager's interface has one bulk IN endpoint (``0x81``,
``wMaxPacketSize`` 512); the relay has no endpoints besides EP0.

All commands are vendor requests to the device recipient:
``bmRequestType = 0x40`` (host to device) or ``0xC0`` (device to host).  A
device answers a request it cannot honour (unknown ``bRequest``, bad value,
busy, sequence number not held) with a STALL on EP0, which pyusb raises as
``USBError`` with ``errno`` 32.

One slice is one *frame*, sent as two bulk transfers on ``0x81``: a
:data:`HEADER_SIZE`-byte header (shorter than one packet, so it ends its
transfer) and then the payload, ``channels * width * height * bytes_per_sample``
bytes of row-major samples (channel 0's plane first), ended by a short packet (a
zero-length packet if the payload is a multiple of 512 bytes).  A read that
returns fewer bytes than asked therefore means "end of this transfer".

Versions
--------
Protocol 1 carries one channel per slice.  Protocol 2 (:data:`PROTOCOL_VERSION`)
carries 1..:data:`MAX_CHANNELS` channels: GET_INFO grows by 4 bytes
(``max_channels``), CONFIGURE's reserved byte 5 asks for a channel count (0 or 1:
one channel, so a version-1 CONFIGURE is a valid version-2 one), and the frame
header (version 2) says in its former reserved field at offset 22 how many
channel planes the payload holds; the CRC covers them all.  The driver speaks both
(:data:`PROTOCOL_VERSIONS`): a version-1 device is a one-channel device.
"""

from __future__ import annotations

import enum
import struct
import zlib
from dataclasses import dataclass

import numpy as np

from .errors import WireFormatError

__all__ = [
    "VENDOR_ID", "IMAGER_PRODUCT_ID", "RELAY_PRODUCT_ID", "PROTOCOL_VERSION",
    "PROTOCOL_VERSIONS", "HEADER_VERSIONS", "MAX_CHANNELS",
    "BULK_IN_EP", "BULK_MAX_PACKET", "REQ_OUT", "REQ_IN",
    "DeviceKind", "ImagerRequest", "RelayRequest",
    "DeviceInfo", "ImagerConfig", "ImagerStatus", "RelayStatus", "FrameHeader",
    "FRAME_MAGIC", "INFO_MAGIC", "HEADER_SIZE", "HEADER_VERSION",
    "FrameFlag", "ImagerFlag", "RelayFlag",
    "bytes_per_sample", "dtype_for_bits", "payload_size", "payload_crc",
    "split_u32", "join_u32", "STEP_SEQ_MODULUS", "next_step_seq",
]

# --------------------------------------------------------------------------
# Identity
# --------------------------------------------------------------------------
#: pid.codes' open-source vendor id.  PIDs 0x0001-0x0010 are its *test* ids:
#: fine for development and the emulator, not for shipped hardware.
VENDOR_ID = 0x1209
#: Imaging device (test PID).
IMAGER_PRODUCT_ID = 0x0001
#: Relay switchbox (test PID).
RELAY_PRODUCT_ID = 0x0002
#: The newest protocol (GET_INFO's ``protocol_version``): 2, channels per slice.
PROTOCOL_VERSION = 2
#: Protocol versions this driver speaks; it refuses a device reporting another.
PROTOCOL_VERSIONS = (1, 2)
#: Most channels one slice carries (protocol 2).
MAX_CHANNELS = 4

#: Bulk IN endpoint of the imager.
BULK_IN_EP = 0x81
#: ``wMaxPacketSize`` of :data:`BULK_IN_EP` (high speed).
BULK_MAX_PACKET = 512

#: ``bmRequestType`` of a vendor request, host to device, device recipient.
REQ_OUT = 0x40
#: ``bmRequestType`` of a vendor request, device to host, device recipient.
REQ_IN = 0xC0


class DeviceKind(enum.IntEnum):
    """Value of :attr:`DeviceInfo.kind`."""

    IMAGER = 1
    RELAY = 2


class ImagerRequest(enum.IntEnum):
    """``bRequest`` values understood by the imager."""

    #: IN, 16 bytes (protocol 1) or 20 (protocol 2): :class:`DeviceInfo`.
    GET_INFO = 0x00
    #: OUT, 8 bytes: :class:`ImagerConfig`.  Resets the sequence to 0 and
    #: empties the frame FIFO and the resend ring.
    CONFIGURE = 0x01
    #: OUT, no data; ``wValue`` = number of slices to arm (1-65535).
    CAPTURE = 0x02
    #: OUT, no data: disarm captures not yet started (the FIFO is kept).
    STOP = 0x03
    #: OUT, no data; ``wValue`` = low 16 bits, ``wIndex`` = high 16 bits of
    #: the sequence number.  Aborts the frame in flight on the bulk pipe,
    #: clears a halt, and queues the frame at the head of the FIFO.  STALLs if
    #: the frame is not (or no longer) in the resend ring.
    RESEND = 0x04
    #: IN, 24 bytes: :class:`ImagerStatus`.
    GET_STATUS = 0x05


class RelayRequest(enum.IntEnum):
    """``bRequest`` values understood by the relay switchbox."""

    #: IN, 16 bytes: :class:`DeviceInfo`.
    GET_INFO = 0x00
    #: OUT, no data; ``wValue`` = signed 16-bit number of increments,
    #: ``wIndex`` = step sequence number (1-65535).  The move completes, and
    #: is acknowledged in :attr:`RelayStatus.last_ack`, one interval later.
    #: Re-sending the sequence number last acknowledged re-acknowledges
    #: without moving (so a retry never double-steps).  STALLs while busy
    #: with another sequence number.
    STEP = 0x01
    #: OUT, no data; ``wValue`` = interval in ms (0-65535).
    SET_INTERVAL = 0x02
    #: OUT, 4 bytes: ``<i`` step size in nm (µm * 1000), > 0.
    SET_STEP_SIZE = 0x03
    #: OUT, no data; ``wValue`` = 1 to step one increment one interval after
    #: every completed capture (the imager's sync line), 0 to disarm.
    SET_AUTO_STEP = 0x04
    #: IN, 20 bytes: :class:`RelayStatus`.
    GET_STATUS = 0x05
    #: OUT, no data: define the current position as depth 0, step count 0.
    ZERO = 0x06


#: Step sequence numbers are 16 bits; 0 means "nothing acknowledged yet".
STEP_SEQ_MODULUS = 1 << 16


def next_step_seq(seq: int) -> int:
    """Return the step sequence number after `seq` (1..65535, skipping 0)."""
    seq = (seq + 1) % STEP_SEQ_MODULUS
    return seq or 1


def split_u32(value: int) -> tuple[int, int]:
    """Split a 32-bit value into ``(wValue, wIndex)`` = (low, high) halves."""
    if not 0 <= value < 1 << 32:
        raise ValueError(f"{value} does not fit in 32 bits")
    return value & 0xFFFF, value >> 16


def join_u32(w_value: int, w_index: int) -> int:
    """Inverse of :func:`split_u32`."""
    return (w_index << 16) | w_value


# --------------------------------------------------------------------------
# Control data stages
# --------------------------------------------------------------------------
INFO_MAGIC = b"LSCE"


@dataclass(frozen=True)
class DeviceInfo:
    """GET_INFO answer of either device: 16 bytes ``<4sHHHHHH`` (protocol 1), 20 bytes
    ``<4sHHHHHHB3x`` (protocol 2: ``max_channels`` and 3 reserved bytes).

    The host asks for :attr:`SIZE_V2` bytes; a protocol-1 device answers 16 (a short
    control transfer), a protocol-2 device 20.

    Attributes
    ----------
    magic : bytes
        :data:`INFO_MAGIC`.
    protocol_version : int
        :data:`PROTOCOL_VERSION` of the firmware.
    kind : int
        A :class:`DeviceKind`.
    firmware_version : int
        BCD, e.g. ``0x0100``.
    max_width, max_height : int
        Largest slice the imager captures (0 for the relay).
    fifo_depth : int
        Frames the imager buffers before it holds capture (0 for the relay).
    max_channels : int
        Channels per slice the imager can send (protocol 2, 1..4; 0 for the relay).
        A protocol-1 answer has no such field: 1.
    """

    magic: bytes
    protocol_version: int
    kind: int
    firmware_version: int
    max_width: int
    max_height: int
    fifo_depth: int
    max_channels: int = 1

    FORMAT = "<4sHHHHHH"
    SIZE = struct.calcsize(FORMAT)
    FORMAT_V2 = "<4sHHHHHHB3x"
    SIZE_V2 = struct.calcsize(FORMAT_V2)

    def pack(self) -> bytes:
        """Return the wire bytes: :attr:`SIZE` of them for protocol 1, else :attr:`SIZE_V2`."""
        fields = (self.magic, self.protocol_version, self.kind, self.firmware_version,
                  self.max_width, self.max_height, self.fifo_depth)
        if self.protocol_version < 2:
            return struct.pack(self.FORMAT, *fields)
        return struct.pack(self.FORMAT_V2, *fields, self.max_channels)

    @classmethod
    def unpack(cls, data: bytes) -> "DeviceInfo":
        """Parse the wire bytes: :attr:`SIZE` (protocol 1, ``max_channels`` 1) or
        :attr:`SIZE_V2` of them; which version they claim is checked by the driver."""
        raw = bytes(data)
        if len(raw) == cls.SIZE:
            return cls(*struct.unpack(cls.FORMAT, raw))
        if len(raw) == cls.SIZE_V2:
            return cls(*struct.unpack(cls.FORMAT_V2, raw))
        raise WireFormatError(f"DeviceInfo is {cls.SIZE} bytes (protocol 1) or {cls.SIZE_V2} "
                              f"(protocol 2) on the wire, got {len(raw)}")


@dataclass(frozen=True)
class ImagerConfig:
    """CONFIGURE data stage (8 bytes, ``<HHBB2x``).

    Attributes
    ----------
    width, height : int
        Slice size in pixels, 1-65535.
    bits : int
        Bits per sample: 8 (sent as uint8), 12 or 16 (sent as little-endian
        uint16; 12-bit data in the low bits).
    channels : int
        Channels per slice (protocol 2: 1..``max_channels``).  On the wire byte 5,
        reserved (0) in protocol 1: 0 and 1 both mean one channel, and one channel is
        sent as 0, so a one-channel configuration is the same 8 bytes in both versions.
    """

    width: int
    height: int
    bits: int
    channels: int = 1

    FORMAT = "<HHBB2x"
    SIZE = struct.calcsize(FORMAT)

    def pack(self) -> bytes:
        """Return the wire bytes."""
        return struct.pack(self.FORMAT, self.width, self.height, self.bits,
                           0 if self.channels == 1 else self.channels)

    @classmethod
    def unpack(cls, data: bytes) -> "ImagerConfig":
        """Parse the wire bytes (channel count 0 reads as 1)."""
        w, h, bits, nc = _unpack_exact(cls, data)
        return cls(w, h, bits, nc or 1)


class ImagerFlag(enum.IntFlag):
    """Bits of :attr:`ImagerStatus.flags`."""

    CONFIGURED = 0x01
    ARMED = 0x02          # captures armed or one in progress
    HALTED = 0x04         # bulk IN endpoint halted
    HOLDING = 0x08        # capture held because the FIFO is full


@dataclass(frozen=True)
class ImagerStatus:
    """GET_STATUS answer of the imager (24 bytes, ``<BxHIIHHI4x``).

    Attributes
    ----------
    flags : int
        :class:`ImagerFlag` bits.
    armed : int
        Captures armed and not yet started.
    captured : int
        Frames captured since CONFIGURE (= the next sequence number).
    oldest_resendable : int
        Oldest sequence number RESEND can still serve.
    fifo_level, fifo_depth : int
        Frames waiting in the FIFO, and its capacity.
    holds : int
        Times capture was held because the FIFO was full (back-pressure).
    """

    flags: int
    armed: int
    captured: int
    oldest_resendable: int
    fifo_level: int
    fifo_depth: int
    holds: int

    FORMAT = "<BxHIIHHI4x"
    SIZE = struct.calcsize(FORMAT)

    def pack(self) -> bytes:
        """Return the wire bytes."""
        return struct.pack(self.FORMAT, self.flags, self.armed, self.captured,
                           self.oldest_resendable, self.fifo_level, self.fifo_depth,
                           self.holds)

    @classmethod
    def unpack(cls, data: bytes) -> "ImagerStatus":
        """Parse the wire bytes."""
        return cls(*_unpack_exact(cls, data))


class RelayFlag(enum.IntFlag):
    """Bits of :attr:`RelayStatus.flags`."""

    BUSY = 0x01
    AUTO_STEP = 0x02


@dataclass(frozen=True)
class RelayStatus:
    """GET_STATUS answer of the relay (20 bytes, ``<iiHBxiH2x``).

    Attributes
    ----------
    depth_nm : int
        Current focal depth in nm (signed).
    step_count : int
        Net increments moved since power-up or ZERO (signed).
    last_ack : int
        Sequence number of the last STEP completed (0: none).
    flags : int
        :class:`RelayFlag` bits.
    step_nm : int
        Step size in nm.
    interval_ms : int
        Interval between a STEP (or a completed capture, in auto-step mode)
        and the completed move.
    """

    depth_nm: int
    step_count: int
    last_ack: int
    flags: int
    step_nm: int
    interval_ms: int

    FORMAT = "<iiHBxiH2x"
    SIZE = struct.calcsize(FORMAT)

    @property
    def depth_um(self) -> float:
        """Current depth in µm."""
        return self.depth_nm / 1000.0

    @property
    def busy(self) -> bool:
        """True while a move is in progress."""
        return bool(self.flags & RelayFlag.BUSY)

    def pack(self) -> bytes:
        """Return the wire bytes."""
        return struct.pack(self.FORMAT, self.depth_nm, self.step_count, self.last_ack,
                           self.flags, self.step_nm, self.interval_ms)

    @classmethod
    def unpack(cls, data: bytes) -> "RelayStatus":
        """Parse the wire bytes."""
        return cls(*_unpack_exact(cls, data))


def _unpack_exact(cls, data) -> tuple:
    """struct.unpack of a fixed-size answer; a wrong length is a WireFormatError."""
    raw = bytes(data)
    if len(raw) != cls.SIZE:
        raise WireFormatError(f"{cls.__name__} is {cls.SIZE} bytes on the wire, got {len(raw)}")
    return struct.unpack(cls.FORMAT, raw)


# --------------------------------------------------------------------------
# Bulk frames
# --------------------------------------------------------------------------
FRAME_MAGIC = b"LSCF"
#: The newest frame header version (2: the channel count at offset 22).
HEADER_VERSION = 2
#: Header versions the driver reads (1: one channel, offset 22 reserved).
HEADER_VERSIONS = (1, 2)


class FrameFlag(enum.IntFlag):
    """Bits of :attr:`FrameHeader.flags`."""

    #: This frame was sent again in answer to RESEND.
    RESENT = 0x01
    #: Capture was held (FIFO full) just before this frame was captured.
    AFTER_HOLD = 0x02


def bytes_per_sample(bits: int) -> int:
    """Return the container size in bytes for `bits` (8 -> 1; 12, 16 -> 2)."""
    if bits == 8:
        return 1
    if bits in (12, 16):
        return 2
    raise ValueError(f"unsupported bits per sample {bits}; use 8, 12 or 16")


def dtype_for_bits(bits: int) -> np.dtype:
    """Return the little-endian numpy dtype of the samples for `bits`."""
    return np.dtype("u1") if bytes_per_sample(bits) == 1 else np.dtype("<u2")


def payload_size(width: int, height: int, bits: int, channels: int = 1) -> int:
    """Return the payload length in bytes of one ``width`` x ``height`` slice of
    ``channels`` planes."""
    return channels * width * height * bytes_per_sample(bits)


def payload_crc(payload) -> int:
    """Return the CRC-32 (zlib, as unsigned) of `payload` (a buffer)."""
    return zlib.crc32(payload) & 0xFFFFFFFF


@dataclass(frozen=True)
class FrameHeader:
    """Header of one bulk frame (64 bytes).

    Layout ``<4sHHIIHHBBHiIIQ16xI``: magic, header version, header size,
    sequence, flags, width, height, bits per sample, bytes per sample,
    channels (version 2; reserved, 0, in version 1), depth (nm, int32), payload
    length, payload CRC-32, timestamp (µs since CONFIGURE, uint64), 16 reserved
    bytes, header CRC-32 (of the 60 bytes before it).

    Attributes
    ----------
    sequence : int
        0 for the first frame after CONFIGURE, +1 per captured frame.
    flags : int
        :class:`FrameFlag` bits.
    width, height, bits, sample_bytes : int
        Geometry of the payload.
    depth_nm : int
        Focal depth at the start of the capture.
    payload_length : int
        Bytes of payload that follow.
    payload_crc : int
        CRC-32 of those bytes.
    timestamp_us : int
        Start of the capture, µs since CONFIGURE.
    channels : int
        Channel planes in the payload (version 2: 1..4; version 1: 1).
    version : int
        Header version: 1 (protocol 1) or 2 (protocol 2).
    """

    sequence: int
    flags: int
    width: int
    height: int
    bits: int
    sample_bytes: int
    depth_nm: int
    payload_length: int
    payload_crc: int
    timestamp_us: int
    channels: int = 1
    version: int = 1

    _BODY = "<4sHHIIHHBBHiIIQ16x"
    FORMAT = _BODY + "I"
    SIZE = struct.calcsize(FORMAT)
    _BODY_SIZE = struct.calcsize(_BODY)

    @property
    def depth_um(self) -> float:
        """Depth in µm."""
        return self.depth_nm / 1000.0

    def pack(self, *, magic: bytes = FRAME_MAGIC, version: int | None = None) -> bytes:
        """Return the 64 wire bytes, header CRC included.

        `version` defaults to :attr:`version`; version 1 writes 0 at offset 22 (and
        cannot say more than one channel), any other version :attr:`channels`.
        `magic` and `version` exist so that tests and the emulator can build
        wrong headers.
        """
        version = self.version if version is None else version
        if version == 1 and self.channels != 1:
            raise ValueError(f"a version-1 frame header carries one channel, not {self.channels}")
        body = struct.pack(self._BODY, magic, version, self.SIZE, self.sequence,
                           self.flags, self.width, self.height, self.bits,
                           self.sample_bytes, 0 if version == 1 else self.channels,
                           self.depth_nm, self.payload_length,
                           self.payload_crc, self.timestamp_us)
        return body + struct.pack("<I", payload_crc(body))

    @classmethod
    def unpack(cls, data) -> "FrameHeader":
        """Parse and check 64 wire bytes.

        Raises
        ------
        WireFormatError (a ValueError)
            Wrong length, magic, version (not 1 or 2), header size, header CRC,
            or (version 2) a channel count outside 1..4; the message says which.
        """
        data = bytes(data)
        if len(data) != cls.SIZE:
            raise WireFormatError(f"frame header is {len(data)} bytes, expected {cls.SIZE}")
        (magic, version, size, seq, flags, width, height, bits, sbytes, nchan,
         depth, plen, pcrc, ts, hcrc) = struct.unpack(cls.FORMAT, data)
        if magic != FRAME_MAGIC:
            raise WireFormatError(f"bad frame magic {magic!r}, expected {FRAME_MAGIC!r}")
        if version not in HEADER_VERSIONS:
            raise WireFormatError(f"frame header version {version}, this driver reads "
                                  f"{' and '.join(map(str, HEADER_VERSIONS))}")
        if size != cls.SIZE:
            raise WireFormatError(f"frame header claims size {size}, expected {cls.SIZE}")
        actual = payload_crc(data[:cls._BODY_SIZE])
        if hcrc != actual:
            raise WireFormatError(f"frame header CRC {hcrc:#010x} != computed {actual:#010x}")
        if version == 1:
            nchan = 1          # offset 22 is reserved in version 1
        elif not 1 <= nchan <= MAX_CHANNELS:
            raise WireFormatError(f"frame {seq} header claims {nchan} channels; a version-2 frame "
                                  f"carries 1..{MAX_CHANNELS}")
        return cls(seq, flags, width, height, bits, sbytes, depth, plen, pcrc, ts, nchan, version)



#: Bytes of a frame header (the first bulk transfer of a frame).
HEADER_SIZE = FrameHeader.SIZE
