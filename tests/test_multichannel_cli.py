"""--channels end to end (issue 13, part 2): lscem render, acquire and view of 2-3
channels; the Session over the emulator with 2 and 3 channels."""

from __future__ import annotations

import asyncio
import json

import numpy as np
import pytest
import tifffile
from PIL import Image

import lscem
from lscem.channels import ChannelSettings
from lscem.io import read_channels
from lscem.multichannel import render_channels
from lscem.recording import read_recording, recording_channels

from conftest import shared_data_dir, smooth_volume
from test_multichannel import blend_ref

SPACING = (2.0, 0.5, 0.5)


def write_hyperstack(path, data, spacing=SPACING):
    """(c, z, y, x) as an ImageJ hyperstack with its voxel size."""
    tifffile.imwrite(path, np.ascontiguousarray(data.transpose(1, 0, 2, 3)), imagej=True,
                     metadata={"axes": "ZCYX", "spacing": spacing[0], "unit": "um"},
                     resolution=(1 / spacing[2], 1 / spacing[1]))


def make_channels(c=2, shape=(8, 40, 48)):
    return np.stack([smooth_volume(shape, np.uint16, seed=30 + k) for k in range(c)])


class _Run:
    def __init__(self, rc, out, err):
        self.returncode, self.stdout, self.stderr = rc, out, err


@pytest.fixture
def cli(capsys):
    from lscem.cli.main import main

    def run(*args):
        capsys.readouterr()
        try:
            rc = main([str(a) for a in args])
        except SystemExit as e:
            rc = e.code
        got = capsys.readouterr()
        return _Run(rc, got.out, got.err)

    return run


@pytest.fixture(scope="module")
def stack2(tmp_path_factory):
    p = tmp_path_factory.mktemp("mc") / "two.tif"
    data = make_channels(2)
    write_hyperstack(p, data)
    return p, data


def test_render_channels_png_and_floats(tmp_path, cli, stack2):
    path, data = stack2
    common = ["--size", "48x40", "--rotate", "15,10,0"]
    for mode in ("mip", "average", "nearest"):
        png, npy = tmp_path / f"{mode}.png", tmp_path / f"{mode}.npy"
        wins = ["--window", "0,4095", "--window", "500,3000"] if mode != "nearest" else []
        r = cli("render", path, "--channels", "1,0", "--colors", "red,#00ffff", "--mode", mode,
                *wins, *common, "-o", png, "--json")
        assert r.returncode == 0, r.stderr
        rec = json.loads(r.stdout)
        assert rec["n_channels"] == 2 and [c["index"] for c in rec["channels"]] == [1, 0]
        assert rec["settings"]["channels"][0]["colour"] == "red"
        assert all(c["kernel_ms"]["median"] > 0 for c in rec["channels"])
        r = cli("render", path, "--channels", "1,0", "--colors", "red,#00ffff", "--mode", mode,
                *wins, *common, "-o", npy)
        assert r.returncode == 0, r.stderr
        arr = np.load(npy)
        singles = []
        for k in (1, 0):
            one = tmp_path / f"{mode}-{k}.npy"
            r = cli("render", path, "--channel", k, "--mode", mode, *common, "-o", one)
            assert r.returncode == 0, r.stderr
            singles.append(np.load(one))
        if mode == "nearest":
            assert arr.shape == (2, 2, 40, 48)
            for k in range(2):
                np.testing.assert_array_equal(arr[0, k], singles[k][0])   # values
                np.testing.assert_array_equal(arr[1, k], singles[k][1])   # depths
            images = [s[0] for s in singles]
            # no --window: each channel of the blend its own 0.1th..99.9th percentile
            windows = [tuple(np.percentile(data[c].astype(np.float64), (0.1, 99.9)))
                       for c in (1, 0)]
        else:
            assert arr.shape == (2, 40, 48)
            for k in range(2):
                np.testing.assert_array_equal(arr[k], singles[k])
            images = singles
            windows = [(0.0, 4095.0), (500.0, 3000.0)]
        ref = blend_ref(images, [(1, 0, 0), (0, 1, 1)], windows)
        with Image.open(png) as im:
            assert im.mode == "RGB"
            pic = np.asarray(im)
        np.testing.assert_array_equal(pic, np.rint(ref * 255).astype(np.uint8))
    tif = tmp_path / "m.tif"
    assert cli("render", path, "--channels", "0,1", *common, "-o", tif).returncode == 0
    with tifffile.TiffFile(tif) as t:
        assert t.series[0].axes == "CYX" and t.series[0].shape == (2, 40, 48)


def test_render_one_channel_unchanged(tmp_path, cli, stack2):
    path, _ = stack2
    for mode in ("mip", "nearest"):
        a, b = tmp_path / f"a-{mode}.npy", tmp_path / f"b-{mode}.npy"
        assert cli("render", path, "--channel", 1, "--mode", mode, "-o", a).returncode == 0
        assert cli("render", path, "--channels", 1, "--colors", "grey", "--mode", mode,
                   "-o", b).returncode == 0
        x, y = np.load(a), np.load(b)
        y = y[:, 0] if mode == "nearest" else y[0]
        assert x.tobytes() == y.tobytes()


def test_render_and_acquire_alpha_several_channels(tmp_path, cli, stack2):
    """Alpha with several channels: the kernels merge them per sample (one launch);
    --shade with several channels is the usage error that is left."""
    path, data = stack2
    npy = tmp_path / "a.npy"
    tf = ["--tf", "800,3500,0.3", "--tf", "500,3000,0.2"]
    r = cli("render", path, "--channels", "0,1", "--mode", "alpha", "--size", "48x40",
            "--rotate", "15,10,0", *tf, "-o", npy)
    assert r.returncode == 0, r.stderr
    got = np.load(npy)
    assert got.shape == (40, 48, 4) and got[..., 3].max() > 0.2
    ramp = lscem.TransferFunction.ramp          # a ramp on the command line is grey
    s = ChannelSettings.build([0, 1], tfs=[
        ramp(800, 3500, opacity=0.3, unit=min(SPACING), colour="grey"),
        ramp(500, 3000, opacity=0.2, unit=min(SPACING), colour="grey")])
    cf = render_channels(lscem.Renderer(), data, lscem.View(rotate=(15, 10, 0), size=(48, 40)),
                         "alpha", s, spacing=SPACING)
    np.testing.assert_allclose(got, cf.frames[0].image, rtol=0, atol=1e-6)
    r = cli("render", path, "--channels", "0,1", "--mode", "alpha", "--shade", "-o",
            tmp_path / "s.png")
    assert r.returncode == 2 and "--shade with --mode alpha takes one channel" in r.stderr
    assert not (tmp_path / "s.png").exists()
    out = tmp_path / "acq"
    r = cli("acquire", "--source", path, "--channels", "0,1", "--mode", "alpha", "--interval",
            "0", "--size", "48x40", "--overview-size", "48x40", "--out", out, "--quiet",
            "--no-quality")
    assert r.returncode == 0, r.stderr
    with Image.open(out / "slices" / "acc-0008.png") as im:
        assert im.mode == "RGB" and np.asarray(im).any()


@pytest.mark.parametrize("c", [2, 3])
def test_session_over_the_emulator(tmp_path, runtime, c):
    from lscem.session import Session, SessionConfig, open_emulated

    data = make_channels(c, shape=(6, 32, 40))
    s = ChannelSettings.build(range(c), windows=[(0, 4095), (200, 3500), (0, 3000)][:c])
    view = lscem.View(rotate=(10.0, 0.0, 0.0), size=(40, 32))
    cfg = SessionConfig(slices=6, interval_s=0.0, step_um=SPACING[0], pixel_um=SPACING[1:],
                        bits=12, view=view, mode="mip", channels=s,
                        overview_view=lscem.View(rotate=(30.0, 20.0, 0.0), size=(40, 32)))
    r = lscem.Renderer(runtime=runtime)
    rig = open_emulated(data, interval_s=0.0, step_um=SPACING[0])
    with rig:
        ses = Session(rig.imager, rig.relay, tmp_path / "rec.tif", cfg, renderer=r)
        rep = ses.run()
    assert rep["error"] is None and rep["render_error"] is None
    assert rep["totals"]["slices"] == 6
    assert rep["channels"]["count"] == c and rep["channels"]["quality_channel"] == 0
    assert rep["config"]["channels"][1]["window"] == [200.0, 3500.0]
    assert recording_channels(tmp_path / "rec.tif") == c
    st, sp, _, _ = read_recording(tmp_path / "rec.tif")
    np.testing.assert_array_equal(st, data)
    with tifffile.TiffFile(tmp_path / "rec.tif") as t:
        assert t.is_imagej and t.series[0].axes == "ZCYX"
    img, nz = ses.display()
    assert nz == 6 and img.shape == (32, 40, 3)
    vols = [lscem.Volume(d, SPACING) for d in data]
    full = render_channels(r, vols, view, "mip", s)
    ref = blend_ref([f.image for f in full.frames], s.colours, s.windows)
    np.testing.assert_allclose(img, ref, atol=1e-4)
    ov = ses.overview_frame
    full_ov = render_channels(r, vols, cfg.overview_view, "mip", s)
    np.testing.assert_allclose(ov.rgb, full_ov.rgb, atol=1e-6)


def test_session_refuses_more_channels_than_the_imager(tmp_path, runtime):
    from lscem.session import Session, SessionConfig, open_emulated

    data = make_channels(2, shape=(4, 16, 16))
    cfg = SessionConfig(slices=4, interval_s=0.0, bits=12, channels=ChannelSettings.build(
        range(3)), view=lscem.View(size=(16, 16)), overview_view=None)
    with open_emulated(data, interval_s=0.0) as rig:
        ses = Session(rig.imager, rig.relay, tmp_path / "r.tif", cfg,
                      renderer=lscem.Renderer(runtime=runtime))
        with pytest.raises(ValueError, match=r"imager sends 2 channel\(s\).*3 channels"):
            ses.start()


def test_acquire_and_view_two_channels(tmp_path, cli, stack2):
    path, data = stack2
    out = tmp_path / "acq"
    r = cli("acquire", "--source", path, "--channels", "0,1", "--interval", "0", "--size",
            "48x40", "--overview-size", "48x40", "--out", out, "--quiet")
    assert r.returncode == 0, r.stderr
    rec = out / "recording.tif"
    cs = read_channels(rec)
    np.testing.assert_array_equal(cs.data, data)
    with tifffile.TiffFile(rec) as t:
        assert t.is_imagej and t.imagej_metadata["channels"] == 2
        assert t.series[0].shape == (8, 2, 40, 48)
    rep = json.loads((out / "session.json").read_text())
    assert rep["channels"]["count"] == 2 and rep["error"] is None
    with Image.open(out / "slices" / "acc-0008.png") as im:
        assert im.mode == "RGB"
        live = np.asarray(im)
    r = lscem.Renderer()
    full = render_channels(r, [lscem.Volume(d, SPACING) for d in data],
                           lscem.View(size=(48, 40)), "mip",
                           ChannelSettings.build([0, 1], windows=(0, 4095)))
    assert np.abs(live.astype(int) - full.rgb8.astype(int)).max() <= 1
    for name in ("overview.png", "newest.png", "montage.png"):
        assert (out / name).is_file()
    # view of the 2-channel recording: every channel, quality on the first
    v = cli("view", rec, "--json")
    assert v.returncode == 0, v.stderr
    got = json.loads(v.stdout)
    assert got["source"]["channels"] == [0, 1] and got["source"]["quality_channel"] == 0
    assert len(got["quality"]["rows"]) == 8
    # and a render of it, in the session's colours
    png = tmp_path / "rec.png"
    assert cli("render", rec, "--channels", "0,1", "--size", "48x40", "--window", "0,4095",
               "-o", png).returncode == 0
    with Image.open(png) as im:
        assert np.abs(np.asarray(im).astype(int) - live.astype(int)).max() <= 1


def test_view_serves_the_blend(tmp_path, cli, stack2):
    import aiohttp

    from test_live_cli import decode, first_line, lscem as run_lscem, url_path

    path, data = stack2
    out = tmp_path / "acq"
    r = cli("acquire", "--source", path, "--channels", "0,1", "--colors", "cyan,yellow",
            "--interval", "0", "--size", "48x40", "--out", out, "--quiet", "--no-overview")
    assert r.returncode == 0, r.stderr
    p = run_lscem("view", str(out / "recording.tif"), "--size", "48x40", "--serve", "0",
                  "--serve-linger", "30")
    url = first_line(p)

    async def look():
        async with aiohttp.ClientSession() as http:
            for _ in range(300):
                async with http.get(url_path(url, "/state.json")) as resp:
                    st = await resp.json()
                if st["report"] is not None and st["images"]["overview"] is not None:
                    break
                await asyncio.sleep(0.1)
            async with http.get(url_path(url, "/img/live")) as resp:
                return st, decode(await resp.read())

    try:
        st, live = asyncio.run(look())
    finally:
        p.terminate()
        p.communicate(timeout=60)
    assert st["info"]["channels"][0]["colour"] == "cyan"
    with Image.open(out / "slices" / "acc-0008.png") as im:
        assert np.abs(live.astype(int) - np.asarray(im).astype(int)).max() <= 1


DNA = shared_data_dir() / "neubias_xyzc_16bit__dna_conf_wf.tif"


@pytest.mark.skipif(not DNA.is_file(), reason="../shared/data is not here")
def test_acquire_the_real_two_channel_stack(tmp_path, cli):
    out = tmp_path / "dna"
    r = cli("acquire", "--source", DNA, "--channels", "0,1", "--slices", "12", "--interval",
            "0", "--size", "64x64", "--overview-size", "64x64", "--out", out, "--quiet",
            "--no-quality")
    assert r.returncode == 0, r.stderr
    cs = read_channels(out / "recording.tif")
    src = read_channels(DNA, [0, 1])
    np.testing.assert_array_equal(cs.data, src.data[:, :12])
    with tifffile.TiffFile(out / "recording.tif") as t:
        assert t.is_imagej and t.imagej_metadata["channels"] == 2


# acquire --mpi --channels (and its usage errors on every rank): tests/test_mpi_acquire_channels.py
