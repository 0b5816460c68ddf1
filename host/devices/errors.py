"""Exceptions and fault records of the device drivers."""

from __future__ import annotations

import errno as _errno
import time
from dataclasses import dataclass, field

import usb.core

__all__ = [
    "DeviceError", "DeviceNotFoundError", "DeviceDisconnectedError", "ProtocolError",
    "FrameError", "CaptureTimeoutError", "RelayError", "FaultEvent", "FaultKind",
    "is_disconnect", "is_stall", "is_timeout",
]


class DeviceError(Exception):
    """Base of every error the drivers raise."""


class DeviceNotFoundError(DeviceError):
    """No device with the expected vendor/product id is on the bus."""


class DeviceDisconnectedError(DeviceError):
    """The device went away (USB ``ENODEV``); the session cannot go on."""


class ProtocolError(DeviceError):
    """The device answered something this driver does not understand."""


class WireFormatError(ProtocolError, ValueError):
    """Bytes on the wire that do not parse: a wrong length, magic, version or CRC (a
    ValueError as well, for callers that parse bytes outside a device session)."""


class FrameError(DeviceError):
    """A slice could not be received intact within the retry budget."""


class CaptureTimeoutError(FrameError):
    """No frame arrived within the capture deadline."""


class RelayError(DeviceError):
    """The relay did not complete (acknowledge) a step within its retries."""


class FaultKind:
    """Names used in :attr:`FaultEvent.kind` (and as :class:`~lscem.devices.
    emulator.Faults` fields where the emulator can inject them)."""

    TIMEOUT = "timeout"
    STALL = "stall"
    SHORT = "short"
    CRC = "crc"
    DUPLICATE = "duplicate"
    OUT_OF_ORDER = "out_of_order"
    HUGE_PAYLOAD = "huge_payload"
    BAD_HEADER = "bad_header"
    DISCONNECT = "disconnect"
    RELAY_NO_ACK = "relay_no_ack"
    SLOW_CONSUMER = "slow_consumer"


@dataclass(frozen=True)
class FaultEvent:
    """One fault seen (and usually recovered from) by a driver.

    Attributes
    ----------
    kind : str
        A :class:`FaultKind` name.
    sequence : int or None
        Frame sequence number (imager) or step sequence number (relay).
    action : str
        What the driver did, e.g. ``"re-requested"``, ``"discarded"``,
        ``"raised"``.
    detail : str
        Human-readable detail for the session report.
    time : float
        ``time.time()`` when it was recorded.
    """

    kind: str
    sequence: int | None
    action: str
    detail: str = ""
    time: float = field(default_factory=time.time)


def is_disconnect(exc: BaseException) -> bool:
    """True if `exc` is a USB error meaning the device is gone (ENODEV)."""
    return isinstance(exc, usb.core.USBError) and exc.errno == _errno.ENODEV


def is_stall(exc: BaseException) -> bool:
    """True if `exc` is a USB STALL (EPIPE)."""
    return isinstance(exc, usb.core.USBError) and exc.errno == _errno.EPIPE


def is_timeout(exc: BaseException) -> bool:
    """True if `exc` is a USB timeout."""
    return isinstance(exc, usb.core.USBTimeoutError) or (
        isinstance(exc, usb.core.USBError) and exc.errno == _errno.ETIMEDOUT)
