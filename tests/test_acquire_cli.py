"""Tests of ``lscem acquire`` (run in-process through :func:`lscem.cli.main`)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from lscem import cli
from lscem.phantom import PHANTOM_SPACING, phantom
from lscem.recording import read_recording

TINY = ["--interval", "0", "--phantom-shape", "6x64x64", "--size", "48x40",
        "--overview-size", "40x32"]


def acquire(tmp_path, *extra, out="out"):
    return cli.main(["acquire", *TINY, "--out", str(tmp_path / out), *extra])


def test_acquire_writes_every_output(tmp_path, capsys):
    assert acquire(tmp_path) == 0
    cap = capsys.readouterr()
    out = tmp_path / "out"
    # one progress line per slice: index, depth, capture/render ms, faults
    lines = [ln for ln in cap.out.splitlines() if ln.startswith("slice ")]
    assert len(lines) == 6
    assert all("capture" in ln and "render" in ln and "faults" in ln for ln in lines)
    assert "z     3.00 µm" in lines[1]
    # the recording is the phantom, bit for bit, with its depths
    data, spacing, depths, _ = read_recording(out / "recording.tif")
    np.testing.assert_array_equal(data, phantom((6, 64, 64)))
    assert spacing == pytest.approx(PHANTOM_SPACING)
    assert depths == pytest.approx([3.0 * k for k in range(6)])
    # the live image after every slice, the overview and the animation
    for k in range(1, 7):
        with Image.open(out / "slices" / f"acc-{k:04d}.png") as im:
            assert im.size == (48, 40)
        # mip has a depth: the depth-coded live image, with its colour bar below
        with Image.open(out / "slices" / f"depth-{k:04d}.png") as im:
            assert im.mode == "RGB" and im.size[0] == 48 and im.size[1] > 40
    with Image.open(out / "overview.png") as im:            # depth-coded, bar below
        assert im.mode == "RGB" and im.size[0] == 40 and im.size[1] > 32
    with Image.open(out / "accumulation.gif") as gif:       # of the depth-coded frames
        assert gif.format == "GIF" and gif.size[0] == 48 and gif.n_frames == 6
    with Image.open(out / "newest.png") as im:              # the last slice as acquired
        assert im.size == (64, 64)
        np.testing.assert_array_equal(
            np.asarray(im), np.rint(np.clip(data[-1] / 4095.0, 0, 1) * 255).astype(np.uint8))
    for name in ("side.png", "montage.png"):
        assert (out / name).is_file()
    assert not list(out.rglob("*.tmp*"))
    rep = json.loads((out / "session.json").read_text())
    assert rep["lscem_session"] == 1 and rep["error"] is None
    assert rep["totals"]["slices"] == 6 and rep["totals"]["complete"]
    assert rep["totals"]["slices_per_s"] > 0
    assert rep["config"]["interval_s"] == 0 and rep["config"]["step_um"] == 3.0
    assert rep["source"]["source"] == "phantom"
    assert len(rep["slices"]) == 6
    assert {"capture_ms", "transfer_ms", "record_ms", "render_ms", "timestamp"} <= set(
        rep["slices"][0])
    assert set(rep["outputs"]) >= {"recording", "report", "slices", "depth_slices", "newest",
                                   "side", "overview", "animation", "montage"}
    assert len(rep["outputs"]["slices"]) == len(rep["outputs"]["depth_slices"]) == 6
    assert "coalesced_updates" in rep["renders"]
    assert rep["devices"]["imager"]["usb"]["idProduct"] == 1


def test_acquire_refuses_to_overwrite_a_recording(tmp_path, capsys):
    assert acquire(tmp_path, "--quiet") == 0
    capsys.readouterr()
    assert acquire(tmp_path, "--quiet") == 2
    err = capsys.readouterr().err
    assert "recording.tif exists" in err and "--overwrite" in err
    assert acquire(tmp_path, "--quiet", "--overwrite", "--slices", "3") == 0
    assert read_recording(tmp_path / "out" / "recording.tif")[0].shape[0] == 3
    # stale images of the earlier, longer session are gone
    assert sorted(p.name for p in (tmp_path / "out" / "slices").iterdir()) == [
        "acc-0001.png", "acc-0002.png", "acc-0003.png",
        "depth-0001.png", "depth-0002.png", "depth-0003.png"]


def test_fatal_fault_exits_nonzero_and_keeps_outputs(tmp_path, capsys):
    rc = acquire(tmp_path, "--fault", "disconnect=3")
    cap = capsys.readouterr()
    assert rc == 1
    err = [ln for ln in cap.err.splitlines() if ln.strip()]
    assert len(err) == 1
    assert err[0].startswith("lscem: error: DeviceDisconnectedError:")
    assert "kept the 3 completed slice(s) of 6" in err[0]
    out = tmp_path / "out"
    data, _, _, _ = read_recording(out / "recording.tif")
    np.testing.assert_array_equal(data, phantom((6, 64, 64))[:3])
    assert [p.name for p in sorted((out / "slices").glob("acc-*"))] == [
        "acc-0001.png", "acc-0002.png", "acc-0003.png"]
    assert (out / "overview.png").is_file() and (out / "accumulation.gif").is_file()
    rep = json.loads((out / "session.json").read_text())
    assert rep["error"]["type"] == "DeviceDisconnectedError"
    assert rep["totals"]["slices"] == 3


def test_recovered_faults_are_shown_and_reported(tmp_path, capsys):
    assert acquire(tmp_path, "--fault", "crc=1", "--fault", "stall=2,4",
                   "--fault", "relay_no_ack=3") == 0
    cap = capsys.readouterr()
    lines = [ln for ln in cap.out.splitlines() if ln.startswith("slice ")]
    assert "crc(re-requested)" in lines[1] and "stall(re-requested)" in lines[2]
    rep = json.loads((tmp_path / "out" / "session.json").read_text())
    kinds = rep["totals"]["faults_by_kind"]
    assert kinds["crc"] == 1 and kinds["stall"] == 2 and kinds["relay_no_ack"] == 1
    assert {f["kind"] for f in rep["injected"]} == {"crc", "stall", "relay_no_ack"}
    data, _, _, _ = read_recording(tmp_path / "out" / "recording.tif")
    np.testing.assert_array_equal(data, phantom((6, 64, 64)))


def test_replay_a_stack_file(tmp_path):
    rng = np.random.default_rng(3)
    stack = rng.integers(0, 256, (5, 40, 36), dtype=np.uint8)
    src = tmp_path / "stack.npy"
    np.save(src, stack)
    rc = cli.main(["acquire", "--source", str(src), "--spacing", "2,0.5,0.5", "--interval",
                   "0", "--size", "36x40", "--no-overview", "--quiet", "--pacing", "stream",
                   "--mode", "average", "--out", str(tmp_path / "out")])
    assert rc == 0
    data, spacing, depths, _ = read_recording(tmp_path / "out" / "recording.tif")
    np.testing.assert_array_equal(data, stack)
    assert spacing == pytest.approx((2.0, 0.5, 0.5))
    assert depths == pytest.approx([0, 2, 4, 6, 8])
    rep = json.loads((tmp_path / "out" / "session.json").read_text())
    assert rep["config"]["bits"] == 8 and rep["config"]["mode"] == "average"
    assert not (tmp_path / "out" / "overview.png").exists()


def test_usage_errors(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["acquire", "--fault", "gremlins=3"])
    assert e.value.code == 2
    assert "--fault must be KIND=N" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["acquire", "--fault", "crc=x"])
    assert cli.main(["acquire", "--source", "usb", "--fault", "crc=1",
                     "--out", str(tmp_path / "u")]) == 2
    assert "do not apply to --source usb" in capsys.readouterr().err
    assert cli.main(["acquire", "--source", str(tmp_path / "missing.tif"),
                     "--out", str(tmp_path / "m")]) == 2
    assert "no such file" in capsys.readouterr().err


def test_usb_without_hardware_is_one_clear_line(tmp_path, capsys):
    rc = cli.main(["acquire", "--source", "usb", "--out", str(tmp_path / "u")])
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert rc == 1 and len(err) == 1
    assert err[0].startswith("lscem: error: no LSCEM imager")
    assert not (tmp_path / "u" / "recording.tif").exists()
