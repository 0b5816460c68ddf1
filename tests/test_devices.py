"""Tests of lscem.devices: protocol, emulated pyusb backend, imager and relay drivers.

Every session test compares the returned slices with the *original* stack (not with
anything the code produced), and every fault test checks that the emulator really
injected the fault it was asked for.
"""

from __future__ import annotations

import array
import errno
import time
import tracemalloc

import numpy as np
import pytest
import usb.core
import usb.util

from lscem.devices import (CaptureTimeoutError, DeviceDisconnectedError, DeviceError,
                           DeviceNotFoundError, EmulatedBackend, Faults, FrameError,
                           RelayError, WIRE_FAULTS, find_imager, find_relay)
from lscem.devices import protocol as P

STEP_UM = 2.5
STEP_NM = 2500


def make_stack(n=8, h=48, w=64, bits=12, seed=0):
    """A random stack with distinct slices (so a wrong slice cannot pass)."""
    rng = np.random.default_rng(seed)
    if bits == 8:
        return rng.integers(0, 256, (n, h, w), dtype=np.uint8)
    return rng.integers(0, 1 << bits, (n, h, w), dtype=np.uint16)


def open_session(stack, *, bits=12, faults=None, imager_opts=None, relay_opts=None, **kw):
    kw.setdefault("step_um", STEP_UM)
    backend = EmulatedBackend(stack, faults=faults, **kw)
    imager = find_imager(backend=backend, **({"timeout_ms": 200} | (imager_opts or {})))
    relay = find_relay(backend=backend, **({"ack_margin_s": 0.05, "poll_s": 0.001}
                                           | (relay_opts or {})))
    imager.configure(stack.shape[2], stack.shape[1], bits)
    return backend, imager, relay


def host_paced(imager, relay, n):
    """Capture a slice, step the relay, n times; return frames and relay depths."""
    frames, depths = [], []
    for _ in range(n):
        depths.append(relay.status().depth_nm)
        frames.append(imager.capture())
        relay.step()
    return frames, depths


def streamed(imager, relay, n):
    """Auto-step mode: the relay steps after each capture; read n frames."""
    relay.set_auto_step(True)
    imager.start(n)
    return [imager.capture() for _ in range(n)]


def assert_stack(frames, stack, n=None):
    n = len(stack) if n is None else n
    assert [f.sequence for f in frames] == list(range(n))
    for k, f in enumerate(frames):
        assert f.data.dtype == stack.dtype
        assert f.data.shape == stack.shape[1:]
        np.testing.assert_array_equal(f.data, stack[k], err_msg=f"slice {k}")
        assert f.depth_nm == k * STEP_NM
        assert f.depth_um == pytest.approx(k * STEP_UM)


# --------------------------------------------------------------------------
# protocol
# --------------------------------------------------------------------------
def test_struct_sizes():
    assert P.FrameHeader.SIZE == 64
    assert P.DeviceInfo.SIZE == 16 and P.ImagerConfig.SIZE == 8
    assert P.ImagerStatus.SIZE == 24 and P.RelayStatus.SIZE == 20


def test_header_roundtrip_and_rejections():
    h = P.FrameHeader(7, 1, 64, 48, 12, 2, -1500, 6144, 0xDEADBEEF, 123456789)
    raw = h.pack()
    assert len(raw) == 64 and raw[:4] == b"LSCF"
    assert P.FrameHeader.unpack(raw) == h
    with pytest.raises(ValueError, match="magic"):
        P.FrameHeader.unpack(h.pack(magic=b"XXXX"))
    with pytest.raises(ValueError, match="version"):
        P.FrameHeader.unpack(h.pack(version=9))
    corrupt = bytearray(raw)
    corrupt[8] ^= 1
    with pytest.raises(ValueError, match="CRC"):
        P.FrameHeader.unpack(bytes(corrupt))
    with pytest.raises(ValueError, match="bytes"):
        P.FrameHeader.unpack(raw[:60])


def test_u32_split_and_step_seq():
    assert P.join_u32(*P.split_u32(0x12345678)) == 0x12345678
    assert P.next_step_seq(0xFFFF) == 1 and P.next_step_seq(0) == 1


# --------------------------------------------------------------------------
# plain pyusb against the emulator
# --------------------------------------------------------------------------
def test_pyusb_api_against_emulator():
    stack = make_stack(n=3)
    backend = EmulatedBackend(stack, step_um=STEP_UM)
    found = list(usb.core.find(find_all=True, idVendor=P.VENDOR_ID, backend=backend))
    assert sorted(d.idProduct for d in found) == [P.IMAGER_PRODUCT_ID, P.RELAY_PRODUCT_ID]
    dev = usb.core.find(idVendor=P.VENDOR_ID, idProduct=P.IMAGER_PRODUCT_ID,
                        backend=backend)
    dev.set_configuration()
    assert dev.manufacturer.startswith("LSCEM")
    assert "imager" in dev.product
    assert dev.serial_number == "EMU-IMAGER-0001"
    assert dev.langids == (0x0409,)
    intf = dev.get_active_configuration()[(0, 0)]
    ep = usb.util.find_descriptor(intf, bEndpointAddress=P.BULK_IN_EP)
    assert usb.util.endpoint_direction(ep.bEndpointAddress) == usb.util.ENDPOINT_IN
    assert usb.util.endpoint_type(ep.bmAttributes) == usb.util.ENDPOINT_TYPE_BULK

    info = P.DeviceInfo.unpack(dev.ctrl_transfer(P.REQ_IN, P.ImagerRequest.GET_INFO, 0, 0,
                                                 P.DeviceInfo.SIZE))
    assert (info.magic, info.kind, info.max_width, info.max_height) == (
        b"LSCE", P.DeviceKind.IMAGER, 64, 48)
    cfg = P.ImagerConfig(64, 48, 12).pack()
    assert dev.ctrl_transfer(P.REQ_OUT, P.ImagerRequest.CONFIGURE, 0, 0, cfg) == len(cfg)
    assert dev.ctrl_transfer(P.REQ_OUT, P.ImagerRequest.CAPTURE, 1, 0) == 0

    header = P.FrameHeader.unpack(dev.read(P.BULK_IN_EP, 512, 100))
    assert (header.sequence, header.width, header.height, header.bits) == (0, 64, 48, 12)
    assert header.payload_length == stack[0].nbytes
    payload = dev.read(P.BULK_IN_EP, 1 << 16, 100)
    assert len(payload) == header.payload_length
    assert P.payload_crc(payload) == header.payload_crc
    np.testing.assert_array_equal(np.frombuffer(payload, "<u2").reshape(48, 64), stack[0])
    # into a caller's buffer, as the PLATFORM-NOTES say: byte count returned
    dev.ctrl_transfer(P.REQ_OUT, P.ImagerRequest.RESEND, 0, 0)
    buf = array.array("B", bytes(512))
    assert dev.read(P.BULK_IN_EP, buf, 100) == 64
    assert P.FrameHeader.unpack(buf[:64]).flags & P.FrameFlag.RESENT

    assert bytes(dev.read(P.BULK_IN_EP, 1 << 16, 100)) == bytes(payload)
    with pytest.raises(usb.core.USBTimeoutError):    # nothing left, nothing armed
        dev.read(P.BULK_IN_EP, 512, 10)
    with pytest.raises(usb.core.USBError) as stall:   # unknown request: EP0 STALL
        dev.ctrl_transfer(P.REQ_OUT, 0x7F, 0, 0)
    assert stall.value.errno == errno.EPIPE
    bad_bits = P.ImagerConfig(64, 48, 8).pack()       # uint16 sensor
    with pytest.raises(usb.core.USBError):
        dev.ctrl_transfer(P.REQ_OUT, P.ImagerRequest.CONFIGURE, 0, 0, bad_bits)
    usb.util.dispose_resources(dev)

    relay = usb.core.find(idVendor=P.VENDOR_ID, idProduct=P.RELAY_PRODUCT_ID,
                          backend=backend)
    relay.set_configuration()
    assert "relay" in relay.product
    relay.ctrl_transfer(P.REQ_OUT, P.RelayRequest.STEP, 3, 1)
    st = P.RelayStatus.unpack(relay.ctrl_transfer(P.REQ_IN, P.RelayRequest.GET_STATUS, 0, 0,
                                                  P.RelayStatus.SIZE))
    assert (st.depth_nm, st.step_count, st.last_ack, st.busy) == (3 * STEP_NM, 3, 1, False)
    relay.ctrl_transfer(P.REQ_OUT, P.RelayRequest.STEP, 3, 1)    # same seq: no-op
    st = P.RelayStatus.unpack(relay.ctrl_transfer(P.REQ_IN, P.RelayRequest.GET_STATUS, 0, 0,
                                                  P.RelayStatus.SIZE))
    assert st.step_count == 3


def test_no_device_gives_clear_error():
    backend = EmulatedBackend(make_stack(n=1))
    backend.unplug(backend.imager)
    with pytest.raises(DeviceNotFoundError, match="(?s)no LSCEM imager.*EmulatedBackend"):
        find_imager(backend=backend)
    find_relay(backend=backend)                       # the relay is still there
    with pytest.raises(DeviceNotFoundError, match="(?s)no LSCEM relay.*EmulatedBackend"):
        find_relay(backend=None)                      # no libusb / no hardware here


# --------------------------------------------------------------------------
# fault-free sessions
# --------------------------------------------------------------------------
@pytest.mark.parametrize("bits", [8, 12, 16])
def test_host_paced_session_is_bit_exact(bits):
    stack = make_stack(n=10, bits=bits, seed=bits)
    backend, imager, relay = open_session(stack, bits=bits, cadence_s=0.002,
                                          relay_interval_ms=1)
    t0 = time.monotonic()
    frames, depths = host_paced(imager, relay, len(stack))
    assert_stack(frames, stack)
    assert [f.depth_nm for f in frames] == depths
    assert relay.status().depth_nm == len(stack) * STEP_NM
    stamps = np.diff([f.timestamp for f in frames])
    assert np.all(stamps >= 0.002 + 0.001 - 1e-4)     # cadence + relay interval
    assert time.monotonic() - t0 >= len(stack) * 0.003
    assert imager.fault_events == [] and relay.fault_events == []
    assert backend.injected == []


def test_streamed_session_is_bit_exact():
    stack = make_stack(n=12)
    backend, imager, relay = open_session(stack, fifo_depth=16, relay_interval_ms=1)
    assert_stack(streamed(imager, relay, len(stack)), stack)
    assert imager.fault_events == [] and backend.injected == []


@pytest.mark.parametrize("chunk", [512, 4096, 1 << 20])
def test_chunked_payload_reads_and_zero_length_packets(chunk):
    # 6144-byte payloads: a multiple of 512, so each ends with a zero-length
    # packet that a read of exactly the remaining bytes does not absorb
    stack = make_stack(n=4)
    _, imager, relay = open_session(stack, imager_opts={"chunk_bytes": chunk})
    frames, _ = host_paced(imager, relay, len(stack))
    assert_stack(frames, stack)
    assert imager.fault_events == []


def test_slices_beyond_the_stack_are_blank_not_repeated():
    stack = make_stack(n=2)
    _, imager, relay = open_session(stack)
    frames, _ = host_paced(imager, relay, 3)
    assert_stack(frames[:2], stack)
    assert not frames[2].data.any()


# --------------------------------------------------------------------------
# faults the driver recovers from
# --------------------------------------------------------------------------
# what the driver records for each injected kind (host-paced sees a held-back
# frame as a timeout, then the late original arrives after its re-request: it is
# discarded and recorded as delivered out of order)
RECORDED = {
    ("host", "out_of_order"): {"timeout", "out_of_order"},
}


@pytest.mark.parametrize("mode", ["host", "stream"])
@pytest.mark.parametrize("kind", WIRE_FAULTS)
def test_wire_fault_is_recovered(kind, mode):
    stack = make_stack(n=8, seed=3)
    faults = Faults(**{kind: {0, 3}})
    backend, imager, relay = open_session(stack, faults=faults, fifo_depth=16,
                                          imager_opts={"timeout_ms": 30})
    if mode == "host":
        frames, _ = host_paced(imager, relay, len(stack))
    else:
        frames = streamed(imager, relay, len(stack))
    assert_stack(frames, stack)
    assert [(f.kind, f.number) for f in backend.injected] == [(kind, 0), (kind, 3)]
    recorded = {e.kind for e in imager.fault_events}
    assert recorded == RECORDED.get((mode, kind), {kind})
    assert {e.sequence for e in imager.fault_events} == {0, 3}
    assert all(e.action in ("re-requested", "discarded", "reordered")
               for e in imager.fault_events)


def test_random_faults_stream_is_bit_exact():
    stack = make_stack(n=30, h=32, w=32, seed=5)
    faults = Faults(rates={k: 0.06 for k in WIRE_FAULTS}, seed=11)
    backend, imager, relay = open_session(stack, faults=faults, fifo_depth=64,
                                          imager_opts={"timeout_ms": 20, "max_retries": 8})
    assert_stack(streamed(imager, relay, len(stack)), stack)
    assert len(backend.injected) >= 5
    assert imager.fault_events


def test_stall_without_clear_halt_support_recovers_by_resend(monkeypatch):
    stack = make_stack(n=4)
    backend, imager, relay = open_session(stack, faults=Faults(stall={1}))

    def no_clear_halt(handle, ep):
        raise NotImplementedError("clear_halt")
    monkeypatch.setattr(backend, "clear_halt", no_clear_halt)
    frames, _ = host_paced(imager, relay, 4)
    assert_stack(frames, stack)
    assert [e.kind for e in imager.fault_events] == ["stall"]


def test_slow_consumer_back_pressure_loses_nothing():
    stack = make_stack(n=6)
    backend, imager, relay = open_session(stack, fifo_depth=2)
    relay.set_auto_step(True)
    imager.start(len(stack))
    time.sleep(0.02)                                  # the host does not read
    st = imager.status()
    assert st.fifo_level == 2 and st.captured == 2
    assert st.flags & P.ImagerFlag.HOLDING and st.holds == 1
    assert relay.status().step_count == 2             # no capture, no step
    frames = [imager.capture() for _ in range(len(stack))]
    assert_stack(frames, stack)
    events = [e for e in imager.fault_events if e.kind == "slow_consumer"]
    assert events and events[0].sequence == 2
    assert imager.status().holds >= 1


def test_relay_missing_ack_is_retried_without_double_step():
    stack = make_stack(n=5)
    backend, imager, relay = open_session(stack, faults=Faults(relay_no_ack={1, 3}),
                                          relay_interval_ms=2)
    frames, depths = host_paced(imager, relay, len(stack))
    assert_stack(frames, stack)
    assert relay.status().step_count == len(stack)
    assert [(e.kind, e.action) for e in relay.fault_events] == [
        ("relay_no_ack", "re-sent")] * 2
    assert [f.number for f in backend.injected] == [1, 3]


# --------------------------------------------------------------------------
# faults that cannot be recovered: clear errors, never a bad slice
# --------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["crc", "short", "stall", "timeout"])
def test_persistent_fault_raises_after_bounded_retries(kind):
    stack = make_stack(n=4)
    backend, imager, relay = open_session(stack, faults=Faults(**{kind: {2}}, repeat=100),
                                          imager_opts={"max_retries": 3, "timeout_ms": 20})
    frames, _ = host_paced(imager, relay, 2)
    assert_stack(frames, stack, n=2)
    with pytest.raises(FrameError, match=f"frame 2: {kind}.*3 re-requests"):
        imager.capture()
    assert sum(1 for f in backend.injected if f.kind == kind) == 4
    assert imager.fault_events[-1].action == "raised"


def test_huge_payload_is_rejected_before_allocation():
    stack = make_stack(n=3)
    backend, imager, relay = open_session(stack, faults=Faults(huge_payload={1}, repeat=100),
                                          imager_opts={"max_retries": 2})
    imager.capture()
    relay.step()
    tracemalloc.start()
    try:
        with pytest.raises(FrameError, match="claims a 4294967040-byte payload.*not "
                                             "allocated"):
            imager.capture()
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 4 << 20
    assert [e.kind for e in imager.fault_events] == ["huge_payload"] * 3


def test_frame_no_longer_resendable_raises():
    # frame 0 comes after frame 1 and is lost; with a resend ring of one sent
    # frame, frame 1's transfer pushed frame 0 out of it
    stack = make_stack(n=4)
    backend, imager, relay = open_session(stack, faults=Faults(out_of_order={0}, timeout={0}),
                                          fifo_depth=16, resend_depth=1)
    imager.start(len(stack))
    with pytest.raises(FrameError, match="frame 0.*no longer resend"):
        imager.capture()
    assert imager.fault_events[-1].action == "raised"


def test_imager_disconnect_mid_session():
    stack = make_stack(n=6)
    backend, imager, relay = open_session(stack, faults=Faults(disconnect=3))
    frames, _ = host_paced(imager, relay, 3)
    assert_stack(frames, stack, n=3)
    with pytest.raises(DeviceDisconnectedError, match="imager disconnected"):
        imager.capture()
    with pytest.raises(DeviceDisconnectedError):
        imager.status()
    with pytest.raises(DeviceNotFoundError):
        find_imager(backend=backend)
    relay.step()                               # the relay is unaffected


def test_relay_disconnect_and_unplug():
    stack = make_stack(n=3)
    backend, imager, relay = open_session(stack, faults=Faults(relay_disconnect=1))
    relay.step()
    with pytest.raises(DeviceDisconnectedError, match="relay disconnected"):
        relay.step()
    backend2, imager2, _ = open_session(stack)
    backend2.unplug(backend2.imager)
    with pytest.raises(DeviceDisconnectedError):
        imager2.capture()


def test_relay_that_never_acks_raises():
    stack = make_stack(n=3)
    backend, imager, relay = open_session(stack, faults=Faults(relay_no_ack={0}, repeat=100),
                                          relay_opts={"max_retries": 2})
    with pytest.raises(RelayError, match="did not acknowledge step 1.*3 attempts"):
        relay.step()
    st = relay.status()
    assert st.depth_nm == 0 and st.step_count == 0
    assert [e.action for e in relay.fault_events] == ["re-sent", "re-sent", "raised"]


def test_capture_timeout_when_nothing_arrives():
    stack = make_stack(n=2)
    backend, imager, relay = open_session(stack, relay_interval_ms=60000,
                                          imager_opts={"timeout_ms": 10, "max_wait_s": 0.05})
    relay.set_auto_step(True)                  # the relay will be busy for a minute
    imager.capture()
    with pytest.raises(CaptureTimeoutError, match="not captured within"):
        imager.capture()


# --------------------------------------------------------------------------
# driver API checks
# --------------------------------------------------------------------------
def test_configure_validation_and_relay_settings():
    stack = make_stack(n=2)
    backend, imager, relay = open_session(stack)
    with pytest.raises(ValueError, match="bits"):
        imager.configure(64, 48, 10)
    with pytest.raises(ValueError, match="outside"):
        imager.configure(65, 48, 12)
    with pytest.raises(DeviceError, match="refused"):
        imager.configure(64, 48, 8)             # uint16 sensor
    imager.configure(32, 16, 12)                # a crop of the sensor
    assert np.array_equal(imager.capture().data, stack[0, :16, :32])
    relay.set_interval(7)
    relay.set_step_size(0.5)
    st = relay.status()
    assert (st.interval_ms, st.step_nm) == (7, 500)
    relay.step(-2)
    assert relay.status().depth_nm == -1000
    relay.zero()
    assert relay.status().depth_nm == 0
    with pytest.raises(ValueError):
        relay.step(0)
    imager.close()
    relay.close()
