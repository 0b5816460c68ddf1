"""Multi-channel recordings (issue 13): C pages per slice, an ImageJ hyperstack, crash-safe."""

from __future__ import annotations

import json
import logging
import os

import numpy as np
import pytest
import tifffile

import lscem.recording as recording_mod
from lscem.io import read_channels, read_stack
from lscem.recording import (RECORDING_FORMAT_CHANNELS, RECORDING_TAG, Recording, RecordingError,
                             read_recording, read_slice_info, recording_channels)

from test_recording import _SnapshotFile, _imagej, _planes

SPACING = (3.0, 0.5, 0.25)


def _slice(k: int, c: int, shape=(6, 7), dtype=np.uint16) -> np.ndarray:
    y, x = np.indices(shape)
    return ((y * 31 + x * 7 + k * 101 + c * 57) % 251).astype(dtype)


def _cslice(k, nc, shape=(6, 7), dtype=np.uint16):
    return np.stack([_slice(k, c, shape, dtype) for c in range(nc)])


def _expected(n, nc, shape=(6, 7), dtype=np.uint16):
    """(c, z, y, x) of n slices."""
    return np.stack([_cslice(k, nc, shape, dtype) for k in range(n)], axis=1)


def _record(path, n, nc, shape=(6, 7), dtype=np.uint16, **kw):
    sizes = []
    with Recording(path, shape_yx=shape, dtype=dtype, spacing=SPACING, channels=nc, **kw) as rec:
        for k in range(n):
            rec.append(_cslice(k, nc, shape, dtype), depth_um=1.5 * k, timestamp=100.0 + k)
            sizes.append(os.path.getsize(path))
    return sizes


@pytest.mark.parametrize("nc", [2, 3, 4])
def test_round_trip(tmp_path, nc):
    path = tmp_path / "rec.tif"
    _record(path, 5, nc, metadata={"device": "emulator"})
    stack, spacing, depths, stamps = read_recording(path)
    assert stack.shape == (nc, 5, 6, 7) and stack.dtype == np.uint16 and stack.flags.c_contiguous
    np.testing.assert_array_equal(stack, _expected(5, nc))
    assert spacing == SPACING
    assert depths == [1.5 * k for k in range(5)] and stamps == [100.0 + k for k in range(5)]
    assert recording_channels(path) == nc
    assert [i["index"] for i in read_slice_info(path)] == list(range(5))
    assert all("channel" not in i for i in read_slice_info(path))
    with tifffile.TiffFile(path) as tif:
        assert not tif.is_bigtiff and len(tif.pages) == 5 * nc
        s = tif.series[0]
        assert s.kind == "imagej" and s.axes == "ZCYX" and s.shape == (5, nc, 6, 7)
        ij = tif.imagej_metadata
        assert (ij["channels"], ij["slices"], ij["hyperstack"]) == (nc, 5, True)
        assert ij["spacing"] == SPACING[0] and ij["unit"] == "micron" and "images" not in ij
        info = json.loads(tif.pages[0].tags[RECORDING_TAG].value)
        assert info["lscem_recording"] == RECORDING_FORMAT_CHANNELS == 3
        assert info["channels"] == nc and info["metadata"] == {"device": "emulator"}
        # every page says which slice and which channel it is
        for p, page in enumerate(tif.pages):
            si = json.loads(page.tags[recording_mod.SLICE_TAG].value)
            assert (si["index"], si["channel"]) == (p // nc, p % nc)
    # plain tifffile: ImageJ's (z, c, y, x)
    np.testing.assert_array_equal(tifffile.imread(path), _expected(5, nc).transpose(1, 0, 2, 3))
    # lscem.io reads it: all channels, or one
    cs = read_channels(path)
    assert cs.channels == tuple(range(nc)) and cs.spacing == SPACING
    np.testing.assert_array_equal(cs.data, _expected(5, nc))
    one = read_stack(path, channel=nc - 1)
    np.testing.assert_array_equal(one.data, _expected(5, nc)[nc - 1])
    assert one.metadata["format"] == "lscem-recording" and one.metadata["channels"] == nc


def test_one_channel_is_the_single_channel_format(tmp_path):
    a, b = tmp_path / "a.tif", tmp_path / "b.tif"
    with Recording(a, shape_yx=(6, 7), dtype=np.uint16, spacing=SPACING) as ra, \
            Recording(b, shape_yx=(6, 7), dtype=np.uint16, spacing=SPACING, channels=1) as rb:
        for k in range(3):
            for r in (ra, rb):
                r.append(_slice(k, 0), depth_um=k, timestamp=5.0)
    assert a.read_bytes() == b.read_bytes()
    assert recording_channels(a) == 1 and read_recording(a)[0].shape == (3, 6, 7)


@pytest.mark.parametrize("dtype", [np.uint8, np.float32])
def test_other_dtypes(tmp_path, dtype):
    path = tmp_path / "rec.tif"
    _record(path, 3, 2, shape=(5, 9), dtype=dtype)
    np.testing.assert_array_equal(read_recording(path)[0], _expected(3, 2, (5, 9), dtype))
    np.testing.assert_array_equal(tifffile.imread(path), _expected(3, 2, (5, 9), dtype).transpose(1, 0, 2, 3))


def test_every_intermediate_disk_state_is_valid(tmp_path, monkeypatch, caplog):
    """After every physical write: plain tifffile reads every linked page without a warning
    (as the hyperstack, or -- in the window while a slice is linked -- as a flat stack of
    its pages), and read_recording gives the complete slices, never a part of one."""
    nc = 3
    snaps: list[tuple[int, bytes]] = []
    progress = [0]
    real_open = open

    def fake_open(*args, **kw):
        return _SnapshotFile(real_open(*args, **kw), snaps, progress)

    monkeypatch.setattr(recording_mod, "open", fake_open, raising=False)
    path = tmp_path / "rec.tif"
    with Recording(path, shape_yx=(6, 7), dtype=np.uint16, spacing=SPACING, channels=nc) as rec:
        for k in range(4):
            rec.append(_cslice(k, nc), depth_um=k, timestamp=k)
            progress[0] = k + 1
    monkeypatch.undo()
    snap = tmp_path / "snap.tif"
    states = set()
    full = _expected(4, nc).transpose(1, 0, 2, 3).reshape(-1, 6, 7)   # pages in czt order
    for done, blob in snaps:
        snap.write_bytes(blob)
        if done > 0:
            caplog.clear()
            with caplog.at_level(logging.WARNING, logger="tifffile"):
                with tifffile.TiffFile(snap) as tif:
                    pages = len(tif.pages)
                    assert pages in (done * nc, (done + 1) * nc)
                    ij = tif.imagej_metadata
                    dims = (ij["channels"], ij["slices"])
                    # the hyperstack's dimensions match the pages, or say "count the pages"
                    assert dims in ((nc, pages // nc), (1, 1)), (done, pages, dims)
                    states.add((pages // nc, dims))
                data = tifffile.imread(snap)
            np.testing.assert_array_equal(data.reshape(pages, 6, 7), full[:pages])
            assert not caplog.records, [r.getMessage() for r in caplog.records]
        try:
            stack, *_ = read_recording(snap)
        except RecordingError:
            assert done == 0
            continue
        assert stack.shape[1] in (done, done + 1)
        np.testing.assert_array_equal(stack, _expected(stack.shape[1], nc))
    assert (3, (1, 1)) in states and (4, (nc, 4)) in states and (1, (nc, 1)) in states


def test_truncated_at_every_offset_keeps_whole_slices(tmp_path):
    path = tmp_path / "rec.tif"
    sizes = _record(path, 3, 2, shape=(4, 5), dtype=np.uint8)
    blob = path.read_bytes()
    cut = tmp_path / "cut.tif"
    for n in range(0, len(blob) + 1, 3):
        cut.write_bytes(blob[:n])
        expected = sum(1 for s in sizes if s <= n)
        if expected == 0:
            with pytest.raises(RecordingError, match="cut.tif"):
                read_recording(cut)
            continue
        stack, _, depths, _ = read_recording(cut)
        assert stack.shape[:2] == (2, expected), n
        assert depths == [1.5 * k for k in range(expected)]
        np.testing.assert_array_equal(stack, _expected(expected, 2, (4, 5), np.uint8))


@pytest.mark.parametrize(("bad", "match"), [
    (np.zeros((6, 7), np.uint16), r"shape \(6, 7\).*\(3, 6, 7\) \(3 channels\)"),
    (np.zeros((2, 6, 7), np.uint16), r"shape \(2, 6, 7\)"),
    (np.zeros((3, 6, 7), np.uint8), "dtype uint8"),
])
def test_wrong_slice_is_refused_without_damage(tmp_path, bad, match):
    path = tmp_path / "rec.tif"
    with Recording(path, shape_yx=(6, 7), dtype=np.uint16, spacing=SPACING, channels=3) as rec:
        rec.append(_cslice(0, 3), depth_um=0, timestamp=0)
        before = path.read_bytes()
        with pytest.raises(RecordingError, match=r"rec\.tif.*" + match):
            rec.append(bad, depth_um=1, timestamp=1)
        assert path.read_bytes() == before and rec.count == 1
        rec.append(_cslice(1, 3), depth_um=1, timestamp=1)
    assert read_recording(path)[0].shape == (3, 2, 6, 7)


@pytest.mark.parametrize("channels", [0, 5, -1, 2.0, True, "2"])
def test_bad_channel_count(tmp_path, channels):
    with pytest.raises(RecordingError, match=r"rec\.tif: channels must be an integer 1\.\.4"):
        Recording(tmp_path / "rec.tif", shape_yx=(6, 7), dtype=np.uint16, spacing=SPACING,
                  channels=channels)
    assert not (tmp_path / "rec.tif").exists()


def test_size_limit_counts_every_channel(tmp_path):
    one = Recording(tmp_path / "a.tif", shape_yx=(1024, 1024), dtype=np.uint16, spacing=SPACING)
    four = Recording(tmp_path / "b.tif", shape_yx=(1024, 1024), dtype=np.uint16, spacing=SPACING,
                     channels=4)
    one.close(), four.close()
    assert one.max_slices == 2047 and four.max_slices == 511


def test_extra_fields_go_on_every_page(tmp_path):
    path = tmp_path / "rec.tif"
    with Recording(path, shape_yx=(6, 7), dtype=np.uint16, spacing=SPACING, channels=2) as rec:
        rec.append(_cslice(0, 2), depth_um=0, timestamp=0, extra={"shift_px": [0.25, -1.5]})
        with pytest.raises(RecordingError, match="standard ones"):
            rec.append(_cslice(1, 2), depth_um=1, timestamp=1, extra={"channel": 1})
    assert read_slice_info(path)[0]["shift_px"] == [0.25, -1.5]
    with tifffile.TiffFile(path) as tif:
        assert json.loads(tif.pages[1].tags[recording_mod.SLICE_TAG].value)["shift_px"] == [0.25, -1.5]


def test_a_damaged_channel_count_is_an_error(tmp_path):
    path = tmp_path / "rec.tif"
    _record(path, 2, 2)
    blob = bytearray(path.read_bytes())
    i = blob.index(b'"channels": 2')
    blob[i:i + 13] = b'"channels": 9'
    path.write_bytes(bytes(blob))
    with pytest.raises(RecordingError, match=r"rec\.tif: damaged recording: channel count 9"):
        read_recording(path)


@pytest.mark.parametrize("dtype", [np.uint16, np.uint8])
def test_imagej_opens_a_3_channel_recording_as_a_hyperstack(tmp_path, dtype):
    path = tmp_path / "rec.tif"
    _record(path, 4, 3, shape=(6, 7), dtype=dtype)
    ij = _imagej(tmp_path, path)
    assert (int(ij["stack"]), int(ij["channels"]), int(ij["slices"]), int(ij["frames"])) == (12, 3, 4, 1)
    assert ij["size"] == "7x6" and ij["bits"] == str(8 * np.dtype(dtype).itemsize)
    assert float(ij["pixelDepth"]) == SPACING[0] and float(ij["pixelWidth"]) == SPACING[2]
    assert float(ij["pixelHeight"]) == SPACING[1]
    # ImageJ's stack order is czt: slice 0's channels, then slice 1's, ...
    assert ij["planes"] == _planes(_expected(4, 3, dtype=dtype).transpose(1, 0, 2, 3).reshape(-1, 6, 7))


def test_imagej_opens_the_link_window_state_as_a_plain_stack(tmp_path):
    """Killed between 'count the pages' and the new dimensions: ImageJ shows every page."""
    path = tmp_path / "rec.tif"
    _record(path, 3, 2)
    blob = bytearray(path.read_bytes())
    i = blob.index(b"channels=2\n")
    blob[i:i + recording_mod._TAIL_WIDTH] = b"channels=1\nslices=1\n".ljust(recording_mod._TAIL_WIDTH, b"\0")
    path.write_bytes(bytes(blob))
    ij = _imagej(tmp_path, path)
    assert int(ij["stack"]) == 6 and int(ij["channels"]) == 1
    np.testing.assert_array_equal(read_recording(path)[0], _expected(3, 2))


def test_path_names_in_read_errors(tmp_path):
    with pytest.raises(RecordingError, match="nothere"):
        recording_channels(tmp_path / "nothere.tif")
    plain = tmp_path / "plain.tif"
    tifffile.imwrite(plain, np.zeros((2, 4, 4), np.uint8))
    assert recording_channels(plain) == 1
