"""USB devices of the microscope: wire protocol, drivers and an emulator.

Public API::

    from lscem.devices import find_imager, find_relay, Frame, Faults, EmulatedBackend

    backend = EmulatedBackend(stack, cadence_s=0.0, step_um=2.0)   # or None: hardware
    imager, relay = find_imager(backend=backend), find_relay(backend=backend)
    imager.configure(width, height, bits=12)
    frame = imager.capture()        # validated Frame, in sequence order
    relay.step()                    # waits for the acknowledgement

See ``docs/usb-protocol.md`` for the protocol.
"""

from .emulator import EmulatedBackend, Faults, InjectedFault, WIRE_FAULTS
from .errors import (CaptureTimeoutError, DeviceDisconnectedError, DeviceError,
                     DeviceNotFoundError, FaultEvent, FaultKind, FrameError, ProtocolError,
                     RelayError)
from .imager import Frame, Imager, find_imager
from .relay import Relay, find_relay

__all__ = [
    "EmulatedBackend", "Faults", "InjectedFault", "WIRE_FAULTS",
    "CaptureTimeoutError", "DeviceDisconnectedError", "DeviceError", "DeviceNotFoundError",
    "FaultEvent", "FaultKind", "FrameError", "ProtocolError", "RelayError",
    "Frame", "Imager", "find_imager", "Relay", "find_relay",
]
