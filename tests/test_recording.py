"""Tests of lscem.recording: crash-safe slice recording to an ImageJ-readable TIFF."""

from __future__ import annotations

import ast
import datetime as dt
import json
import logging
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import tifffile

import lscem.recording as recording_mod
from lscem.recording import RECORDING_TAG, SLICE_TAG, Recording, RecordingError, read_recording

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
    # tifffile alone reads the pixels, as ImageJ's z-stack
    np.testing.assert_array_equal(tifffile.imread(path), np.stack([_slice(k) for k in range(5)]))
    with tifffile.TiffFile(path) as tif:
        assert not tif.is_bigtiff and tif.byteorder == "<"  # classic TIFF: what ImageJ reads
        assert len(tif.pages) == 5 and tif.series[0].kind == "imagej" and tif.series[0].shape == (5, 6, 7)
        assert not tif.is_shaped and tif.shaped_metadata is None
        ij = tif.imagej_metadata
        assert ij["slices"] == 5 and ij["spacing"] == SPACING[0] and ij["unit"] == "micron"
        assert "images" not in ij  # ImageJ would take the pages for one contiguous block
        assert tif.pages[0].description.startswith("ImageJ=1.11a\n")
        for page in tif.pages[1:]:
            assert "ImageDescription" not in page.tags
        # x/y pixel size in the resolution tags: pixels per um, ImageJ's unit (none in TIFF)
        for k in (0, 4):
            tags = tif.pages[k].tags
            xres, yres = tags["XResolution"].value, tags["YResolution"].value
            assert xres[0] / xres[1] == pytest.approx(1 / SPACING[2])
            assert yres[0] / yres[1] == pytest.approx(1 / SPACING[1])
            assert tags["ResolutionUnit"].value == 1
        # the recording's metadata on page 0, each slice's depth and timestamp on its page
        info = json.loads(tif.pages[0].tags[RECORDING_TAG].value)
        assert info["lscem_recording"] == recording_mod.RECORDING_FORMAT == 2
        assert info["metadata"] == {"device": "emulator", "gain": 2}
        assert info["spacing"] == list(SPACING) and info["slice_yx"] == [6, 7] and info["dtype"] == "uint16"
        assert json.loads(tif.pages[3].tags[SLICE_TAG].value) == {"index": 3, "depth_um": 4.5, "timestamp": 103.0}
        assert RECORDING_TAG not in tif.pages[1].tags


@pytest.mark.parametrize(
    ("dtype", "shape"),
    [(np.uint8, (6, 7)), (np.uint8, (5, 7)), (np.uint8, (1, 1)), (np.uint16, (1, 1)), (np.float32, (6, 7))],
)
def test_other_dtypes(tmp_path, dtype, shape):
    # odd-sized uint8 slices and single pixels: the pixels of one page end where the next IFD starts
    path = tmp_path / "rec.tif"
    _record(path, 3, shape=shape, dtype=dtype)
    expected = np.stack([_slice(k, shape, dtype) for k in range(3)])
    stack, *_ = read_recording(path)
    assert stack.dtype == dtype
    np.testing.assert_array_equal(stack, expected)
    np.testing.assert_array_equal(tifffile.imread(path).reshape(expected.shape), expected)
    with tifffile.TiffFile(path) as tif:
        assert tif.imagej_metadata["slices"] == 3
        assert tif.series[0].kind == "imagej" and len(tif.pages) == 3
        offsets = [p.offset for p in tif.pages]
        assert all(o % 2 == 0 for o in offsets)  # IFDs on word boundaries (TIFF 6.0)
        assert all(p.dataoffsets[0] % np.dtype(dtype).itemsize == 0 for p in tif.pages)


def test_read_stack_understands_recordings(tmp_path):
    from lscem.io import read_stack

    path = tmp_path / "rec.tif"
    _record(path, 3)
    st = read_stack(path)
    assert st.data.shape == (3, 6, 7)
    assert st.spacing == SPACING
    assert st.metadata["format"] == "lscem-recording"
    assert st.metadata["depths_um"] == [0.0, 1.5, 3.0]


def test_file_is_valid_after_every_append(tmp_path):
    path = tmp_path / "rec.tif"
    with Recording(path, shape_yx=(6, 7), dtype=np.uint16, spacing=SPACING) as rec:
        for k in range(4):
            rec.append(_slice(k), depth_um=k, timestamp=k)
            # an independent reader, while the writer is still open
            expected = np.stack([_slice(i) for i in range(k + 1)])
            with tifffile.TiffFile(path) as tif:
                assert len(tif.pages) == k + 1
                data = tif.asarray(key=range(k + 1))
                assert tif.imagej_metadata["slices"] == k + 1  # ImageJ's count equals the pages
            np.testing.assert_array_equal(data.reshape(k + 1, 6, 7), expected)
            np.testing.assert_array_equal(tifffile.imread(path).reshape(k + 1, 6, 7), expected)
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
    assert len(snaps) >= 12  # the header, then per slice: page, (count to 1,) link, count
    snap = tmp_path / "snap.tif"
    counts = set()
    for done, blob in snaps:
        snap.write_bytes(blob)
        if done > 0:
            # plain tifffile, no recovery: every page in the chain is complete, and its
            # ImageJ series (what tifffile.imread and napari read) is every page, without
            # a warning, whatever count the description holds at that moment
            caplog.clear()
            with caplog.at_level(logging.WARNING, logger="tifffile"):
                with tifffile.TiffFile(snap) as tif:
                    pages = len(tif.pages)
                    assert pages in (done, done + 1)
                    tif.asarray(key=range(pages))
                    count = tif.imagej_metadata["slices"]
                    assert count in (pages, 1), (done, pages, count)
                    counts.add((pages, count))
                data = tifffile.imread(snap)
            np.testing.assert_array_equal(data.reshape(pages, 6, 7), np.stack([_slice(k) for k in range(pages)]))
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
    # the window between linking a page and counting it was passed through (and is harmless)
    assert (3, 1) in counts and (4, 4) in counts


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


def test_killed_writer_leaves_readable_file(tmp_path, caplog):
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
        # and tifffile alone reads the same slices, as ImageJ's z-stack, without a warning
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="tifffile"):
            np.testing.assert_array_equal(tifffile.imread(path).reshape(-1, 96, 128), stack)
            with tifffile.TiffFile(path) as tif:
                assert len(tif.pages) == n and tif.series[0].kind == "imagej"
                assert tif.imagej_metadata["slices"] in (n, 1) and tif.imagej_metadata["spacing"] == 3.0
        assert not caplog.records, [r.getMessage() for r in caplog.records]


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
    # a recording opened but never given a slice: a clear error, naming the file, from
    # read_recording and read_stack (`lscem render`) alike (was "corrupt or unsupported TIFF file: 0")
    from lscem.io import StackError, read_stack

    Recording(tmp_path / "none.tif", shape_yx=(4, 4), dtype=np.uint8, spacing=SPACING).close()
    for read in (read_recording, read_stack):
        with pytest.raises(RecordingError, match=r"none\.tif: the recording holds no slice yet"):
            read(tmp_path / "none.tif")
    assert issubclass(RecordingError, StackError)
    # any other TIFF with no page
    (tmp_path / "nopage.tif").write_bytes(b"II*\x00\x00\x00\x00\x00")
    with pytest.raises(StackError, match=r"nopage\.tif: TIFF file holds no image"):
        read_stack(tmp_path / "nopage.tif")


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


# --------------------------------------------------------------------------
# the recording exactly as `lscem acquire` writes it
# --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def acquired(tmp_path_factory):
    """`lscem acquire` of the 6x64x64 phantom, in a process of its own: (recording, phantom)."""
    from lscem.phantom import phantom

    out = tmp_path_factory.mktemp("acquire") / "out"
    r = subprocess.run([sys.executable, "-m", "lscem.cli", "acquire", "--phantom-shape", "6x64x64",
                        "--interval", "0", "--size", "48x40", "--overview-size", "40x32",
                        "--out", str(out), "--quiet"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    return out / "recording.tif", phantom((6, 64, 64))


def test_acquired_recording_reads_with_plain_tifffile(acquired, caplog):
    """The issue: `tifffile.imread('lscem-out/recording.tif')` raised KeyError: 'shape', the
    session's metadata (its "source" holds a "shape") being taken for tifffile's own."""
    from lscem.phantom import PHANTOM_SPACING

    path, stack = acquired
    with tifffile.TiffFile(path) as tif:  # the metadata that broke tifffile is still there
        meta = json.loads(tif.pages[0].tags[RECORDING_TAG].value)["metadata"]
    assert meta["source"]["shape"] == [6, 64, 64] and "config" in meta and "devices" in meta
    with caplog.at_level(logging.WARNING, logger="tifffile"):
        np.testing.assert_array_equal(tifffile.imread(path), stack)
        with tifffile.TiffFile(path) as tif:
            assert tif.series[0].kind == "imagej" and tif.series[0].axes == "ZYX"
            assert tif.shaped_metadata is None
            ij = tif.imagej_metadata
            assert ij["slices"] == 6 and ij["unit"] == "micron"
            assert ij["spacing"] == pytest.approx(PHANTOM_SPACING[0])
            xres = tif.pages[0].tags["XResolution"].value
            yres = tif.pages[0].tags["YResolution"].value
            assert xres[1] / xres[0] == pytest.approx(PHANTOM_SPACING[2])  # um per pixel
            assert yres[1] / yres[0] == pytest.approx(PHANTOM_SPACING[1])
    assert not caplog.records, [r.getMessage() for r in caplog.records]
    data, spacing, depths, _ = read_recording(path)
    np.testing.assert_array_equal(data, stack)
    assert spacing == pytest.approx(PHANTOM_SPACING)
    assert depths == pytest.approx([3.0 * k for k in range(6)])


# ImageJ itself (Debian's `imagej` package: ij.jar), headless.  ImageJ 1.x's macro `open()`
# needs a display (it builds the menu bar first), so the check is a few lines of Java run
# by the JDK's source launcher against ij.jar: ij.io.Opener, the same TIFF reader as
# File > Open.
_IJ_PROBE = """
import ij.ImagePlus;
import ij.io.Opener;
import ij.measure.Calibration;
public class Probe {
    public static void main(String[] args) {
        ImagePlus imp = new Opener().openImage(args[0]);
        if (imp == null) { System.out.println("cannot open"); System.exit(2); }
        Calibration c = imp.getCalibration();
        System.out.println("stack=" + imp.getStackSize() + " slices=" + imp.getNSlices()
            + " frames=" + imp.getNFrames() + " channels=" + imp.getNChannels());
        System.out.println("size=" + imp.getWidth() + "x" + imp.getHeight() + " bits=" + imp.getBitDepth());
        System.out.println("pixelWidth=" + c.pixelWidth + " pixelHeight=" + c.pixelHeight
            + " pixelDepth=" + c.pixelDepth + " unit=" + c.getUnit());
        for (int z = 1; z <= imp.getStackSize(); z++) {
            ij.process.ImageProcessor ip = imp.getStack().getProcessor(z);
            double sum = 0, weighted = 0;
            for (int y = 0; y < ip.getHeight(); y++)
                for (int x = 0; x < ip.getWidth(); x++) {
                    double v = ip.getPixelValue(x, y);
                    sum += v; weighted += v * (1 + x + 7 * y);
                }
            System.out.println("plane " + z + " " + sum + " " + weighted);
        }
    }
}
"""


def _imagej_jar() -> str | None:
    for jar in (os.environ.get("LSCEM_IMAGEJ_JAR"), "/usr/share/java/ij.jar"):
        if jar and Path(jar).is_file():
            return jar
    return None


def _imagej(tmp_path: Path, tif: Path) -> dict:
    """Open ``tif`` in ImageJ; what it found (skip when ImageJ or a JDK is missing)."""
    jar, java = _imagej_jar(), shutil.which("java")
    if jar is None or java is None:
        pytest.skip("ImageJ is not installed (Debian: apt-get install imagej; or set LSCEM_IMAGEJ_JAR)")
    mods = subprocess.run([java, "--list-modules"], capture_output=True, text=True, timeout=60)
    if "jdk.compiler" not in mods.stdout:
        pytest.skip("the ImageJ check runs a Java source file: needs a JDK (apt-get install default-jdk-headless)")
    probe = tmp_path / "Probe.java"
    probe.write_text(_IJ_PROBE)
    r = subprocess.run([java, "-Djava.awt.headless=true", "-cp", jar, str(probe), str(tif)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    out = dict(re.findall(r"(\w+)=(\S+)", r.stdout))
    planes = [tuple(float(v) for v in ln.split()[2:]) for ln in r.stdout.splitlines() if ln.startswith("plane ")]
    return {**out, "planes": planes}


def _planes(stack: np.ndarray) -> list[tuple[float, float]]:
    """What the probe prints per plane: the sum of the pixels and a position-weighted sum."""
    y, x = np.indices(stack.shape[1:])
    w = 1 + x + 7 * y
    return [(float(p.sum(dtype=np.float64)), float((p.astype(np.float64) * w).sum())) for p in stack]


def test_imagej_opens_the_acquired_recording_as_a_z_stack(acquired, tmp_path):
    from lscem.phantom import PHANTOM_SPACING

    path, stack = acquired
    ij = _imagej(tmp_path, path)
    assert (int(ij["stack"]), int(ij["slices"]), int(ij["frames"]), int(ij["channels"])) == (6, 6, 1, 1)
    assert ij["size"] == "64x64" and ij["bits"] == "16"
    assert float(ij["pixelDepth"]) == pytest.approx(PHANTOM_SPACING[0])
    assert float(ij["pixelHeight"]) == pytest.approx(PHANTOM_SPACING[1])
    assert float(ij["pixelWidth"]) == pytest.approx(PHANTOM_SPACING[2])
    assert ij["unit"] in ("micron", "\u00b5m", "um")
    assert ij["planes"] == _planes(stack)  # every slice's pixels, in order


@pytest.mark.parametrize("dtype", [np.uint8, np.float32])
def test_imagej_reads_other_dtypes(tmp_path, dtype):
    path = tmp_path / "rec.tif"
    _record(path, 3, shape=(5, 7), dtype=dtype)
    ij = _imagej(tmp_path, path)
    assert int(ij["stack"]) == int(ij["slices"]) == 3
    assert ij["bits"] == str(8 * np.dtype(dtype).itemsize)
    assert float(ij["pixelDepth"]) == SPACING[0] and float(ij["pixelWidth"]) == SPACING[2]
    assert ij["planes"] == _planes(np.stack([_slice(k, (5, 7), dtype) for k in range(3)]))


def test_imagej_opens_a_killed_recording(tmp_path):
    pkg_parent = str(Path(recording_mod.__file__).parent.parent)
    script = tmp_path / "writer.py"
    script.write_text(_WRITER.format(path=pkg_parent))
    path = tmp_path / "killed.tif"
    proc = subprocess.Popen([sys.executable, str(script), str(path)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        for _ in range(4):
            if not proc.stdout.readline():
                pytest.fail(f"writer died: {proc.stderr.read()}")
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=10)
        proc.stdout.close()
        proc.stderr.close()
    stack, *_ = read_recording(path)
    ij = _imagej(tmp_path, path)
    assert int(ij["stack"]) == stack.shape[0] >= 4  # every page, whatever the count says
    assert float(ij["pixelDepth"]) == 3.0 and float(ij["pixelWidth"]) == 0.5
    assert ij["planes"] == _planes(stack)


# --------------------------------------------------------------------------
# the 4 GiB of a classic TIFF
# --------------------------------------------------------------------------


def test_size_limit_is_known_up_front(tmp_path):
    # every page after the first has one size: the limit follows from two appends
    path = tmp_path / "big.tif"
    shape = (1024, 1024)
    with Recording(path, shape_yx=shape, dtype=np.uint16, spacing=SPACING, metadata={"a": 1}) as rec:
        sizes = []
        for k in range(3):
            rec.append(np.full(shape, k, np.uint16), depth_um=k, timestamp=k)
            sizes.append(path.stat().st_size)
        page = sizes[1] - sizes[0]
        assert sizes[2] - sizes[1] == page and 2 * 1024 * 1024 < page < 2 * 1024 * 1024 + 512
        assert rec.max_slices == 1 + (2**32 - 1 - sizes[0]) // page == 2047  # "about 2000"


def test_slice_past_the_limit_is_refused_without_damage(tmp_path, monkeypatch):
    path = tmp_path / "rec.tif"
    sizes = _record(tmp_path / "probe.tif", 3)
    monkeypatch.setattr(recording_mod, "MAX_FILE_SIZE", sizes[2] + 10)  # room for 3 slices
    with Recording(path, shape_yx=(6, 7), dtype=np.uint16, spacing=SPACING) as rec:
        assert rec.max_slices == 3
        for k in range(3):
            rec.append(_slice(k), depth_um=k, timestamp=k)
        before = path.read_bytes()
        with pytest.raises(RecordingError, match=r"rec\.tif: slice 3 would take the recording past 4 GiB.*3 slices"):
            rec.append(_slice(3), depth_um=3, timestamp=3)
        assert path.read_bytes() == before and rec.count == 3
    assert read_recording(path)[0].shape[0] == 3


def test_a_slice_larger_than_4_gib_is_refused_up_front(tmp_path):
    with pytest.raises(RecordingError, match=r"rec\.tif: a single 40000x40000 float32 slice"):
        Recording(tmp_path / "rec.tif", shape_yx=(40000, 40000), dtype=np.float32, spacing=SPACING)
    assert not (tmp_path / "rec.tif").exists()


# --------------------------------------------------------------------------
# recordings of format 1 (BigTIFF, a JSON description per page), from earlier versions
# --------------------------------------------------------------------------


def test_reads_format_1_recordings(tmp_path):
    from lscem.io import read_stack

    path = tmp_path / "old.tif"
    stack = np.stack([_slice(k) for k in range(3)])
    with tifffile.TiffWriter(path, bigtiff=True) as w:  # what format 1 wrote, page by page
        for k in range(3):
            info = {"lscem_recording": 1, "index": k, "depth_um": 2.0 * k, "timestamp": 50.0 + k,
                    "spacing": list(SPACING), "dtype": "uint16", "slice_yx": [6, 7]}
            if k == 0:
                info["metadata"] = {"source": {"shape": [3, 6, 7]}}
            w.write(stack[k], photometric="minisblack", contiguous=False, metadata=None,
                    description=json.dumps(info), resolution=(1e4 / SPACING[2], 1e4 / SPACING[1]),
                    resolutionunit="CENTIMETER")
    data, spacing, depths, stamps = read_recording(path)
    np.testing.assert_array_equal(data, stack)
    assert spacing == SPACING and depths == [0.0, 2.0, 4.0] and stamps == [50.0, 51.0, 52.0]
    st = read_stack(path)
    np.testing.assert_array_equal(st.data, stack)
    assert st.spacing == SPACING and st.metadata["depths_um"] == [0.0, 2.0, 4.0]


# --------------------------------------------------------------------------
# the package's import graph
# --------------------------------------------------------------------------


def _import_graph() -> dict[str, set[str]]:
    """Module -> package modules it imports, function-level imports included."""
    root = Path(recording_mod.__file__).parent
    mods = {}
    for f in root.rglob("*.py"):
        parts = list(f.relative_to(root).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        mods[".".join(["lscem", *parts])] = f
    graph: dict[str, set[str]] = {}
    for name, f in mods.items():
        pkg = name if f.name == "__init__.py" else name.rsplit(".", 1)[0]
        deps = set()
        for node in ast.walk(ast.parse(f.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom):
                base = pkg.split(".")[: len(pkg.split(".")) - (node.level - 1)] if node.level else []
                mod = ".".join(base + ([node.module] if node.module else []))
                subs = [f"{mod}.{a.name}" for a in node.names if f"{mod}.{a.name}" in mods]
                deps.update(subs or ([mod] if mod in mods else []))
            elif isinstance(node, ast.Import):
                deps.update(a.name for a in node.names if a.name in mods)
        deps.discard(name)
        graph[name] = deps
    return graph


def test_no_import_cycle_through_the_reader_and_the_recording():
    graph = _import_graph()
    assert "lscem.recording" not in _reachable(graph, "lscem.stackbase")
    for start in ("lscem.io", "lscem.recording", "lscem.stackbase"):
        assert start not in _reachable(graph, start), f"{start} imports itself through {sorted(graph[start])}"
    assert "lscem.io" not in _reachable(graph, "lscem.recording")


def _reachable(graph: dict[str, set[str]], start: str) -> set[str]:
    seen: set[str] = set()
    todo = list(graph[start])
    while todo:
        m = todo.pop()
        if m not in seen:
            seen.add(m)
            todo.extend(graph.get(m, ()))
    return seen


def test_old_names_stay_importable_from_io():
    import lscem.io as io_mod
    import lscem.stackbase as base

    assert io_mod.StackError is base.StackError and io_mod.check_spacing is base.check_spacing
    assert io_mod.SUPPORTED_DTYPES is base.SUPPORTED_DTYPES
    assert io_mod._catch_tifffile_log is base._catch_tifffile_log


def test_extra_slice_fields(tmp_path):
    """A motion-corrected session stores each slice's shift in its slice JSON: read back
    with read_slice_info, invisible to read_recording's pixels; clashes and oversize or
    non-finite extras are refused before anything is written."""
    from lscem.recording import read_slice_info

    path = tmp_path / "rec.tif"
    with Recording(path, shape_yx=(6, 7), dtype=np.uint16, spacing=SPACING) as rec:
        for k in range(3):
            rec.append(_slice(k), depth_um=1.5 * k, timestamp=100.0 + k,
                       extra={"shift_px": [-1234.567, 0.5 * k]})
        for bad, match in (({"index": 9}, "replace the standard"),
                           ({"shift_px": [float("nan"), 0.0]}, "not finite JSON"),
                           ({"note": "x" * 100}, "does not fit")):
            with pytest.raises(RecordingError, match=match):
                rec.append(_slice(3), depth_um=4.5, timestamp=103.0, extra=bad)
        assert rec.count == 3
    stack, _, depths, _ = read_recording(path)
    assert stack.shape == (3, 6, 7) and depths == [0.0, 1.5, 3.0]
    infos = read_slice_info(path)
    assert [i["shift_px"] for i in infos] == [[-1234.567, 0.0], [-1234.567, 0.5], [-1234.567, 1.0]]
    assert [i["index"] for i in infos] == [0, 1, 2]


def test_imagej_opens_a_motion_corrected_recording(tmp_path):
    """``--motion-correct`` adds ``shift_px`` to each slice's JSON tag: the file ImageJ
    opens is still the z-stack of the raw (moved) slices, exactly as acquired."""
    from lscem.phantom import PHANTOM_SPACING, phantom
    from lscem.quality import inject_motion
    from lscem.recording import read_slice_info

    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "lscem.cli", "acquire", "--phantom-shape", "6x64x64",
                        "--interval", "0", "--size", "48x40", "--overview-size", "40x32",
                        "--inject-motion", "1.5,-1", "--motion-correct", "--out", str(out),
                        "--quiet"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    path = out / "recording.tif"
    moved, _ = inject_motion(phantom((6, 64, 64)), drift=(1.5, -1.0), jitter=0.0, seed=0)
    assert all("shift_px" in i for i in read_slice_info(path))
    ij = _imagej(tmp_path, path)
    assert (int(ij["stack"]), int(ij["slices"]), int(ij["frames"]), int(ij["channels"])) == (6, 6, 1, 1)
    assert float(ij["pixelDepth"]) == pytest.approx(PHANTOM_SPACING[0])
    assert ij["planes"] == _planes(moved)  # the raw slices, as the emulator replayed them
