"""Issue 13, host side: reading channels, the channel options, the colour blending rules."""

from __future__ import annotations

import itertools
import re

import numpy as np
import pytest
import tifffile

from lscem.channels import (COLOURS, DEFAULT_COLOURS, ChannelError, ChannelSettings, ChannelSpec,
                            check_channels, colour_name, parse_channels, parse_colour,
                            parse_colours)
from lscem.colour import (alpha_rgb, blend_additive, classify, composite, composite_rays,
                          merge_samples, to_rgb8)
from lscem.io import StackError, read_channels, read_stack
from lscem.phantom import PHANTOM_SPACING, phantom
from lscem.transfer import TransferFunction

from conftest import shared_data_dir

DATA = shared_data_dir()
DNA = DATA / "neubias_xyzc_16bit__dna_conf_wf.tif"


def _dna():
    if not DNA.is_file():
        pytest.skip(f"real data {DNA} is absent")
    return DNA


# ----------------------------------------------------------------------------- test stacks
def _phantom_channels(n=4, shape=(6, 20, 24)):
    """n distinct channels from the phantom: itself, inverted, shifted, squared (12-bit)."""
    p = phantom(shape).astype(np.int64)
    chans = [p, 4095 - p, np.roll(p, 5, axis=2), (p * p) // 4095]
    return np.stack(chans[:n]).astype(np.uint16)


def _dna_channels(n):
    """3 or 4 channels (c, z, y, x) made from the real 2-channel stack's two."""
    st = read_channels(_dna())
    a, b = st.data.astype(np.int64)
    extra = [(a + b) // 2, np.abs(a - b)]
    return np.stack([a, b, *extra][:n]).astype(np.uint16), st.spacing


def _write_imagej(path, czyx, spacing):
    tifffile.imwrite(path, np.ascontiguousarray(czyx.transpose(1, 0, 2, 3)), imagej=True,
                     resolution=(1 / spacing[2], 1 / spacing[1]),
                     metadata={"axes": "ZCYX", "spacing": spacing[0], "unit": "um"})


def _write_ome(path, czyx, spacing):
    tifffile.imwrite(path, czyx, ome=True, metadata={
        "axes": "CZYX", "PhysicalSizeZ": spacing[0], "PhysicalSizeY": spacing[1],
        "PhysicalSizeX": spacing[2]})


@pytest.mark.parametrize("writer", [_write_imagej, _write_ome])
@pytest.mark.parametrize("n", [3, 4])
def test_phantom_hyperstacks_and_ome(tmp_path, writer, n):
    czyx = _phantom_channels(n)
    path = tmp_path / "p.tif"
    writer(path, czyx, PHANTOM_SPACING)
    cs = read_channels(path)
    assert cs.shape == czyx.shape and cs.channels == tuple(range(n)) and cs.n_channels == n
    np.testing.assert_array_equal(cs.data, czyx)
    assert cs.spacing == pytest.approx(PHANTOM_SPACING)
    assert cs.metadata["channels"] == n and cs.metadata["channel_axis"] == "C"
    for c in range(n):
        one = read_stack(path, channel=c)
        np.testing.assert_array_equal(one.data, czyx[c])
        np.testing.assert_array_equal(cs.channel(c).data, one.data)
        assert one.spacing == cs.spacing
    pick = read_channels(path, [n - 1, 0])
    assert pick.channels == (n - 1, 0)
    np.testing.assert_array_equal(pick.data, czyx[[n - 1, 0]])


@pytest.mark.realdata
@pytest.mark.parametrize("n", [3, 4])
def test_real_stack_made_into_3_and_4_channels(tmp_path, n):
    czyx, spacing = _dna_channels(n)
    for writer in (_write_imagej, _write_ome):
        path = tmp_path / f"dna{n}-{writer.__name__}.tif"
        writer(path, czyx, spacing)
        cs = read_channels(path)
        np.testing.assert_array_equal(cs.data, czyx)
        assert cs.spacing == pytest.approx(spacing)
        for c in range(n):
            np.testing.assert_array_equal(read_stack(path, channel=c).data, czyx[c])


@pytest.mark.realdata
def test_real_two_channel_stack():
    path = _dna()
    cs = read_channels(path)
    assert cs.shape == (2, 45, 130, 133) and cs.channels == (0, 1)
    ref = tifffile.imread(path)                    # (z, c, y, x) as stored
    for c in range(2):
        one = read_stack(path, channel=c)
        np.testing.assert_array_equal(cs.data[c], one.data)
        np.testing.assert_array_equal(cs.data[c], ref[:, c])
        assert cs.spacing == one.spacing and cs.spacing is not None
    assert cs.data.dtype == np.uint16 and cs.data.dtype.isnative


def test_npy_is_z_c_y_x_as_read_stack_takes_it(tmp_path):
    czyx = _phantom_channels(3)
    np.save(tmp_path / "s.npy", czyx.transpose(1, 0, 2, 3))
    cs = read_channels(tmp_path / "s.npy", spacing=(3, 0.5, 0.5))
    np.testing.assert_array_equal(cs.data, czyx)
    assert cs.spacing == (3.0, 0.5, 0.5)
    for c in range(3):
        np.testing.assert_array_equal(read_stack(tmp_path / "s.npy", channel=c).data, czyx[c])
    np.save(tmp_path / "one.npy", czyx[0])
    assert read_channels(tmp_path / "one.npy").shape == (1, *czyx.shape[1:])


def test_lsm_and_single_channel_files_read_as_one_channel():
    for name in ("jimpipeline_test_2d.lsm", "neubias_xyz_calibrated_16bit__golgi_bfa.tif"):
        path = DATA / name
        if not path.is_file():
            pytest.skip(f"real data {path} is absent")
        cs = read_channels(path)
        one = read_stack(path)
        assert cs.n_channels == one.metadata["channels"]
        np.testing.assert_array_equal(cs.data[0], one.data)


@pytest.mark.parametrize(("channels", "match"), [
    ([0, 0], r"channel 0 is given twice in 0,0"),
    ([1, 2, 1], r"channel 1 is given twice"),
    ([0, 1, 2, 3, 0], r"5 channels given .*at most 4"),
    ([4], r"channel 4 out of range: the file has 4 channel\(s\) \(0\.\.3\)"),
    ([-1], r"channel -1 is negative"),
    ([0.5], r"channel indices must be integers"),
    ([True], r"channel indices must be integers"),
    ([], r"no channel given"),
    ("01", r"channels must be a list of channel indices"),
])
def test_bad_channel_lists_name_the_file(tmp_path, channels, match):
    path = tmp_path / "four.tif"
    _write_imagej(path, _phantom_channels(4), PHANTOM_SPACING)
    with pytest.raises(StackError, match=r"four\.tif: " + match):
        read_channels(path, channels)


def test_more_than_four_channels_in_the_file(tmp_path):
    five = np.concatenate([_phantom_channels(4), _phantom_channels(1)])
    path = tmp_path / "five.tif"
    _write_imagej(path, five, PHANTOM_SPACING)
    with pytest.raises(StackError, match=r"five\.tif: has 5 channels .*at most 4 .*pick them"):
        read_channels(path)
    cs = read_channels(path, [4, 1])
    np.testing.assert_array_equal(cs.data, five[[4, 1]])


def test_no_channel_axis_and_corrupt_files(tmp_path):
    path = tmp_path / "mono.tif"
    tifffile.imwrite(path, _phantom_channels(1)[0], imagej=True, metadata={"axes": "ZYX"})
    with pytest.raises(StackError, match=r"mono\.tif: has no channel axis .*2 channels \(0,1\)"):
        read_channels(path, [0, 1])
    assert read_channels(path, [0]).shape[0] == 1
    with pytest.raises(StackError, match=r"mono\.tif: channel 1 out of range: the file has 1"):
        read_channels(path, [1])
    good = tmp_path / "good.tif"
    _write_imagej(good, _phantom_channels(2), PHANTOM_SPACING)
    blob = good.read_bytes()
    bad = tmp_path / "cut.tif"
    bad.write_bytes(blob[: len(blob) // 2])
    with pytest.raises(StackError, match=r"cut\.tif: truncated"):
        read_channels(bad)
    junk = tmp_path / "junk.tif"
    junk.write_bytes(b"not a tiff at all")
    with pytest.raises(StackError, match=r"junk\.tif: not a TIFF"):
        read_channels(junk, [0, 1])
    with pytest.raises(StackError, match=r"nothere\.tif: no such file"):
        read_channels(tmp_path / "nothere.tif")


# ----------------------------------------------------------------------------- options
def test_channel_lists_and_colours():
    assert parse_channels("0,1") == (0, 1) and parse_channels(" 3, 0 ,2") == (3, 0, 2)
    assert check_channels([2, 0], 3) == (2, 0)
    for bad in ("", "0,,1", "x", "1.5", "0,0", "0,1,2,3,4", "-2"):
        with pytest.raises(ChannelError):
            parse_channels(bad)
    assert parse_colour("Magenta") == (1.0, 0.0, 1.0) and parse_colour("gray") == parse_colour("grey")
    assert parse_colour("#FF8000") == (1.0, 128 / 255, 0.0)
    for bad in ("#ff00", "#gg0000", "orange", ""):
        with pytest.raises(ChannelError, match="colour"):
            parse_colour(bad)
    assert parse_colours("green,#0000ff", 2) == ((0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    with pytest.raises(ChannelError, match="1 colour.*2 channel"):
        parse_colours("green", 2)
    with pytest.raises(ChannelError, match="at most 4"):
        parse_colours("red,red,red,red,red")
    assert colour_name((1.0, 1.0, 1.0)) == "grey" and colour_name((0.0, 1.0, 1.0)) == "cyan"
    assert colour_name((1.0, 0.5, 0.0)) == "#ff8000"


def test_channel_settings_defaults_and_broadcast():
    s = ChannelSettings.build([2, 0, 1])
    assert s.indices == (2, 0, 1) and len(s) == 3
    np.testing.assert_array_equal(s.colours, [COLOURS[n] for n in DEFAULT_COLOURS[:3]])
    assert s.windows == (None, None, None)
    s = ChannelSettings.build([0, 1], windows=(0, 4095), thresholds=100.0)
    assert s.windows == ((0.0, 4095.0),) * 2 and s.thresholds == (100.0, 100.0)
    s = ChannelSettings.build([0, 1], windows=[(0, 10), (5, 20)], colours=["red", "#00ff00"])
    assert s.windows == ((0.0, 10.0), (5.0, 20.0)) and s[0].colour == (1.0, 0.0, 0.0)
    assert s.as_dict()["channels"][1]["colour"] == "green"
    with pytest.raises(ChannelError, match="3 windows for 2 channel"):
        ChannelSettings.build([0, 1], windows=[(0, 1)] * 3)
    with pytest.raises(ChannelError, match="lo < hi"):
        ChannelSettings.build([0], windows=(5, 5))
    with pytest.raises(ChannelError, match="1 colour.*2 channel"):
        ChannelSettings.build([0, 1], colours=["red"])
    with pytest.raises(ChannelError, match="given twice"):
        ChannelSettings((ChannelSpec(0, "red"), ChannelSpec(0, "blue")))
    with pytest.raises(ChannelError, match="three numbers in"):
        ChannelSpec(0, (1.0, 2.0, 0.0))
    with pytest.raises(ChannelError, match=r"f\.tif: channel 3 out of range"):
        ChannelSettings.build([3], available=2, source="f.tif")


class _Run:
    def __init__(self, returncode, stderr):
        self.returncode, self.stderr, self.stdout = returncode, stderr, ""


@pytest.fixture
def cli(capsys):
    """``lscem ARGS`` in this process: (exit status, stderr)."""
    from lscem.cli.main import main

    def run(*args):
        capsys.readouterr()
        try:
            rc = main(list(args))
        except SystemExit as e:
            rc = e.code
        return _Run(rc, capsys.readouterr().err)

    return run


@pytest.mark.parametrize(("args", "match"), [
    (["--channels", "0,0"], r"channel 0 is given twice"),
    (["--channels", "0,1,2,3,4"], r"5 channels given .*at most 4"),
    (["--channels", "1,x"], r"--channels takes channel indices"),
    (["--channels", "0,1", "--colors", "green"], r"1 colour\(s\) for 2 channel"),
    (["--colors", "green"], r"--colors colours the channels of --channels"),
    (["--channels", "0,1", "--colors", "green,puce"], r"unknown colour 'puce'"),
    (["--channel", "0", "--channels", "0,1"], r"--channel picks one channel"),
    (["--window", "0,1", "--window", "0,2"], r"--window given 2 times.*needs --channels"),
    (["--channels", "0,1", "--window", "0,1", "--window", "0,2", "--window", "0,3"],
     r"--window given 3 times for 2 channel"),
    (["--channels", "0,1", "--mode", "alpha", "--tf", "0,9", "--tf", "1,9", "--tf", "2,9"],
     r"--tf given 3 times"),
    (["--channels", "0,1"], r"built-in phantom has one channel"),
])
def test_cli_channel_usage_errors_exit_2_before_any_work(tmp_path, cli, args, match):
    out = tmp_path / "o.png"
    r = cli("render", *args, "-o", str(out))
    assert r.returncode == 2, r.stdout + r.stderr
    last = r.stderr.strip().splitlines()[-1]          # argparse prints its usage first
    assert last.startswith("lscem") and "error:" in last and re.search(match, last), r.stderr
    assert not out.exists()


def test_cli_file_dependent_channel_errors(tmp_path, cli):
    path = tmp_path / "two.tif"
    _write_imagej(path, _phantom_channels(2), PHANTOM_SPACING)
    mono = tmp_path / "mono.tif"
    tifffile.imwrite(mono, _phantom_channels(1)[0], imagej=True,
                     metadata={"axes": "ZYX", "spacing": 3.0, "unit": "um"}, resolution=(2, 2))
    for args, match in [
        ([str(path), "--channels", "0,2"], r"two\.tif: channel 2 out of range: the file has 2"),
        ([str(mono), "--channels", "0,1"], r"mono\.tif: has no channel axis"),
        ([str(path), "--channels", "0", "--mode", "alpha", "--window", "0,9"],
         r"--window sets the grey modes' display windows"),
        ([str(path), "--channels", "0,1", "--mode", "alpha", "--shade"],
         r"--shade with --mode alpha takes one channel"),
        ([str(path), "--channels", "0,1", "--tf", "0,9"], r"--tf is alpha's transfer function"),
    ]:
        r = cli("render", *args, "-o", str(tmp_path / "o.png"))
        assert r.returncode == 2 and re.search(match, r.stderr), (args, r.stderr)
    r = cli("acquire", "--channels", "0,0", "--out", str(tmp_path / "acq"))
    assert r.returncode == 2 and "given twice" in r.stderr
    r = cli("acquire", "--channels", "0,1", "--out", str(tmp_path / "acq"))
    assert r.returncode == 2 and "built-in phantom has one channel" in r.stderr, r.stderr
    assert not (tmp_path / "acq" / "recording.tif").exists()


def test_channel_settings_from_args():
    import argparse

    from lscem.cli.common import add_input_args, add_render_args, channel_settings_from_args

    p = argparse.ArgumentParser()
    add_input_args(p)
    add_render_args(p)
    a = p.parse_args(["--channels", "1,0", "--window", "0,100", "--window", "10,50",
                      "--colors", "cyan,#ff0000"])
    s = channel_settings_from_args(a, available=2)
    assert s.indices == (1, 0) and s.windows == ((0.0, 100.0), (10.0, 50.0))
    assert s.colours.tolist() == [[0.0, 1.0, 1.0], [1.0, 0.0, 0.0]]
    a = p.parse_args(["--channels", "0,1", "--mode", "alpha", "--tf", "0,100,0.5"])
    s = channel_settings_from_args(a, available=2, unit=0.5)
    assert all(t is not None and t.unit == 0.5 and t.hi == 100.0 for t in s.tfs)
    np.testing.assert_allclose(s.tfs[0].table[:, 0], s.tfs[0].table[:, 2])   # a grey ramp
    data = np.zeros((2, 2, 3, 3), np.uint8)
    data[1, 0, 0, 0] = 9
    a = p.parse_args(["--channels", "0,1"])
    w = channel_settings_from_args(a, data=data).windows       # a blend: each its own range
    assert w[0] == (0.0, 1.0) and w[1][0] == 0.0 and 0 < w[1][1] < 9
    a = p.parse_args(["--channels", "0"])
    assert channel_settings_from_args(a, data=data[:1]).windows == ((0.0, 255.0),)
    assert channel_settings_from_args(p.parse_args([])) is None


# ----------------------------------------------------------------------------- blending
def _additive_reference(images, colours, windows):
    """Pixel by pixel, in Python floats: the documented rule written out."""
    c, h, w = images.shape
    out = np.zeros((h, w, 3))
    for y, x in itertools.product(range(h), range(w)):
        for j in range(3):
            total = 0.0
            for k in range(c):
                lo, hi = windows[k]
                v = float(images[k, y, x])
                u = 0.0 if not np.isfinite(v) else min(1.0, max(0.0, (v - lo) / (hi - lo)))
                total += u * colours[k][j]
            out[y, x, j] = min(1.0, total)
    return out


@pytest.mark.parametrize("n", [1, 2, 3, 4])
def test_additive_blend_equals_the_rule(n):
    rng = np.random.default_rng(n)
    images = (rng.random((n, 7, 9)) * 5000 - 400).astype(np.float32)
    images[0, 0, 0] = np.nan
    images[-1, 1, 1] = np.inf
    colours = [COLOURS[name] for name in DEFAULT_COLOURS[:n]]
    windows = [(100.0 * k, 3000.0 + 200 * k) for k in range(n)]
    got = blend_additive(images, colours, windows)
    assert got.dtype == np.float32 and got.shape == (7, 9, 3)
    np.testing.assert_allclose(got, _additive_reference(images, colours, windows), atol=1e-6)
    s = ChannelSettings.build(range(n), windows=windows)
    rgb, rgb8 = composite("mip", images, s)
    np.testing.assert_array_equal(rgb8, np.rint(_additive_reference(images, colours, windows)
                                                * 255).astype(np.uint8))


def test_one_grey_channel_is_the_grey_picture():
    from lscem.outputs import display_u8

    img = (np.random.default_rng(0).random((6, 8)) * 4095).astype(np.float32)
    s = ChannelSettings.build([0], colours=["grey"], windows=(0, 4095))
    _, rgb8 = composite("average", img[None], s)
    grey = display_u8(img, (0.0, 4095.0))
    for j in range(3):
        np.testing.assert_array_equal(rgb8[..., j], grey)


def test_alpha_picture_clips_premultiplied_colour():
    rgba = np.array([[[0.2, 1.4, -0.1, 0.9], [np.nan, 0.5, 0.5, 0.5]]])
    np.testing.assert_allclose(alpha_rgb(rgba), [[[0.2, 1.0, 0.0], [0.0, 0.5, 0.5]]])
    assert to_rgb8(np.array([0.5, 1.2, np.nan])).tolist() == [128, 255, 0]
    with pytest.raises(ValueError, match="window"):
        composite("mip", np.zeros((2, 3, 3)), ChannelSettings.build([0, 1]))


def _merge_by_hand(rgba, colours):
    """One sample: transmittance multiplied, emissions a*k*rgb added."""
    trans, col = 1.0, [0.0, 0.0, 0.0]
    for (r, g, b, a), k in zip(rgba, colours):
        trans *= 1.0 - a
        for j, v in enumerate((r, g, b)):
            col[j] += a * k[j] * v
    return (*col, 1.0 - trans)


def test_merge_samples_equals_the_rule():
    rng = np.random.default_rng(3)
    rgba = rng.random((3, 5, 4))
    cols = rng.random((3, 3))
    got = merge_samples(rgba, cols)
    for i in range(5):
        np.testing.assert_allclose(got[i], _merge_by_hand(rgba[:, i], cols), rtol=1e-12)


def _march(samples_rgba, colours, n, ert):
    """Front to back, one ray, plain Python floats."""
    C, A = [0.0, 0.0, 0.0], 0.0
    for i in range(n):
        r, g, b, a = _merge_by_hand(samples_rgba[:, i], colours)
        w = 1.0 - A
        C = [C[0] + w * r, C[1] + w * g, C[2] + w * b]
        A += w * a
        if ert is not None and A >= ert:
            break
    return (*C, A)


@pytest.mark.parametrize("ert", [None, 0.6])
def test_composite_rays_equals_a_ray_march_by_hand(ert):
    rng = np.random.default_rng(4)
    c, r, s = 3, 6, 9
    rgba = rng.random((c, r, s, 4))
    rgba[..., 3] *= 0.3
    cols = [COLOURS["green"], COLOURS["magenta"], COLOURS["cyan"]]
    count = np.array([9, 0, 1, 5, 9, 3])
    got = composite_rays(rgba, cols, count=count, ert=ert)
    for k in range(r):
        np.testing.assert_allclose(got[k], _march(rgba[:, k], cols, count[k], ert), rtol=1e-12,
                                   atol=1e-15)
    assert got[1].tolist() == [0.0, 0.0, 0.0, 0.0]


def test_one_white_channel_is_single_channel_compositing():
    from lscem.reference import reference_render
    from lscem.view import View

    vol = (np.random.default_rng(5).random((5, 6, 7)) * 4095).astype(np.float32)
    tf = TransferFunction.ramp(0, 4095, opacity=0.4, unit=1.0)
    view = View(size=(7, 6))
    ref, info = reference_render(vol, (1.0, 1.0, 1.0), view, "alpha", tf=tf)
    # along +z through voxel centres: the samples are the voxels themselves
    samples = vol.reshape(5, -1)[None].transpose(0, 2, 1)          # (1, rays, z)
    got = composite_rays(samples, [(1.0, 1.0, 1.0)], tfs=[tf], dt=info["dt"])
    np.testing.assert_allclose(got.reshape(6, 7, 4), ref, rtol=1e-9, atol=1e-12)


def test_classify_equals_the_kernel_table():
    tf = TransferFunction.ramp(100, 900, opacity=0.3, unit=0.5)
    v = np.linspace(0, 1000, 41)
    table = tf.kernel_table(256, 0.25).astype(np.float64)
    u = np.clip((v - 100) / 800, 0, 1) * 255
    i = np.minimum(np.floor(u).astype(int), 254)
    want = table[i] + (u - i)[:, None] * (table[i + 1] - table[i])
    np.testing.assert_allclose(classify(v, tf, 0.25), want, atol=2e-7)
