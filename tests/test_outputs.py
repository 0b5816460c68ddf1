"""What `lscem render` writes, by extension, and the one display-window rule.

References: the Frame the API renders for the same input (the float outputs must hold
Frame.image and Frame.depth exactly), the window rule written out by hand, PIL/tifffile/
NumPy reading the files back."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import tifffile
from PIL import Image

import lscem
from lscem import outputs
from lscem.phantom import PHANTOM_SPACING

ARGS = ["--phantom-shape", "8x48x56", "--size", "56x48", "--rotate", "30,20,0"]


def _cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "lscem.cli", *args], capture_output=True,
                          text=True, timeout=300, cwd=cwd)


@pytest.fixture(scope="module")
def frames(runtime):
    vol = lscem.Volume(lscem.phantom((8, 48, 56)), PHANTOM_SPACING)
    view = lscem.View(rotate=(30, 20, 0), size=(56, 48))
    r = lscem.Renderer(runtime=runtime)
    return {m: r.render(vol, view, m) for m in ("mip", "nearest", "alpha")}


@pytest.mark.parametrize("mode", ["mip", "nearest", "alpha"])
@pytest.mark.parametrize("ext", [".npy", ".tif", ".TIFF"])
def test_float_outputs_hold_the_frame_exactly(tmp_path, frames, mode, ext):
    out = tmp_path / f"r{ext}"
    r = _cli("render", *ARGS, "--mode", mode, "-o", str(out), "--json")
    assert r.returncode == 0, r.stderr
    rec = json.loads(r.stdout.strip().splitlines()[-1])
    assert rec["outputs"] == [str(out)]
    f = frames[mode]
    got = np.load(out) if ext == ".npy" else tifffile.imread(out)
    assert got.dtype == np.float32
    if mode == "nearest":
        np.testing.assert_array_equal(got[0], f.image)
        np.testing.assert_array_equal(got[1], f.depth)          # NaN where no hit
    elif mode == "alpha":
        want = f.image if ext == ".npy" else np.moveaxis(f.image, -1, 0)
        np.testing.assert_array_equal(got, want)
    else:
        np.testing.assert_array_equal(got, f.image)
    if ext != ".npy":
        with tifffile.TiffFile(out) as t:
            assert t.is_imagej


def test_png_is_the_display_image_through_the_window(tmp_path, frames):
    out = tmp_path / "r.png"
    r = _cli("render", *ARGS, "-o", str(out), "--json")
    assert r.returncode == 0, r.stderr
    rec = json.loads(r.stdout.strip().splitlines()[-1])
    assert rec["window"] == [0.0, 4095.0]           # the 12-bit phantom's full scale
    im = Image.open(out)
    png = np.asarray(im)
    want = np.rint(np.clip(frames["mip"].image / 4095.0, 0, 1) * 255).astype(np.uint8)
    np.testing.assert_array_equal(png, want)
    assert json.loads(im.text["lscem"])["window"] == [0.0, 4095.0]
    # --window changes the mapping
    r = _cli("render", *ARGS, "-o", str(out), "--window", "1000,3000")
    assert r.returncode == 0, r.stderr
    want = np.rint(np.clip((frames["mip"].image - 1000) / 2000.0, 0, 1) * 255).astype(np.uint8)
    np.testing.assert_array_equal(np.asarray(Image.open(out)), want)


def test_default_window_rule():
    assert outputs.default_window(np.array([[0, 200]], np.uint8)) == (0.0, 255.0)
    assert outputs.default_window(np.array([[0, 4095]], np.uint16)) == (0.0, 4095.0)
    assert outputs.default_window(np.array([[0, 4096]], np.uint16)) == (0.0, 65535.0)
    x = np.linspace(-1.0, 9.0, 100_001, dtype=np.float32).reshape(1, 1, -1)
    lo, hi = outputs.default_window(x)
    assert lo == pytest.approx(-1.0) and hi == pytest.approx(np.percentile(x, 99.9), rel=1e-6)


@pytest.mark.parametrize("target,message", [
    ("x.txt", "unknown output type '.txt'"),
    ("noext", "unknown output type '(no extension)'"),
    ("/proc/x.png", "cannot write in /proc"),
])
def test_bad_outputs_fail_before_any_work(tmp_path, target, message):
    r = _cli("render", *ARGS, "-o", target, cwd=tmp_path)
    assert r.returncode == 2 and message in r.stderr and "Traceback" not in r.stderr
    assert "building" not in r.stdout


def test_a_folder_and_dev_null(tmp_path):
    r = _cli("render", *ARGS, "-o", str(tmp_path))
    assert r.returncode == 2 and "is a folder" in r.stderr
    r = _cli("render", *ARGS, "-o", "/dev/null", "--json")
    assert r.returncode == 0, r.stderr
    rec = json.loads(r.stdout.strip().splitlines()[-1])
    assert rec["output"] == "/dev/null" and rec["outputs"] == [] and rec["samples"] > 0


@pytest.mark.parametrize("args,message", [
    (["--mode", "mip", "--threshold", "100"], "--threshold is nearest's threshold"),
    (["--mode", "nearest", "--threshold", "nan"], "must be a finite number"),
    (["--mode", "nearest", "--threshold", "inf"], "must be a finite number"),
    (["--mode", "mip", "--tf", "1,2"], "--tf is alpha's transfer function"),
    (["--mode", "alpha", "--window", "0,10"], "--window sets the grey modes"),
    (["--mode", "alpha", "--tf", "5,1"], "--tf needs LO < HI"),
    (["--mode", "alpha", "--tf", "1,2,3"], "OPACITY must be in (0, 1]"),
    (["--mode", "alpha", "--tf", "a,b"], "--tf takes LO,HI[,OPACITY]"),
    (["--window", "5,1"], "--window needs LO < HI"),
])
def test_mode_options_are_checked(tmp_path, args, message):
    r = _cli("render", *ARGS, *args, "-o", str(tmp_path / "x.png"))
    assert r.returncode == 2 and message in r.stderr and "Traceback" not in r.stderr


def test_tf_flag_and_file(tmp_path):
    r = _cli("render", *ARGS, "--mode", "alpha", "--tf", "800,3000,0.5", "-o",
             str(tmp_path / "a.npy"), "--json")
    assert r.returncode == 0, r.stderr
    rec = json.loads(r.stdout.strip().splitlines()[-1])
    tf = lscem.TransferFunction.from_json(rec["tf"])
    want = lscem.TransferFunction.ramp(800, 3000, opacity=0.5, unit=min(PHANTOM_SPACING))
    assert (tf.lo, tf.hi, tf.unit) == (want.lo, want.hi, want.unit)
    np.testing.assert_allclose(tf.table, want.table)
    (tmp_path / "tf.json").write_text(json.dumps(rec["tf"]))
    r2 = _cli("render", *ARGS, "--mode", "alpha", "--tf", str(tmp_path / "tf.json"), "-o",
              str(tmp_path / "b.npy"))
    assert r2.returncode == 0, r2.stderr
    np.testing.assert_array_equal(np.load(tmp_path / "a.npy"), np.load(tmp_path / "b.npy"))
    (tmp_path / "bad.json").write_text('{"points": [[1, 0, 0, 0, 0]]}')
    r3 = _cli("render", *ARGS, "--mode", "alpha", "--tf", str(tmp_path / "bad.json"))
    assert r3.returncode == 2 and "at least 2 rows" in r3.stderr


def test_transfer_function_json_round_trip():
    tf = lscem.TransferFunction.ramp(10, 90, opacity=0.2, unit=0.7)
    back = lscem.TransferFunction.from_json(json.loads(json.dumps(tf.to_json())))
    assert (back.lo, back.hi, back.unit) == (tf.lo, tf.hi, tf.unit)
    np.testing.assert_allclose(back.table, tf.table, rtol=0, atol=1e-12)
    uneven = lscem.TransferFunction.from_json(
        {"unit_um": 1, "points": [[0, 0, 0, 0, 0], [1, 1, 1, 1, 0.5], [4, 1, 0, 0, 1]]})
    assert uneven.lo == 0 and uneven.hi == 4
    u = np.linspace(0, 4, uneven.table.shape[0])
    np.testing.assert_allclose(uneven.table[:, 3], np.interp(u, [0, 1, 4], [0, 0.5, 1]), atol=1e-12)
    for bad, msg in [({"points": [[0, 0, 0, 0, 0], [0, 1, 1, 1, 1]]}, "increase"),
                     ({"points": [[0, 0, 0, 0, 0], [1, 2, 1, 1, 1]]}, r"\[0, 1\]"),
                     ({"unit_um": -1, "points": [[0, 0, 0, 0, 0], [1, 1, 1, 1, 1]]}, "unit")]:
        with pytest.raises(ValueError, match=msg):
            lscem.TransferFunction.from_json(bad)


def test_remove_temporaries_takes_only_atomic_writes_leftovers(tmp_path):
    """What a write interrupted inside atomic_write leaves is swept; the files beside it
    stay (the session's outputs close with this, tests/test_reliability.py's two
    interrupts)."""
    from lscem import outputs

    keep = [tmp_path / "acc-0003.png", tmp_path / ".hidden", tmp_path / "tmp.png"]
    for p in keep:
        p.write_bytes(b"x")
    left = tmp_path / ".acc-0003.4oehw8ou.tmp.png"
    left.write_bytes(b"partial")
    (tmp_path / "sub").mkdir()
    deeper = tmp_path / "sub" / ".x.abc.tmp.png"
    deeper.write_bytes(b"x")
    assert outputs.remove_temporaries(tmp_path) == [left]
    assert not left.exists() and deeper.exists() and all(p.exists() for p in keep)


def test_atomic_write_leaves_nothing_when_the_writer_fails(tmp_path):
    from lscem import outputs

    def boom(tmp):
        tmp.write_bytes(b"half")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        outputs.atomic_write(tmp_path / "a.png", boom)
    assert list(tmp_path.iterdir()) == []


def test_session_outputs_close_sweeps_interrupted_writes(tmp_path):
    from lscem.session_outputs import SessionOutputs

    outs = SessionOutputs(tmp_path / "o", window=(0, 4095), image_shape=(8, 8), slices=3,
                          slice_bytes=128, recorded=lambda: 1, mode="mip")
    outs.live(np.zeros((8, 8), np.float32), 1)
    left = outs.slices_dir / ".acc-0002.k2j3h4g5.tmp.png"
    left.write_bytes(b"half a png")
    outs.close()
    assert not left.exists() and (outs.slices_dir / "acc-0001.png").is_file()
