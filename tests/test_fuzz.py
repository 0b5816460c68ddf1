"""Fuzzing: mutated input never ends in anything but the project's own errors.

A seeded mutation loop (no extra dependency; deterministic for a seed): valid inputs are
written, then mutated -- bytes flipped, ranges overwritten with random or extreme
values, the file truncated or extended, headers' fields set to 0/1/max -- and handed to:

* the USB protocol parsers (lscem.devices.protocol: frame header, device info, imager
  config and status, relay status) and the imager driver's frame reception behind a
  fake device that serves the mutated bytes: a value, ``None`` (a drained duplicate), or
  a :class:`lscem.devices.DeviceError` (its WireFormatError for bytes that do not parse);
* the stack readers (lscem.io.read_stack on TIFF, ImageJ hyperstacks, OME-TIFF, LSM,
  .npy, and acquisition recordings, plus lscem.recording.read_recording): a stack, or a
  :class:`lscem.io.StackError` (RecordingError is one).

Anything else -- another exception type, a crash, a case that takes longer than
``CASE_S`` seconds (a SIGALRM turns a hang into a failure) -- fails the test with the
seed and mutation that caused it.  CI runs a few seconds per target
(``LSCEM_FUZZ_SECONDS``, default 2); set it higher to fuzz longer, and
``LSCEM_FUZZ_SEED`` to vary the seed.
"""

from __future__ import annotations

import os
import signal
import struct
import time
from pathlib import Path

import numpy as np
import pytest

from lscem.devices import DeviceError
from lscem.devices import protocol as P

SECONDS = float(os.environ.get("LSCEM_FUZZ_SECONDS", "2"))
SEED = int(os.environ.get("LSCEM_FUZZ_SEED", "20261215"))
CASE_S = 20


class Hang(Exception):
    pass


def _alarm(signum, frame):
    raise Hang(f"a case took longer than {CASE_S} s")


def mutate(data: bytes, rng: np.random.Generator) -> tuple[bytes, str]:
    """One random mutation of ``data`` and its description."""
    b = bytearray(data)
    kind = rng.integers(7)
    if kind == 0 and b:                                   # flip bits
        n = int(rng.integers(1, 9))
        pos = rng.integers(0, len(b), n)
        for p in pos:
            b[p] ^= 1 << int(rng.integers(8))
        return bytes(b), f"flip {n} bits at {sorted(int(p) for p in pos)[:4]}..."
    if kind == 1 and b:                                   # random range
        p = int(rng.integers(len(b)))
        n = int(rng.integers(1, min(64, len(b) - p) + 1))
        b[p:p + n] = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        return bytes(b), f"random bytes [{p}:{p + n}]"
    if kind == 2:                                         # truncate
        n = int(rng.integers(0, len(b) + 1))
        return bytes(b[:n]), f"truncate to {n}"
    if kind == 3:                                         # extend
        n = int(rng.integers(1, 200))
        return bytes(b) + rng.integers(0, 256, n, dtype=np.uint8).tobytes(), f"extend by {n}"
    if kind == 4 and len(b) >= 4:                         # an extreme 32-bit field
        p = int(rng.integers(0, len(b) - 3)) & ~3
        v = [0, 1, 0xFFFFFFFF, 0x7FFFFFFF, 0x80000000][int(rng.integers(5))]
        b[p:p + 4] = struct.pack("<I", v)
        return bytes(b), f"u32 {v:#x} at {p}"
    if kind == 5 and len(b) >= 2:                         # an extreme 16-bit field
        p = int(rng.integers(0, len(b) - 1)) & ~1
        v = [0, 1, 0xFFFF, 0x8000][int(rng.integers(4))]
        b[p:p + 2] = struct.pack("<H", v)
        return bytes(b), f"u16 {v:#x} at {p}"
    if b:                                                 # zero a range
        p = int(rng.integers(len(b)))
        n = int(rng.integers(1, 33))
        b[p:p + n] = bytes(len(b[p:p + n]))
        return bytes(b), f"zero [{p}:{p + n}]"
    return bytes(b), "unchanged"


def run_fuzz(name: str, seeds: list[bytes], target, allowed: tuple, seconds: float = SECONDS):
    """Mutate ``seeds`` for ``seconds``; ``target(data)`` must return or raise one of
    ``allowed``.  Returns the number of cases."""
    rng = np.random.default_rng([SEED, sum(map(ord, name))])
    t_end = time.monotonic() + seconds
    cases = 0
    old = signal.signal(signal.SIGALRM, _alarm)
    try:
        while time.monotonic() < t_end or cases < 20:
            data = seeds[int(rng.integers(len(seeds)))]
            what = []
            for _ in range(int(rng.integers(1, 4))):
                data, w = mutate(data, rng)
                what.append(w)
            signal.alarm(CASE_S)
            try:
                target(data)
            except allowed:
                pass
            except Hang:
                pytest.fail(f"{name}: hang (seed {SEED}, case {cases}: {'; '.join(what)})")
            except Exception as e:  # noqa: BLE001 - what the fuzz looks for
                pytest.fail(f"{name}: {type(e).__name__}: {e} (seed {SEED}, case {cases}: "
                            f"{'; '.join(what)})")
            finally:
                signal.alarm(0)
            cases += 1
    finally:
        signal.signal(signal.SIGALRM, old)
    return cases


# ------------------------------------------------------------------ the USB protocol
def _header() -> bytes:
    return P.FrameHeader(sequence=7, flags=0, width=16, height=8, bits=12, sample_bytes=2,
                         depth_nm=3000, payload_length=256, payload_crc=0x1234,
                         timestamp_us=99).pack()


@pytest.mark.parametrize("cls,seed", [
    (P.FrameHeader, None),
    (P.DeviceInfo, None),
    (P.ImagerConfig, P.ImagerConfig(64, 32, 12)),
    (P.ImagerStatus, None),
    (P.RelayStatus, None),
])
def test_protocol_parsers(cls, seed):
    if cls is P.FrameHeader:
        raw = _header()
    elif seed is not None:
        raw = seed.pack()
    else:
        raw = bytes(range(cls.SIZE))
    cls.unpack(raw)                                    # the seed parses
    n = run_fuzz(cls.__name__, [raw], cls.unpack, (DeviceError,))
    assert n >= 20


def test_imager_frame_reception():
    """The driver's parsing of one frame (header, payload, CRC, sample range) on mutated
    bytes served in place of the device's bulk transfers: a Frame, None (a duplicate),
    or its own _BadFrame / DeviceError (a read past the bytes is the device's timeout)."""
    import usb.core

    from lscem.devices import imager as imager_mod
    from test_devices import make_stack, open_session

    stack = make_stack(n=2, h=8, w=16)
    _, im, _ = open_session(stack)
    h, w = stack.shape[1:]
    pix = stack[0].astype("<u2").tobytes()
    hdr = P.FrameHeader(sequence=0, flags=0, width=w, height=h, bits=12, sample_bytes=2,
                        depth_nm=0, payload_length=len(pix), payload_crc=P.payload_crc(pix),
                        timestamp_us=0).pack()

    def receive(data: bytes):
        chunks = [data[:P.FrameHeader.SIZE], data[P.FrameHeader.SIZE:]]

        def read(buf):
            if not chunks:
                raise usb.core.USBTimeoutError("timeout", -7, 110)
            c = chunks.pop(0)
            n = min(len(buf), len(c))
            memoryview(buf)[:n] = c[:n]         # in place, as libusb fills it
            return n

        im._read = read
        im._expected = 0
        im._stash.clear()
        return im._receive_frame()

    frame = receive(hdr + pix)
    np.testing.assert_array_equal(frame.data, stack[0])
    n = run_fuzz("frame", [hdr + pix], receive,
                 (DeviceError, imager_mod._BadFrame, usb.core.USBTimeoutError))
    assert n >= 20


# ------------------------------------------------------------------ the stack readers
def _seed_files(tmp_path: Path) -> dict[str, bytes]:
    """Small valid files of every format read_stack takes (the real LSM from
    ../shared/data where present)."""
    import tifffile

    from lscem.recording import Recording

    from conftest import shared_data_dir

    rng = np.random.default_rng(1)
    st = rng.integers(0, 4096, (3, 12, 10), dtype=np.uint16)
    files = {}
    p = tmp_path / "plain.tif"
    tifffile.imwrite(p, st, photometric="minisblack")
    files["tiff"] = p.read_bytes()
    p = tmp_path / "ij.tif"
    tifffile.imwrite(p, st[:, None].repeat(2, axis=1), imagej=True, resolution=(2.0, 2.0),
                     metadata={"spacing": 3.0, "unit": "um", "axes": "ZCYX"})
    files["imagej-zcyx"] = p.read_bytes()
    p = tmp_path / "ome.ome.tif"
    tifffile.imwrite(p, st, ome=True, metadata={"axes": "ZYX", "PhysicalSizeX": 0.5,
                                                 "PhysicalSizeY": 0.5, "PhysicalSizeZ": 2.0})
    files["ome"] = p.read_bytes()
    p = tmp_path / "a.npy"
    np.save(p, st.astype(np.float32))
    files["npy"] = p.read_bytes()
    p = tmp_path / "rec.tif"
    with Recording(p, shape_yx=(12, 10), dtype="uint16", spacing=(3.0, 0.5, 0.5),
                   metadata={"source": {"shape": [3, 12, 10]}}) as rec:
        for k in range(3):
            rec.append(st[k], depth_um=3.0 * k, timestamp=1.0 + k)
    files["recording"] = p.read_bytes()
    lsm = shared_data_dir() / "jimpipeline_test_2d.lsm"
    if lsm.is_file() and lsm.stat().st_size < 4 << 20:
        files["lsm"] = lsm.read_bytes()
    return files


@pytest.fixture(scope="module")
def seed_files(tmp_path_factory):
    return _seed_files(tmp_path_factory.mktemp("seeds"))


@pytest.mark.parametrize("fmt", ["tiff", "imagej-zcyx", "ome", "npy", "recording", "lsm"])
def test_stack_readers(tmp_path, seed_files, fmt):
    from lscem.io import StackError, read_stack

    if fmt not in seed_files:
        pytest.skip("no LSM seed: ../shared/data is absent")
    raw = seed_files[fmt]
    path = tmp_path / ("x.npy" if fmt == "npy" else "x.lsm" if fmt == "lsm" else "x.tif")
    path.write_bytes(raw)
    read_stack(path, spacing=(1, 1, 1))                    # the seed reads

    def read(data: bytes):
        path.write_bytes(data)
        st = read_stack(path, spacing=(1, 1, 1))
        assert st.data.ndim == 3 and st.data.dtype in (np.uint8, np.uint16, np.float32)

    n = run_fuzz(f"read_stack-{fmt}", [raw], read, (StackError,))
    assert n >= 20


def test_recording_reader(tmp_path, seed_files):
    from lscem.io import StackError
    from lscem.recording import read_recording

    path = tmp_path / "r.tif"
    raw = seed_files["recording"]

    def read(data: bytes):
        path.write_bytes(data)
        stack, spacing, depths, stamps = read_recording(path)
        assert stack.ndim == 3 and len(depths) == len(stamps) == stack.shape[0]

    n = run_fuzz("read_recording", [raw], read, (StackError,))
    assert n >= 20
