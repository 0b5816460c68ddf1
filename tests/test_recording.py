"""Tests of lscem.recording: crash-safe slice recording to TIFF."""

from __future__ import annotations

import datetime as dt
import json
import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import tifffile

import lscem.recording as recording_mod
from lscem.recording import Recording, RecordingError, read_recording

SPACING = (3.0, 0.5, 0.25)


def _slice(k: int, shape=(6, 7), dtype=np.uint16) -> np.ndarray:
    y, x = np.indices(shape)
    return ((y * 31 + x * 7 + k * 101) % 251).astype(dtype)


def _record(path, n, shape=(6, 7), dtype=np.uint16, **kw):
    sizes = []
    with Recording(path, shape_yx=shape, dtype=dtype, spacing=SPACING, **kw) as rec:
        for k in range(n):
            rec.append(_slice(k, shape, dtype), depth_um=1.5 * k, timestamp=100.0 + k)
            sizes.append(os.path.getsize(path))
    return sizes


def test_round_trip(tmp_path):
    path = tmp_path / "rec.tif"
    _record(path, 5, metadata={"device": "emulator", "gain": 2})
    stack, spacing, depths, stamps = read_recording(path)
    assert stack.shape == (5, 6, 7) and stack.dtype == np.uint16
    for k in range(5):
        np.testing.assert_array_equal(stack[k], _slice(k))
    assert spacing == SPACING
    assert depths == [1.5 * k for k in range(5)]
    assert stamps == [100.0 + k for k in range(5)]
    # a plain TIFF: tifffile alone reads the pixels; metadata is JSON per page
    np.testing.assert_array_equal(tifffile.imread(path), stack)
    with tifffile.TiffFile(path) as tif:
        info = json.loads(tif.pages[0].description)
        assert info["metadata"] == {"device": "emulator", "gain": 2}
        assert json.loads(tif.pages[3].description)["depth_um"] == 4.5
        # x/y pixel size also in the standard resolution tags (pixels per cm)
        xres = tif.pages[0].tags["XResolution"].value
        assert xres[0] / xres[1] == pytest.approx(1e4 / SPACING[2])


@pytest.mark.parametrize("dtype", [np.uint8, np.float32])
def test_other_dtypes(tmp_path, dtype):
    path = tmp_path / "rec.tif"
    _record(path, 2, dtype=dtype)
    stack, *_ = read_recording(path)
    assert stack.dtype == dtype
    np.testing.assert_array_equal(stack[1], _slice(1, dtype=dtype))


def test_read_stack_understands_recordings(tmp_path):
    from lscem.io import read_stack

    path = tmp_path / "rec.tif"
    _record(path, 3)
    st = read_stack(path)
    assert st.data.shape == (3, 6, 7)
    assert st.spacing == SPACING


def test_file_is_valid_after_every_append(tmp_path):
    path = tmp_path / "rec.tif"
    with Recording(path, shape_yx=(6, 7), dtype=np.uint16, spacing=SPACING) as rec:
        for k in range(4):
            rec.append(_slice(k), depth_um=k, timestamp=k)
            # an independent reader, while the writer is still open
            with tifffile.TiffFile(path) as tif:
                assert len(tif.pages) == k + 1
                data = tif.asarray(key=range(k + 1))
            np.testing.assert_array_equal(data.reshape(k + 1, 6, 7), np.stack([_slice(i) for i in range(k + 1)]))
            assert read_recording(path)[0].shape[0] == k + 1


class _SnapshotFile:
    """Wraps the recording's file; snapshots the on-disk bytes after every write."""

    def __init__(self, f, snapshots, progress):
        self._f, self._snaps, self._progress = f, snapshots, progress

    def write(self, b):
        n = self._f.write(b)
        self._f.flush()
        self._snaps.append((self._progress[0], Path(self._f.name).read_bytes()))
        return n

    def __getattr__(self, name):
        return getattr(self._f, name)


def test_every_intermediate_disk_state_is_a_valid_tiff(tmp_path, monkeypatch, caplog):
    # a crash can only leave one of the states the file passes through on disk:
    # after each physical write, plain tifffile must read the completed slices
    snaps: list[tuple[int, bytes]] = []
    progress = [0]
    real_open = open

    def fake_open(*args, **kw):
        return _SnapshotFile(real_open(*args, **kw), snaps, progress)

    monkeypatch.setattr(recording_mod, "open", fake_open, raising=False)
    path = tmp_path / "rec.tif"
    with Recording(path, shape_yx=(6, 7), dtype=np.uint16, spacing=SPACING) as rec:
        for k in range(4):
            rec.append(_slice(k), depth_um=k, timestamp=k)
            progress[0] = k + 1
    monkeypatch.undo()
    assert len(snaps) >= 8
    snap = tmp_path / "snap.tif"
    for done, blob in snaps:
        snap.write_bytes(blob)
        if done > 0:
            # plain tifffile, no recovery: every page in the chain is complete
            caplog.clear()
            with caplog.at_level(logging.WARNING, logger="tifffile"), tifffile.TiffFile(snap) as tif:
                pages = len(tif.pages)
                assert pages in (done, done + 1)
                tif.asarray(key=range(pages))
            assert not caplog.records, [r.getMessage() for r in caplog.records]
        try:
            stack, *_ = read_recording(snap)
        except RecordingError:
            assert done == 0  # nothing completed yet
            continue
        # the slices completed so far, or one more if the snapshot is the final link
        assert stack.shape[0] in (done, done + 1)
        with tifffile.TiffFile(snap) as tif:
            assert len(tif.pages) == stack.shape[0]
        for k in range(stack.shape[0]):
            np.testing.assert_array_equal(stack[k], _slice(k))


def test_truncated_at_every_offset(tmp_path):
    path = tmp_path / "rec.tif"
    sizes = _record(path, 3, shape=(4, 5), dtype=np.uint8)
    blob = path.read_bytes()
    assert sizes[-1] == len(blob)
    cut = tmp_path / "cut.tif"
    for n in range(len(blob) + 1):
        cut.write_bytes(blob[:n])
        expected = sum(1 for s in sizes if s <= n)
        if expected == 0:
            with pytest.raises(RecordingError, match="cut.tif"):
                read_recording(cut)
            continue
        stack, spacing, depths, stamps = read_recording(cut)
        assert stack.shape[0] == expected, n
        assert spacing == SPACING
        assert depths == [1.5 * k for k in range(expected)]
        assert stamps == [100.0 + k for k in range(expected)]
        for k in range(expected):
            np.testing.assert_array_equal(stack[k], _slice(k, (4, 5), np.uint8))


_WRITER = """
import sys, numpy as np
sys.path.insert(0, {path!r})
from lscem.recording import Recording
shape = (96, 128)
y, x = np.indices(shape)
with Recording(sys.argv[1], shape_yx=shape, dtype=np.uint16, spacing=(3.0, 0.5, 0.5)) as rec:
    k = 0
    while True:
        rec.append(((y * 31 + x * 7 + k * 101) % 4096).astype(np.uint16), depth_um=3.0 * k, timestamp=float(k))
        print(k, flush=True)
        k += 1
"""


def test_killed_writer_leaves_readable_file(tmp_path):
    # the folder holding the importable package (not resolved: it may be a link named lscem)
    pkg_parent = str(Path(recording_mod.__file__).parent.parent)
    script = tmp_path / "writer.py"
    script.write_text(_WRITER.format(path=pkg_parent))
    y, x = np.indices((96, 128))
    for trial, wait in enumerate([0, 0.003, 0.02]):
        path = tmp_path / f"killed{trial}.tif"
        proc = subprocess.Popen(
            [sys.executable, str(script), str(path)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        try:
            reported = -1
            for _ in range(5 + 7 * trial):  # let it write a few slices
                line = proc.stdout.readline()
                if not line:
                    pytest.fail(f"writer died: {proc.stderr.read()}")
                reported = int(line)
            time.sleep(wait)
            os.kill(proc.pid, signal.SIGKILL)
        finally:
            proc.wait(timeout=10)
            proc.stdout.close()
            proc.stderr.close()
        assert proc.returncode == -signal.SIGKILL
        stack, spacing, depths, stamps = read_recording(path)
        n = stack.shape[0]
        assert n >= reported + 1
        assert spacing == (3.0, 0.5, 0.5)
        assert depths == [3.0 * k for k in range(n)] and stamps == [float(k) for k in range(n)]
        for k in range(n):
            np.testing.assert_array_equal(stack[k], ((y * 31 + x * 7 + k * 101) % 4096).astype(np.uint16))
        # and tifffile alone reads the same slices
        np.testing.assert_array_equal(tifffile.imread(path).reshape(-1, 96, 128), stack)


@pytest.mark.parametrize(
    ("bad", "match"),
    [
        (np.zeros((6, 8), np.uint16), r"shape \(6, 8\).*\(6, 7\)"),
        (np.zeros((6, 7), np.float32), "dtype float32.*uint16"),
        (np.zeros((1, 6, 7), np.uint16), "shape"),
    ],
)
def test_wrong_slice_is_refused_without_damage(tmp_path, bad, match):
    path = tmp_path / "rec.tif"
    with Recording(path, shape_yx=(6, 7), dtype=np.uint16, spacing=SPACING) as rec:
        rec.append(_slice(0), depth_um=0, timestamp=0)
        before = path.read_bytes()
        with pytest.raises(RecordingError, match=r"rec\.tif.*" + match):
            rec.append(bad, depth_um=1, timestamp=1)
        assert path.read_bytes() == before
        assert rec.count == 1
        rec.append(_slice(1), depth_um=1, timestamp=1)  # still usable
    stack, *_ = read_recording(path)
    assert stack.shape == (2, 6, 7)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"depth_um": float("nan"), "timestamp": 0}, "depth_um"),
        ({"depth_um": 0, "timestamp": float("inf")}, "timestamp"),
        ({"depth_um": 0, "timestamp": dt.datetime(2024, 1, 1)}, "timezone"),
        ({"depth_um": "deep", "timestamp": 0}, "depth_um"),
    ],
)
def test_bad_depth_or_timestamp(tmp_path, kwargs, match):
    path = tmp_path / "rec.tif"
    with Recording(path, shape_yx=(6, 7), dtype=np.uint16, spacing=SPACING) as rec:
        with pytest.raises(RecordingError, match=match):
            rec.append(_slice(0), **kwargs)
        assert rec.count == 0


def test_datetime_timestamp_and_big_endian_slice(tmp_path):
    path = tmp_path / "rec.tif"
    when = dt.datetime(2024, 5, 6, 7, 8, 9, tzinfo=dt.timezone.utc)
    with Recording(path, shape_yx=(6, 7), dtype=np.uint16, spacing=SPACING) as rec:
        rec.append(_slice(0).astype(">u2"), depth_um=0, timestamp=when)
    stack, _, _, stamps = read_recording(path)
    assert stamps == [when.timestamp()]
    np.testing.assert_array_equal(stack[0], _slice(0))


def test_existing_file_is_not_overwritten(tmp_path):
    path = tmp_path / "rec.tif"
    _record(path, 2)
    before = path.read_bytes()
    with pytest.raises(RecordingError, match="exists"):
        Recording(path, shape_yx=(6, 7), dtype=np.uint16, spacing=SPACING)
    assert path.read_bytes() == before
    _record(path, 1, overwrite=True)
    assert read_recording(path)[0].shape[0] == 1


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"shape_yx": (0, 5)}, "shape_yx"),
        ({"shape_yx": (5,)}, "shape_yx"),
        ({"dtype": np.int32}, "dtype"),
        ({"spacing": (1.0, 0.0, 1.0)}, "spacing"),
        ({"spacing": (1.0, 1.0)}, "spacing"),
        ({"metadata": {"f": object()}}, "JSON"),
        ({"metadata": {"f": float("nan")}}, "JSON"),
    ],
)
def test_invalid_recording_arguments(tmp_path, kwargs, match):
    args = {"shape_yx": (6, 7), "dtype": np.uint16, "spacing": SPACING} | kwargs
    with pytest.raises(RecordingError, match=match):
        Recording(tmp_path / "rec.tif", **args)
    assert not (tmp_path / "rec.tif").exists()


def test_closed_recording_refuses_appends(tmp_path):
    path = tmp_path / "rec.tif"
    rec = Recording(path, shape_yx=(6, 7), dtype=np.uint16, spacing=SPACING)
    rec.append(_slice(0), depth_um=0, timestamp=0)
    rec.close()
    rec.close()  # idempotent
    with pytest.raises(RecordingError, match="closed"):
        rec.append(_slice(1), depth_um=1, timestamp=1)
    assert read_recording(path)[0].shape[0] == 1


def test_read_recording_errors(tmp_path):
    with pytest.raises(RecordingError, match="no such file"):
        read_recording(tmp_path / "missing.tif")
    (tmp_path / "empty.tif").write_bytes(b"")
    with pytest.raises(RecordingError, match=r"empty\.tif"):
        read_recording(tmp_path / "empty.tif")
    tifffile.imwrite(tmp_path / "plain.tif", np.zeros((2, 4, 4), np.uint8), photometric="minisblack")
    with pytest.raises(RecordingError, match="not an lscem recording"):
        read_recording(tmp_path / "plain.tif")
    # a recording opened but never given a slice
    Recording(tmp_path / "none.tif", shape_yx=(4, 4), dtype=np.uint8, spacing=SPACING).close()
    with pytest.raises(RecordingError, match="no complete slice"):
        read_recording(tmp_path / "none.tif")


def test_read_stack_reads_a_recording_whose_metadata_mentions_shape(tmp_path):
    """A session's metadata holds keys named "shape"; tifffile would then take the JSON
    page descriptions for its own "shaped" format and fail: read_stack must use the
    recording's reader (regression: `lscem render lscem-out/recording.tif` failed)."""
    from lscem.io import read_stack

    rng = np.random.default_rng(3)
    stack = rng.integers(0, 4096, (3, 6, 7)).astype(np.uint16)
    path = tmp_path / "rec.tif"
    with Recording(path, shape_yx=(6, 7), dtype=np.uint16, spacing=(2.0, 0.5, 0.5),
                   metadata={"config": {"phantom_shape": [3, 6, 7], "shape": [6, 7]}}) as rec:
        for k, s in enumerate(stack):
            rec.append(s, depth_um=2.0 * k, timestamp=float(k))
    st = read_stack(path)
    np.testing.assert_array_equal(st.data, stack)
    assert st.spacing == (2.0, 0.5, 0.5)
    assert st.metadata["depths_um"] == [0.0, 2.0, 4.0]
