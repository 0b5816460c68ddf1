"""Protocol 2 (issue 13): C = 1..4 channels per slice, and interop with protocol-1 devices.

Every session compares the returned planes with the original (c, z, y, x) stack; every
lie of the device is injected by the emulator's ``misreport`` and must end in an error
that says what was wrong.
"""

from __future__ import annotations

import struct

import numpy as np
import pytest
import usb.core

from lscem.devices import EmulatedBackend, Faults, FrameError, ProtocolError, find_imager, find_relay
from lscem.devices import protocol as P

from test_devices import STEP_NM, STEP_UM, host_paced, make_stack, streamed


def make_cstack(c=3, n=5, h=16, w=24, bits=12, seed=1):
    return np.stack([make_stack(n, h, w, bits, seed=seed + k) for k in range(c)])


def session(stack, *, channels=None, bits=12, **kw):
    kw.setdefault("step_um", STEP_UM)
    backend = EmulatedBackend(stack, **kw)
    imager = find_imager(backend=backend, timeout_ms=200, max_retries=2)
    relay = find_relay(backend=backend, ack_margin_s=0.05, poll_s=0.001)
    nc = stack.shape[0] if stack.ndim == 4 else 1
    imager.configure(stack.shape[-1], stack.shape[-2], bits, channels=channels or nc)
    return backend, imager, relay


# --------------------------------------------------------------------------- wire formats
def test_sizes_and_v1_bytes_unchanged():
    assert P.PROTOCOL_VERSION == 2 and P.PROTOCOL_VERSIONS == (1, 2) and P.MAX_CHANNELS == 4
    assert P.DeviceInfo.SIZE == 16 and P.DeviceInfo.SIZE_V2 == 20
    assert P.ImagerConfig.SIZE == 8 and P.FrameHeader.SIZE == 64
    # a one-channel configuration is the version-1 bytes: byte 5 stays 0
    assert P.ImagerConfig(64, 48, 12).pack() == struct.pack("<HHB3x", 64, 48, 12)
    assert P.ImagerConfig(64, 48, 12, 3).pack() == struct.pack("<HHBB2x", 64, 48, 12, 3)
    assert P.ImagerConfig.unpack(struct.pack("<HHB3x", 64, 48, 12)).channels == 1
    # a version-1 header: offset 22 is 0, as before
    h = P.FrameHeader(7, 0, 64, 48, 12, 2, 1500, 6144, 0x1234, 99)
    raw = h.pack()
    assert struct.unpack_from("<HH", raw, 4)[0] == 1 and struct.unpack_from("<H", raw, 22)[0] == 0
    v1_info = P.DeviceInfo(P.INFO_MAGIC, 1, P.DeviceKind.IMAGER, 0x0100, 64, 48, 4)
    assert len(v1_info.pack()) == 16 and P.DeviceInfo.unpack(v1_info.pack()) == v1_info


def test_v2_header_round_trip_and_channel_field():
    h = P.FrameHeader(3, 0, 16, 8, 12, 2, 0, 3 * 256, 0xABCD, 5, channels=3, version=2)
    raw = h.pack()
    # the channel count at offset 22 (independently of the code: the layout says so)
    assert struct.unpack_from("<H", raw, 4)[0] == 2 and struct.unpack_from("<H", raw, 22)[0] == 3
    assert P.FrameHeader.unpack(raw) == h
    with pytest.raises(ValueError, match="version-1 frame header carries one channel"):
        h.pack(version=1)
    for bad in (0, 5, 300):
        lie = bytearray(raw)
        struct.pack_into("<H", lie, 22, bad)
        struct.pack_into("<I", lie, 60, P.payload_crc(bytes(lie[:60])))
        with pytest.raises(ValueError, match=f"claims {bad} channels.*1..4"):
            P.FrameHeader.unpack(bytes(lie))
    with pytest.raises(ValueError, match="version 3, this driver reads 1 and 2"):
        P.FrameHeader.unpack(h.pack(version=3))


def test_device_info_v2():
    info = P.DeviceInfo(P.INFO_MAGIC, 2, P.DeviceKind.IMAGER, 0x0200, 64, 48, 4, 3)
    raw = info.pack()
    assert len(raw) == 20 and raw[16] == 3 and raw[17:] == b"\0\0\0"
    assert P.DeviceInfo.unpack(raw) == info
    with pytest.raises(ValueError, match="16 bytes .protocol 1. or 20 .protocol 2.*got 18"):
        P.DeviceInfo.unpack(raw[:18])


# --------------------------------------------------------------------------- sessions
@pytest.mark.parametrize("nc", [1, 2, 3, 4])
def test_v2_device_sends_c_planes_host_paced(nc):
    stack = make_cstack(nc)
    backend, im, rl = session(stack)
    assert im.info.protocol_version == 2 and im.max_channels == nc
    frames, depths = host_paced(im, rl, stack.shape[1])
    for k, f in enumerate(frames):
        assert f.sequence == k and f.depth_nm == k * STEP_NM
        want = stack[:, k] if nc > 1 else stack[0, k]
        assert f.data.shape == want.shape and f.channels == nc
        np.testing.assert_array_equal(f.data, want)


def test_v2_streamed_with_faults_recovers_whole_frames():
    stack = make_cstack(3, n=6)
    faults = Faults(crc={1}, short={2}, stall={3}, huge_payload={4})
    backend, im, rl = session(stack, faults=faults)
    frames = streamed(im, rl, 6)
    assert {"crc", "short", "stall", "huge_payload"} <= set(backend.injected_kinds())
    for k, f in enumerate(frames):
        np.testing.assert_array_equal(f.data, stack[:, k])


def test_v2_device_configured_for_fewer_channels_sends_the_first():
    stack = make_cstack(4, n=3)
    backend, im, rl = session(stack, channels=2)
    frames, _ = host_paced(im, rl, 3)
    for k, f in enumerate(frames):
        np.testing.assert_array_equal(f.data, stack[:2, k])
    im.configure(24, 16, 12, channels=1)
    f = im.capture()
    assert f.data.shape == (16, 24)


def test_v1_device_is_a_one_channel_device():
    stack = make_stack(n=3, h=16, w=24)
    backend, im, rl = session(stack)
    assert im.info.protocol_version == 1 and im.max_channels == 1
    assert rl.info.protocol_version == 1
    frames, _ = host_paced(im, rl, 3)
    for k, f in enumerate(frames):
        assert f.channels == 1
        np.testing.assert_array_equal(f.data, stack[k])
    with pytest.raises(ValueError, match=r"protocol 1\) sends 1 channel\(s\) per slice; 2 asked"):
        im.configure(24, 16, 12, channels=2)
    with pytest.raises(ValueError, match="channels must be an integer 1..4"):
        im.configure(24, 16, 12, channels=0)


def test_v2_one_channel_device():
    stack = make_stack(n=3, h=16, w=24)
    backend, im, rl = session(stack, protocol_version=2)
    assert im.info.protocol_version == 2 and im.max_channels == 1 and rl.info.protocol_version == 2
    frames, _ = host_paced(im, rl, 3)
    for k, f in enumerate(frames):
        np.testing.assert_array_equal(f.data, stack[k])


def test_emulator_refuses_what_it_cannot_serve():
    with pytest.raises(ValueError, match="protocol 1 carries one channel"):
        EmulatedBackend(make_cstack(2), protocol_version=1)
    with pytest.raises(ValueError, match="at most 4 channels"):
        EmulatedBackend(make_cstack(5))
    with pytest.raises(ValueError, match="unknown misreport"):
        EmulatedBackend(make_cstack(2), misreport={"nonsense": 1})
    backend = EmulatedBackend(make_cstack(2, h=16, w=24))
    dev = usb.core.find(idVendor=P.VENDOR_ID, idProduct=P.IMAGER_PRODUCT_ID, backend=backend)
    dev.set_configuration()
    with pytest.raises(usb.core.USBError):          # three channels of a two-channel imager
        dev.ctrl_transfer(P.REQ_OUT, P.ImagerRequest.CONFIGURE, 0, 0,
                          P.ImagerConfig(24, 16, 12, 3).pack())


def test_payload_and_crc_cover_every_plane():
    stack = make_cstack(2, n=2, h=16, w=24)
    backend = EmulatedBackend(stack, step_um=STEP_UM)
    dev = usb.core.find(idVendor=P.VENDOR_ID, idProduct=P.IMAGER_PRODUCT_ID, backend=backend)
    dev.set_configuration()
    dev.ctrl_transfer(P.REQ_OUT, P.ImagerRequest.CONFIGURE, 0, 0, P.ImagerConfig(24, 16, 12, 2).pack())
    dev.ctrl_transfer(P.REQ_OUT, P.ImagerRequest.CAPTURE, 1, 0)
    h = P.FrameHeader.unpack(dev.read(P.BULK_IN_EP, 512, 200))
    assert (h.version, h.channels, h.payload_length) == (2, 2, 2 * 16 * 24 * 2)
    payload = bytes(dev.read(P.BULK_IN_EP, 1 << 16, 200))
    assert len(payload) == h.payload_length
    import zlib
    assert zlib.crc32(payload) & 0xFFFFFFFF == h.payload_crc
    planes = np.frombuffer(payload, "<u2").reshape(2, 16, 24)
    np.testing.assert_array_equal(planes, stack[:, 0])


# --------------------------------------------------------------------------- a device that lies
@pytest.mark.parametrize(("lie", "match"), [
    ({"protocol_version": 3}, r"imager speaks protocol 3, this driver speaks 1 and 2"),
    ({"protocol_version": 0}, r"imager speaks protocol 0"),
    ({"max_channels": 0}, r"imager reports 0 channels per slice; protocol 2 allows 1..4"),
    ({"max_channels": 5}, r"imager reports 5 channels per slice"),
    ({"info_size": 16}, r"says protocol 2 but answered GET_INFO with 16 bytes; protocol 2 has 20"),
])
def test_lying_device_info(lie, match):
    backend = EmulatedBackend(make_cstack(2), misreport=lie)
    with pytest.raises(ProtocolError, match=match):
        find_imager(backend=backend)


def test_v1_device_claiming_v2_with_a_short_answer():
    backend = EmulatedBackend(make_stack(n=2), misreport={"protocol_version": 2})
    with pytest.raises(ProtocolError, match="says protocol 2 but answered GET_INFO with 16 bytes"):
        find_imager(backend=backend)


@pytest.mark.parametrize(("lie", "match"), [
    ({"header_channels": 0}, r"claims 0 channels; a version-2 frame carries 1..4"),
    ({"header_channels": 5}, r"claims 5 channels"),
    ({"header_channels": 2}, r"frame 0 carries 2 channel\(s\), configured 3"),
    ({"payload_planes": 2}, r"claims a 1536-byte payload, expected 2304 for 24x16x12-bit x 3 "
                            r"channel planes"),
    ({"payload_planes": 4}, r"claims a 3072-byte payload, expected 2304"),
    ({"header_version": 1}, r"frame 0 has a version-1 header; the imager speaks protocol 2"),
    ({"header_version": 7}, r"frame header version 7, this driver reads 1 and 2"),
])
def test_lying_frames_end_in_a_clear_frame_error(lie, match):
    stack = make_cstack(3, n=2)
    backend, im, rl = session(stack, misreport=lie)
    with pytest.raises(FrameError, match=r"(?s)frame 0: .*" + match):
        im.capture()
    # every attempt was refused, none delivered
    assert im.next_sequence == 0
    kinds = {e.kind for e in im.fault_events}
    assert kinds <= {"bad_header", "huge_payload"} and kinds


def test_v1_header_from_v1_device_with_nonzero_reserved_reads_as_one_channel():
    # protocol 1 never defined offset 22: a version-1 header is one channel whatever it holds
    h = P.FrameHeader(0, 0, 16, 8, 12, 2, 0, 256, 0, 0)
    raw = bytearray(h.pack())
    struct.pack_into("<H", raw, 22, 3)
    struct.pack_into("<I", raw, 60, P.payload_crc(bytes(raw[:60])))
    assert P.FrameHeader.unpack(bytes(raw)).channels == 1
