"""The reliability pass: every mistake named before work, no traceback, nothing acquired lost.

Each case was seen by a user (the issue lists them); each test runs the command as the
user did and checks the outcome: a one-line error with exit status 2 before any work, or
the right result.  The full-disk cases inject ENOSPC (and, where the tests run as root
and may mount, use a real 3 MiB tmpfs)."""

from __future__ import annotations

import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import tifffile
from PIL import Image

from lscem.cli import main

SMALL = ["--phantom-shape", "8x48x48", "--size", "48x48", "--overview-size", "48x48",
         "--interval", "0"]


def _cli(*args, cwd=None, timeout=300):
    return subprocess.run([sys.executable, "-m", "lscem.cli", *args], capture_output=True,
                          text=True, timeout=timeout, cwd=cwd)


def _no_temporaries(folder: Path):
    left = [p for p in folder.rglob("*") if ".tmp" in p.name or p.name.startswith(".lscem-")]
    assert not left, left


@pytest.mark.parametrize("args,message", [
    (["--slices", "20"], "the source holds 8 slice(s)"),
    (["--z-step", "1e9"], "beyond the relay's depth range"),
    (["--fifo-depth", "0"], "--fifo-depth: must be an integer in 1..1024"),
    (["--fault", "crc=500"], "500 would never happen"),
    (["--z-step", "0"], "--z-step: must be a number > 0"),
    (["--z-step=-3"], "--z-step: must be a number > 0"),
    (["--z-step", "-3"], "--z-step: must be a number > 0"),
    (["--size", "-5x5"], "size must be positive"),
    (["--spacing", "-1,1,1"], "spacing must be positive"),
    (["--mode", "mip", "--threshold", "100"], "--threshold is nearest's threshold"),
    (["--mode", "nearest", "--threshold", "nan"], "must be a finite number"),
    (["--mode", "mip", "--tf", "1,2"], "--tf is alpha's transfer function"),
    (["--mode", "alpha", "--window", "0,9"], "--window sets the grey modes"),
])
def test_acquire_refuses_before_any_work(tmp_path, args, message):
    out = tmp_path / "o"
    r = _cli("acquire", *SMALL, "--out", str(out), *args)
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert message in r.stderr and "Traceback" not in r.stderr
    assert not (out / "recording.tif").exists()


def test_acquire_output_folder_is_checked(tmp_path):
    f = tmp_path / "somefile.txt"
    f.write_text("x")
    for extra in ([], ["--overwrite"]):
        r = _cli("acquire", *SMALL, "--out", str(f), *extra)
        assert r.returncode == 2 and "is a file, not a folder" in r.stderr
    r = _cli("acquire", *SMALL, "--out", "/proc/x")
    assert r.returncode == 2 and "cannot write in /proc" in r.stderr
    assert "Traceback" not in r.stderr


def test_help_shows_defaults_in_the_input_form():
    r = _cli("acquire", "--help")
    assert "default 512x512" in r.stdout and "(512, 512)" not in r.stdout
    r = _cli("render", "--help")
    assert "(512, 512)" not in r.stdout


def test_quiet_keeps_the_summary(tmp_path):
    r = _cli("acquire", *SMALL, "--out", str(tmp_path / "q"), "--quiet")
    assert r.returncode == 0, r.stderr
    lines = [ln for ln in r.stdout.splitlines() if ln.strip()]
    assert len(lines) == 1 and "8/8 slices in" in lines[0]


def test_a_one_slice_phantom_renders(tmp_path):
    r = _cli("render", "--phantom-shape", "1x32x40", "--size", "40x32", "-o", str(tmp_path / "a.npy"))
    assert r.returncode == 0, r.stderr
    from lscem.phantom import phantom

    np.testing.assert_array_equal(np.load(tmp_path / "a.npy"),
                                  phantom((1, 32, 40))[0].astype(np.float32))


def test_a_tiny_step_is_refused_at_once():
    t = time.monotonic()
    r = _cli("render", "--phantom-shape", "8x64x64", "--step", "1e-6", "-o", "/dev/null")
    assert r.returncode == 2 and "MAX_SAMPLES_PER_RAY" in r.stderr
    assert time.monotonic() - t < 60


def test_out_of_order_is_reported_as_such(tmp_path):
    out = tmp_path / "f"
    r = _cli("acquire", *SMALL, "--out", str(out), "--fault", "out_of_order=3")
    assert r.returncode == 0, r.stderr
    rep = json.loads((out / "session.json").read_text())
    kinds = [f["kind"] for f in rep["faults"]]
    assert "out_of_order" in kinds, rep["faults"]
    assert "duplicate" not in kinds


def test_every_relay_fault_is_on_a_slice_line(tmp_path):
    out = tmp_path / "r"
    r = _cli("acquire", *SMALL, "--out", str(out), "--fault", "relay_no_ack=1,4")
    assert r.returncode == 0, r.stderr
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("slice")]
    assert sum("relay:relay_no_ack" in ln for ln in lines) == 2, r.stdout
    rep = json.loads((out / "session.json").read_text())
    assert sum(f["kind"] == "relay_no_ack" for f in rep["faults"]) == 2


def test_two_interrupts_end_with_a_report(tmp_path):
    """SIGINT twice, 50 ms apart: exit 130, the report written, no traceback, no
    temporary file left."""
    out = tmp_path / "i"
    p = subprocess.Popen([sys.executable, "-m", "lscem.cli", "acquire", "--phantom-shape",
                          "30x48x48", "--size", "48x48", "--overview-size", "48x48",
                          "--interval", "0.2", "--out", str(out)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        seen = ""
        deadline = time.monotonic() + 120
        while "slice    2/30" not in seen and time.monotonic() < deadline:
            line = p.stdout.readline()
            if not line:
                break
            seen += line
        p.send_signal(signal.SIGINT)
        time.sleep(0.05)
        p.send_signal(signal.SIGINT)
        stdout, stderr = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130, (p.returncode, stderr)
    assert "Traceback" not in stderr
    rep = json.loads((out / "session.json").read_text())
    assert rep["interrupted"] is True
    n = rep["totals"]["slices"]
    assert 2 <= n < 30
    assert tifffile.imread(out / "recording.tif").shape[0] == n
    _no_temporaries(out)


def _acquire_in_process(tmp_path, monkeypatch, args):
    out = tmp_path / "d"
    status = main(["acquire", *args, "--out", str(out), "--quiet"])
    return status, out


def test_optional_outputs_give_way_on_a_full_disk(tmp_path, monkeypatch, capsys):
    """Little free space: the live PNGs, overview and animation give way, the recording
    keeps every slice, the report says what was lost; exit 1."""
    import lscem.session_outputs as so

    real = shutil.disk_usage
    # room for the next slice of the recording and the report, not for the rest of the
    # recording and the optional outputs on top (48x48 uint16 slices)
    free = 48 * 48 * 2 + so.RECORD_PAGE_OVERHEAD + so.REPORT_RESERVE + 1000

    def nearly_full(path):
        u = real(path)
        return type(u)(u.total, u.total - free, free)

    monkeypatch.setattr(shutil, "disk_usage", nearly_full)
    status, out = _acquire_in_process(tmp_path, monkeypatch, SMALL)
    err = capsys.readouterr().err
    assert status == 1 and "gave up live" in err
    rep = json.loads((out / "session.json").read_text())
    lost = {x["output"] for x in rep["lost"]}
    assert {"live", "animation"} <= lost
    assert rep["totals"]["slices"] == 8
    assert tifffile.imread(out / "recording.tif").shape[0] == 8
    assert not list((out / "slices").glob("*.png")) if (out / "slices").exists() else True
    _no_temporaries(out)


def test_a_failing_png_write_is_recorded_and_cleaned_up(tmp_path, monkeypatch, capsys):
    """ENOSPC in the middle of the live PNGs: that output stops, nothing half-written
    stays, the rest goes on."""
    calls = {"n": 0}
    save = Image.Image.save

    def flaky_save(self, fp, *a, **k):
        if str(fp).endswith(".png") and "acc-" in str(fp):
            calls["n"] += 1
            if calls["n"] >= 3:
                with open(fp, "wb") as fh:
                    fh.write(b"\x89PNG partial")
                raise OSError(errno.ENOSPC, "No space left on device")
        return save(self, fp, *a, **k)

    monkeypatch.setattr(Image.Image, "save", flaky_save)
    status, out = _acquire_in_process(tmp_path, monkeypatch, SMALL)
    assert status == 1
    rep = json.loads((out / "session.json").read_text())
    assert [x["output"] for x in rep["lost"]] == ["live"]
    assert "disk is full" in rep["lost"][0]["reason"]
    assert len(list((out / "slices").glob("acc-*.png"))) == 2
    assert (out / "accumulation.gif").is_file() and (out / "overview.png").is_file()
    _no_temporaries(out)


def _mount_tmpfs(where: Path, size: str) -> bool:
    if os.geteuid() != 0 or shutil.which("mount") is None:
        return False
    where.mkdir(parents=True, exist_ok=True)
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)],
                       capture_output=True, text=True)
    return r.returncode == 0


def test_a_really_full_disk(tmp_path):
    """The issue's case on a real 3 MiB tmpfs: 40 slices of 256x256 do not fit."""
    mnt = tmp_path / "mnt"
    if not _mount_tmpfs(mnt, "3M"):
        pytest.skip("cannot mount a tmpfs here (needs root and mount privileges)")
    try:
        out = mnt / "o"
        r = _cli("acquire", "--phantom-shape", "40x256x256", "--size", "128x128",
                 "--overview-size", "64x64", "--interval", "0", "--out", str(out), "--quiet")
        assert r.returncode == 1, (r.returncode, r.stderr)
        assert "Traceback" not in r.stderr
        rep = json.loads((out / "session.json").read_text())
        kept = tifffile.imread(out / "recording.tif").shape[0]
        assert kept == rep["totals"]["recorded"] >= 12     # the recording went on longest
        assert "disk is full" in rep["error"]["message"]
        assert rep["lost"] or rep["error"]
        _no_temporaries(out)
    finally:
        subprocess.run(["umount", str(mnt)], capture_output=True)


def test_render_png_equals_the_last_live_png(tmp_path):
    """The same data, view and window give the same picture in render and acquire."""
    from lscem.phantom import phantom

    stack = phantom((6, 64, 64))
    src = tmp_path / "crop.tif"
    tifffile.imwrite(src, stack, imagej=True, resolution=(2.0, 2.0),
                     metadata={"spacing": 3.0, "unit": "um", "axes": "ZYX"})
    out = tmp_path / "s"
    r = _cli("acquire", "--source", str(src), "--mode", "mip", "--size", "64x64", "--interval",
             "0", "--out", str(out), "--quiet", "--no-overview")
    assert r.returncode == 0, r.stderr
    r2 = _cli("render", str(src), "--mode", "mip", "--size", "64x64", "-o", str(tmp_path / "r.png"))
    assert r2.returncode == 0, r2.stderr
    live = np.asarray(Image.open(out / "slices" / "acc-0006.png"))
    full = np.asarray(Image.open(tmp_path / "r.png"))
    np.testing.assert_array_equal(live, full)


def test_render_tf_from_the_session_report(tmp_path):
    """--tf-from takes the session's transfer function: the full render's PNG equals the
    last live image of an alpha session."""
    out = tmp_path / "a"
    r = _cli("acquire", *SMALL, "--mode", "alpha", "--out", str(out), "--quiet", "--no-overview")
    assert r.returncode == 0, r.stderr
    rep = json.loads((out / "session.json").read_text())
    assert len(rep["mode_kw"]["tf"]["points"]) >= 2 and rep["display"]["window"] is None
    r2 = _cli("render", str(out / "recording.tif"), "--mode", "alpha", "--size", "48x48",
              "--tf-from", str(out / "session.json"), "-o", str(tmp_path / "r.png"))
    assert r2.returncode == 0, r2.stderr
    live = np.asarray(Image.open(out / "slices" / "acc-0008.png")).astype(int)
    full = np.asarray(Image.open(tmp_path / "r.png")).astype(int)
    assert np.abs(live - full).max() <= 1        # accumulation vs full render: float rounding


def test_bench_records_go_under_the_current_folder(tmp_path):
    r = _cli("bench", "--only", "empty-kernel", "--no-native", "--reps", "1", "--warmup", "0",
             cwd=tmp_path, timeout=600)
    assert r.returncode == 0, r.stderr
    recs = list((tmp_path / "lscem-out" / "bench").glob("*.json"))
    assert len(recs) == 1


@pytest.mark.parametrize("mode", ["mip", "alpha"])
def test_raw_live_frames_check_the_accumulation_from_the_files(tmp_path, runtime, mode):
    """--raw: live.tif holds the live image after every slice as float32 pages (alpha:
    R, G, B, A planes), equal to full renders of the recording's first slices."""
    import lscem

    out = tmp_path / "raw"
    r = _cli("acquire", *SMALL, "--rotate", "30,20,0", "--mode", mode, "--raw", "--out",
             str(out), "--quiet", "--no-overview")
    assert r.returncode == 0, r.stderr
    rep = json.loads((out / "session.json").read_text())
    assert rep["outputs"]["raw"] == str(out / "live.tif")
    pages = tifffile.imread(out / "live.tif")
    planes = 4 if mode == "alpha" else 1
    assert pages.shape == (8 * planes, 48, 48) and pages.dtype == np.float32
    with tifffile.TiffFile(out / "recording.tif") as t:
        stack = t.asarray()
    spacing = tuple(rep["spacing"])
    kw = {"tf": lscem.TransferFunction.from_json(rep["mode_kw"]["tf"])} if mode == "alpha" else {}
    rr = lscem.Renderer(runtime=runtime)
    view = lscem.View(rotate=(30, 20, 0), size=(48, 48))
    for k in (2, 5, 8):
        f = rr.render(lscem.Volume(stack[:k], spacing, global_nz=8), view, mode, **kw)
        got = pages[(k - 1) * planes:k * planes]
        want = np.moveaxis(f.image, -1, 0) if mode == "alpha" else f.image[None]
        tol = 1e-5 if mode == "alpha" else 1e-5 * 4095
        assert np.max(np.abs(got - want)) <= tol, k
