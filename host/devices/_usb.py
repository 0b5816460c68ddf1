"""Helpers shared by the imager and relay drivers (pyusb public API only)."""

from __future__ import annotations

import contextlib

import usb.core
import usb.util

from . import protocol as P
from .errors import DeviceDisconnectedError, DeviceNotFoundError, ProtocolError, is_disconnect

_EMULATOR_HINT = (
    "To run without hardware, pass the emulator as the backend:\n"
    "    from lscem.devices.emulator import EmulatedBackend\n"
    "    backend = EmulatedBackend(stack)        # stack: (z, y, x) uint8/uint16 array\n"
    "    imager = find_imager(backend=backend); relay = find_relay(backend=backend)")


def find_device(product_id: int, label: str, backend=None) -> usb.core.Device:
    """Find, configure and return the device ``VENDOR_ID:product_id``.

    Parameters
    ----------
    product_id : int
        :data:`~lscem.devices.protocol.IMAGER_PRODUCT_ID` or
        :data:`~lscem.devices.protocol.RELAY_PRODUCT_ID`.
    label : str
        Name used in messages ("imager", "relay").
    backend : usb.backend.IBackend, optional
        pyusb backend; None lets pyusb pick libusb.

    Raises
    ------
    DeviceNotFoundError
        No backend, or no such device; the message explains the emulator.
    """
    ident = f"{P.VENDOR_ID:04x}:{product_id:04x}"
    try:
        dev = usb.core.find(idVendor=P.VENDOR_ID, idProduct=product_id, backend=backend)
    except usb.core.NoBackendError:
        raise DeviceNotFoundError(
            f"no LSCEM {label} (USB {ident}) found: pyusb has no libusb backend here "
            f"(install libusb-1.0 or the 'libusb-package' wheel for real hardware).\n"
            f"{_EMULATOR_HINT}") from None
    if dev is None:
        raise DeviceNotFoundError(
            f"no LSCEM {label} (USB {ident}) found on the bus; check the cable, power and "
            f"permissions (udev rule for {ident}).\n{_EMULATOR_HINT}")
    with translate(label):
        dev.set_configuration()
    return dev


@contextlib.contextmanager
def translate(label: str):
    """Turn a USB ENODEV into :class:`DeviceDisconnectedError`."""
    try:
        yield
    except usb.core.USBError as exc:
        if is_disconnect(exc):
            raise DeviceDisconnectedError(
                f"LSCEM {label} disconnected ({exc}); reconnect it and start a new "
                f"session") from exc
        raise


def vendor_in(dev, label, request, length, w_value=0, w_index=0, timeout_ms=1000, *,
              exact: bool = True) -> bytes:
    """Vendor IN request; return exactly `length` bytes (``exact=False``: at most `length`,
    a device may answer short) or raise ProtocolError."""
    with translate(label):
        data = dev.ctrl_transfer(P.REQ_IN, int(request), w_value, w_index, length, timeout_ms)
    data = bytes(data)
    if len(data) > length or (exact and len(data) != length):
        raise ProtocolError(f"{label} answered request {int(request):#04x} with "
                            f"{len(data)} bytes, expected {length}")
    return data


def vendor_out(dev, label, request, w_value=0, w_index=0, data=b"", timeout_ms=1000) -> None:
    """Vendor OUT request (STALLs propagate as ``usb.core.USBError``)."""
    with translate(label):
        dev.ctrl_transfer(P.REQ_OUT, int(request), w_value, w_index, data, timeout_ms)


def read_info(dev, label, kind: P.DeviceKind, request) -> P.DeviceInfo:
    """GET_INFO, checking magic, protocol version (1 or 2), the answer's length for that
    version and, for a protocol-2 imager, its channel count (1..4).

    Asks for the protocol-2 length; a protocol-1 device answers 16 bytes."""
    data = vendor_in(dev, label, request, P.DeviceInfo.SIZE_V2, exact=False)
    info = P.DeviceInfo.unpack(data)
    if info.magic != P.INFO_MAGIC or info.kind != kind:
        raise ProtocolError(f"device {dev.idVendor:04x}:{dev.idProduct:04x} is not an LSCEM "
                            f"{label} (info magic {info.magic!r}, kind {info.kind}); the "
                            f"pid.codes test ids may be shared with another device")
    speaks = " and ".join(map(str, P.PROTOCOL_VERSIONS))
    if info.protocol_version not in P.PROTOCOL_VERSIONS:
        raise ProtocolError(f"{label} speaks protocol {info.protocol_version}, this driver "
                            f"speaks {speaks}")
    want = P.DeviceInfo.SIZE if info.protocol_version == 1 else P.DeviceInfo.SIZE_V2
    if len(data) != want:
        raise ProtocolError(f"{label} says protocol {info.protocol_version} but answered GET_INFO "
                            f"with {len(data)} bytes; protocol {info.protocol_version} has {want}")
    if kind == P.DeviceKind.IMAGER and not 1 <= info.max_channels <= P.MAX_CHANNELS:
        raise ProtocolError(f"{label} reports {info.max_channels} channels per slice; protocol "
                            f"{info.protocol_version} allows 1..{P.MAX_CHANNELS}")
    return info


def dispose(dev) -> None:
    """Release pyusb's resources for `dev` (never raises on a gone device)."""
    with contextlib.suppress(usb.core.USBError):
        usb.util.dispose_resources(dev)
