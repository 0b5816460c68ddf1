"""Driver of the LSCEM relay switchbox (focal depth stepping).

:meth:`Relay.step` sends STEP with a fresh 16-bit sequence number and polls
GET_STATUS until the relay acknowledges that number (and is no longer busy).
Without an acknowledgement within ``interval + ack_margin_s`` it re-sends the
same STEP; the relay treats a repeat of the last acknowledged number as a
no-op, so a retry never steps twice.  After `max_retries` re-sends it raises
:class:`~lscem.devices.errors.RelayError`.
"""

from __future__ import annotations

import time

import usb.core

from . import _usb
from . import protocol as P
from .errors import DeviceError, FaultEvent, FaultKind, ProtocolError, RelayError, is_stall

__all__ = ["Relay", "find_relay"]

LABEL = "relay"


class Relay:
    """Driver for the relay on a configured ``usb.core.Device``.

    Parameters
    ----------
    device : usb.core.Device
        The relay, e.g. from :func:`find_relay`.
    ack_margin_s : float, optional
        Time allowed beyond the relay's interval for the acknowledgement.
    poll_s : float, optional
        Status polling period while waiting.
    max_retries : int, optional
        Re-sends of an unacknowledged STEP before :class:`RelayError`.
    """

    def __init__(self, device: usb.core.Device, *, ack_margin_s: float = 0.5,
                 poll_s: float = 0.005, max_retries: int = 3):
        self.device = device
        self.ack_margin_s = float(ack_margin_s)
        self.poll_s = float(poll_s)
        self.max_retries = int(max_retries)
        self.info = _usb.read_info(device, LABEL, P.DeviceKind.RELAY, P.RelayRequest.GET_INFO)
        #: Faults met so far (recovered or not), for the session report.
        self.fault_events: list[FaultEvent] = []
        self._seq = self.status().last_ack

    def close(self) -> None:
        """Release the USB resources."""
        _usb.dispose(self.device)

    def __enter__(self) -> "Relay":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # commands ------------------------------------------------------------------
    def status(self) -> P.RelayStatus:
        """Read GET_STATUS (depth, step count, busy, last acknowledged step)."""
        return P.RelayStatus.unpack(_usb.vendor_in(self.device, LABEL,
                                                   P.RelayRequest.GET_STATUS,
                                                   P.RelayStatus.SIZE))

    def set_interval(self, interval_ms: int) -> None:
        """Set the interval between a step command (or capture) and the move, ms."""
        if not 0 <= interval_ms <= 0xFFFF:
            raise ValueError("interval_ms must be in 0..65535")
        self._out(P.RelayRequest.SET_INTERVAL, int(interval_ms))

    def set_step_size(self, step_um: float) -> None:
        """Set the increment in µm (sent as integer nm)."""
        step_nm = int(round(step_um * 1000))
        if not 0 < step_nm < 1 << 31:
            raise ValueError(f"step size {step_um} µm out of range")
        self._out(P.RelayRequest.SET_STEP_SIZE, data=step_nm.to_bytes(4, "little"))

    def set_auto_step(self, enabled: bool) -> None:
        """Arm (or disarm) one step one interval after every completed capture."""
        self._out(P.RelayRequest.SET_AUTO_STEP, int(bool(enabled)))

    def zero(self) -> None:
        """Make the current position depth 0, step count 0."""
        self._out(P.RelayRequest.ZERO)

    def step(self, n: int = 1) -> P.RelayStatus:
        """Move by `n` increments and wait for the acknowledgement.

        Returns
        -------
        RelayStatus
            The status that acknowledged the step.

        Raises
        ------
        RelayError
            No acknowledgement after `max_retries` re-sends, or the relay
            moved by a different number of increments.
        DeviceDisconnectedError
            The relay left the bus.
        """
        if n == 0 or not -0x8000 <= n <= 0x7FFF:
            raise ValueError("n must be a non-zero signed 16-bit count")
        before = self._wait_idle()
        self._seq = P.next_step_seq(max(self._seq, before.last_ack))
        seq = self._seq
        wait_s = before.interval_ms / 1000.0 + self.ack_margin_s
        for attempt in range(self.max_retries + 1):
            try:
                self._out(P.RelayRequest.STEP, n & 0xFFFF, seq, raw=True)
            except usb.core.USBError as exc:
                if not is_stall(exc):
                    raise DeviceError(f"relay USB error on step {seq}: {exc}") from exc
                self._event(FaultKind.RELAY_NO_ACK, seq, "re-sent", f"STEP refused: {exc}")
                self._wait_idle()
                continue
            st = self._wait_ack(seq, wait_s)
            if st is not None:
                auto = st.flags & P.RelayFlag.AUTO_STEP
                if not auto and st.step_count != before.step_count + n:
                    raise RelayError(f"relay acknowledged step {seq} of {n} increments but "
                                     f"moved {st.step_count - before.step_count}")
                return st
            last = attempt == self.max_retries
            self._event(FaultKind.RELAY_NO_ACK, seq, "raised" if last else "re-sent",
                        f"no acknowledgement within {wait_s:.3f} s")
        st = self.status()
        raise RelayError(f"relay did not acknowledge step {seq} ({n} increments) after "
                         f"{self.max_retries + 1} attempts of {wait_s:.3f} s; depth is "
                         f"{st.depth_um} µm, last acknowledged step {st.last_ack}")

    # internals -----------------------------------------------------------------
    def _out(self, request, w_value=0, w_index=0, data=b"", raw=False) -> None:
        try:
            _usb.vendor_out(self.device, LABEL, request, w_value, w_index, data)
        except usb.core.USBError as exc:
            if raw or not is_stall(exc):
                raise
            raise ProtocolError(f"relay refused {request.name}: {exc}") from exc

    def _event(self, kind, seq, action, detail="") -> None:
        self.fault_events.append(FaultEvent(kind, seq, action, detail))

    def _wait_ack(self, seq: int, wait_s: float) -> P.RelayStatus | None:
        deadline = time.monotonic() + wait_s
        while True:
            st = self.status()
            if st.last_ack == seq and not st.busy:
                return st
            if time.monotonic() >= deadline:
                return None
            time.sleep(self.poll_s)

    def _wait_idle(self) -> P.RelayStatus:
        st = self.status()
        deadline = time.monotonic() + st.interval_ms / 1000.0 + self.ack_margin_s
        while st.busy:
            if time.monotonic() >= deadline:
                raise RelayError(f"relay still busy after {st.interval_ms} ms + "
                                 f"{self.ack_margin_s} s")
            time.sleep(self.poll_s)
            st = self.status()
        return st


def find_relay(backend=None, **options) -> Relay:
    """Find the relay by VID/PID and return its driver.

    Parameters
    ----------
    backend : usb.backend.IBackend, optional
        E.g. an :class:`~lscem.devices.emulator.EmulatedBackend`; None uses
        libusb (real hardware).
    **options
        Passed to :class:`Relay`.

    Raises
    ------
    DeviceNotFoundError
        No relay (the message says how to use the emulator instead).
    """
    return Relay(_usb.find_device(P.RELAY_PRODUCT_ID, LABEL, backend), **options)
