"""Multi-channel rendering of the grey modes (issue 13, part 2): lscem.multichannel."""

from __future__ import annotations

import numpy as np
import pytest

import lscem
from lscem.accumulate import Accumulator
from lscem.channels import ChannelSettings
from lscem.multichannel import (ChannelAccumulator, render_channels, replay_channels)
from lscem.render import RenderError

from conftest import shared_data_dir, smooth_volume

SPACING = (2.0, 0.5, 0.5)
GREY = ("mip", "minip", "average", "nearest")


def blend_ref(images, colours, windows):
    """The documented additive rule, in float64, written out independently."""
    h, w = images[0].shape
    out = np.zeros((h, w, 3), np.float64)
    for img, col, (lo, hi) in zip(images, colours, windows):
        x = np.asarray(img, np.float64)
        u = (x - lo) / (hi - lo)
        u = np.where(np.isfinite(u), u, 0.0)
        u = np.minimum(np.maximum(u, 0.0), 1.0)
        for j in range(3):
            out[..., j] += u * float(col[j])
    return np.minimum(np.maximum(out, 0.0), 1.0)


def channels_data(c=3, shape=(12, 40, 48)):
    return np.stack([smooth_volume(shape, np.uint16, seed=11 + k) for k in range(c)])


@pytest.fixture(scope="module")
def renderer(runtime):
    return lscem.Renderer(runtime=runtime)


VIEW = lscem.View(rotate=(20.0, 15.0, 0.0), size=(40, 36))


@pytest.mark.parametrize("mode", GREY)
@pytest.mark.parametrize("c", [2, 3, 4])
def test_blend_equals_single_renders(renderer, mode, c):
    data = channels_data(c)
    vols = [lscem.Volume(d, SPACING) for d in data]
    windows = [(0.0, 4095.0), (200.0, 3000.0), (100.0, 2500.0), (0.0, 2000.0)][:c]
    colours = ["green", "magenta", "#ff8000", "cyan"][:c]
    s = ChannelSettings.build(range(c), colours=colours, windows=windows)
    cf = render_channels(renderer, vols, VIEW, mode, s)
    singles = []
    for k, v in enumerate(vols):
        kw = {}
        if mode == "nearest":
            kw["threshold"] = renderer.default_threshold(v)
        singles.append(renderer.render(v, VIEW, mode, **kw))
    for f, g in zip(cf.frames, singles):
        np.testing.assert_array_equal(f.image, g.image)
        np.testing.assert_array_equal(f.partial, g.partial)
        if mode == "nearest":
            assert f.threshold == g.threshold
    ref = blend_ref([g.image for g in singles], s.colours, windows)
    np.testing.assert_allclose(cf.rgb, ref, atol=1e-6)
    np.testing.assert_array_equal(cf.rgb8, np.rint(ref * 255.0).astype(np.uint8))
    assert cf.rgb.shape == (36, 40, 3) and cf.rgb8.dtype == np.uint8
    assert cf.images.shape == (c, 36, 40)
    assert cf.kernel_ms == pytest.approx(sum(f.kernel_ms for f in cf.frames))
    if mode == "nearest":
        assert cf.settings.thresholds == tuple(f.threshold for f in singles)


def test_per_channel_thresholds(renderer):
    data = channels_data(2)
    s = ChannelSettings.build([0, 1], thresholds=[1500.0, 2500.0])
    cf = render_channels(renderer, data, VIEW, "nearest", s, spacing=SPACING)
    for k, th in enumerate((1500.0, 2500.0)):
        g = renderer.render(lscem.Volume(data[k], SPACING), VIEW, "nearest", threshold=th)
        np.testing.assert_array_equal(cf.frames[k].image, g.image)
        assert cf.frames[k].threshold == th


def test_one_channel_is_todays_render(renderer):
    d = channels_data(1)[0]
    vol = lscem.Volume(d, SPACING)
    for mode in GREY + ("alpha",):
        today = renderer.render(vol, VIEW, mode)
        s = ChannelSettings.build([0], colours=["grey"])
        cf = render_channels(renderer, [vol], VIEW, mode, s)
        f = cf.frames[0]
        assert f.image.tobytes() == today.image.tobytes()
        assert f.partial.tobytes() == today.partial.tobytes()
        if today.depth is not None:
            np.testing.assert_array_equal(f.depth, today.depth)
        if mode != "alpha":
            from lscem.outputs import display_u8

            grey = display_u8(today.image, (0.0, 4095.0))
            for j in range(3):
                np.testing.assert_array_equal(cf.rgb8[..., j], grey)


def test_shading_with_several_channels_is_a_clear_error(renderer):
    """Alpha with several channels renders now (tests/test_multichannel_kernels.py); the
    one refusal left is shading in alpha: the kernels build no per-channel gradients, and
    alpha merges the channels per sample (the grey modes render one launch per channel:
    below)."""
    data = channels_data(2)
    with pytest.raises(RenderError, match="shading takes one channel"):
        render_channels(renderer, data, VIEW, "alpha", spacing=SPACING, shading=lscem.Shading())
    vols = [lscem.Volume.growing((40, 48), 12, np.uint16, SPACING) for _ in range(2)]
    with pytest.raises(RenderError, match="shading takes one channel"):
        ChannelAccumulator(renderer, vols, VIEW, "alpha", shading=lscem.Shading())


@pytest.mark.parametrize("case", ["shaded nearest", "skipping mip", "skipping nearest"])
def test_grey_modes_with_shading_or_skipping_render_one_launch_per_channel(runtime, case):
    """The one-launch build has no per-channel gradients or block keys; the grey modes'
    channels are independent, so shaded or skipping renders take one launch per channel:
    each channel bit for bit its own single-channel render, still and accumulated."""
    mode = case.split()[1]
    shading = lscem.Shading() if case.startswith("shaded") else None
    r = lscem.Renderer(runtime=runtime, skip=case.startswith("skipping"))
    data = channels_data(2, shape=(10, 40, 48))
    data[1, :, :, :20] = 0                                # empty blocks for skipping
    vols = [lscem.Volume(d, SPACING) for d in data]
    s = ChannelSettings.build([0, 1], windows=[(0, 4095), (200, 3000)],
                              thresholds=[1500.0, 1800.0] if mode == "nearest" else None)
    cf = render_channels(r, vols, VIEW, mode, s, shading=shading)
    for c, v in enumerate(vols):
        kw = {"threshold": s[c].threshold} if mode == "nearest" else {}
        one = r.render(v, VIEW, mode, shading=shading, **kw)
        np.testing.assert_array_equal(cf.frames[c].partial, one.partial)
    np.testing.assert_allclose(cf.rgb, blend_ref([f.image for f in cf.frames], s.colours,
                                                 [st.window for st in s]), atol=1e-6)
    grow = [lscem.Volume.growing(data.shape[2:], data.shape[1], data.dtype, SPACING)
            for _ in range(2)]
    acc = ChannelAccumulator(r, grow, VIEW, mode, s, shading=shading)
    try:
        assert len(acc.accumulators) == 2
        for k in range(data.shape[1]):
            for c in range(2):
                grow[c].append(data[c, k])
            up = acc.update()
        for c in range(2):
            np.testing.assert_allclose(up.updates[c].image, cf.frames[c].image, rtol=1e-4, atol=1e-3)
        np.testing.assert_allclose(acc.display()[0], up.image)
        assert acc.display()[1] == data.shape[1]
    finally:
        acc.close()


@pytest.mark.parametrize("mode", GREY)
def test_accumulation_equals_full_render(renderer, mode):
    data = channels_data(2, shape=(10, 40, 48))
    nz = data.shape[1]
    vols = [lscem.Volume.growing(data.shape[2:], nz, data.dtype, SPACING) for _ in range(2)]
    view = lscem.View(rotate=(10.0, 0.0, 0.0), size=(48, 40))
    s = ChannelSettings.build([0, 1], windows=[(0, 4095), (300, 3500)])
    acc = ChannelAccumulator(renderer, vols, view, mode, s)
    try:
        for k in range(nz):
            for c in range(2):
                vols[c].append(data[c, k])
            up = acc.update()
            assert up.slices == [k] and up.nz == k + 1
        assert acc.device_bytes == sum(a.device_bytes for a in acc.accumulators)
        full = render_channels(renderer, [lscem.Volume(d, SPACING) for d in data], view, mode,
                               acc.settings)
        for u, f in zip(up.updates, full.frames):
            np.testing.assert_allclose(u.image, f.image, rtol=1e-5, atol=1e-3)
        np.testing.assert_allclose(up.image, full.rgb, atol=1e-4)
        img, n = acc.display()
        assert n == nz
        np.testing.assert_array_equal(img, up.image)
        # a view change re-renders once, per channel
        v2 = lscem.View(rotate=(25.0, 10.0, 0.0), size=(48, 40))
        up2 = acc.set_view(v2)
        full2 = render_channels(renderer, [lscem.Volume(d, SPACING) for d in data], v2, mode,
                                acc.settings)
        np.testing.assert_allclose(up2.image, full2.rgb, atol=1e-4)
    finally:
        acc.close()


def test_one_channel_accumulator_is_todays(renderer):
    d = channels_data(1)[0]
    nz = d.shape[0]
    va = lscem.Volume.growing(d.shape[1:], nz, d.dtype, SPACING)
    vb = lscem.Volume.growing(d.shape[1:], nz, d.dtype, SPACING)
    a = Accumulator(renderer, va, VIEW, "mip")
    b = ChannelAccumulator(renderer, [vb], VIEW, "mip")
    try:
        for k in range(nz):
            va.append(d[k])
            vb.append(d[k])
            ua, ub = a.update(), b.update()
            assert ua.image.tobytes() == ub.updates[0].image.tobytes()
            assert ua.partial.tobytes() == ub.updates[0].partial.tobytes()
    finally:
        a.close()
        b.close()


def test_replay_channels(renderer):
    data = channels_data(2, shape=(6, 24, 24))
    view = lscem.View(size=(24, 24))
    out = replay_channels(renderer, data, SPACING, 6, view, "mip", [3, 6])
    full = render_channels(renderer, data[:, :3], view, "mip", spacing=SPACING)
    np.testing.assert_allclose(out[3], full.rgb, atol=1e-5)


DNA = shared_data_dir() / "neubias_xyzc_16bit__dna_conf_wf.tif"


@pytest.mark.skipif(not DNA.is_file(), reason="../shared/data is not here")
@pytest.mark.parametrize("mode", ["mip", "nearest"])
def test_real_two_channel_stack(renderer, mode):
    from lscem.io import read_channels, read_stack

    cs = read_channels(DNA, [0, 1])
    view = lscem.View(rotate=(20.0, 10.0, 0.0), size=(96, 96))
    cf = render_channels(renderer, cs, view, mode)
    for k in range(2):
        st = read_stack(DNA, channel=k)
        vol = lscem.Volume(st.data, st.spacing)
        g = renderer.render(vol, view, mode)
        np.testing.assert_array_equal(cf.frames[k].image, g.image)
    ref = blend_ref([f.image for f in cf.frames], cf.settings.colours, cf.settings.windows)
    np.testing.assert_allclose(cf.rgb, ref, atol=1e-6)
    assert cf.rgb8.any()


def test_default_windows_are_each_channels_own_range():
    """Without --window, each channel of a blend gets its own range (0.1th..99.9th
    percentile), not the detector's full scale: a dim channel beside a bright one stays
    visible, and its background pedestal goes black; one channel keeps full scale."""
    from lscem.outputs import channel_window, default_window

    rng = np.random.default_rng(1)
    bright = rng.integers(0, 60000, (8, 40, 40)).astype(np.uint16)
    dim = (300 + rng.integers(0, 200, (8, 40, 40))).astype(np.uint16)   # pedestal 300
    lo, hi = channel_window(dim)
    assert 300 <= lo < 302 and 497 < hi <= 499
    assert default_window(dim) == (0.0, 65535.0) or default_window(dim) == (0.0, 4095.0)
    blo, bhi = channel_window(bright)
    assert blo < 100 and 59000 < bhi < 60000
    flat = np.full((4, 5, 5), 7, np.uint16)
    assert channel_window(flat) == (7.0, 8.0)


def test_default_alpha_ramps_of_several_channels_are_grey(renderer):
    """Each channel's default transfer function (its own 50th..99.9th percentile ramp)
    is grey with several channels, so the channel shows in its own colour (a hot ramp's
    red end times green is black); one channel keeps today's hot ramp."""
    data = channels_data(2)
    vols = [lscem.Volume(d, SPACING) for d in data]
    cf = render_channels(renderer, vols, VIEW, "alpha")
    for st, v in zip(cf.settings, vols):
        t = st.tf.table
        np.testing.assert_array_equal(t[:, 0], t[:, 1])
        np.testing.assert_array_equal(t[:, 1], t[:, 2])
        hot = renderer.default_tf(v)
        assert (st.tf.lo, st.tf.hi) == (hot.lo, hot.hi)
        np.testing.assert_array_equal(st.tf.table[:, 3], hot.table[:, 3])
    grey = ChannelSettings.build([0, 1], tfs=[renderer.default_tf(v, "grey") for v in vols])
    np.testing.assert_array_equal(cf.frames[0].image,
                                  render_channels(renderer, vols, VIEW, "alpha", grey).frames[0].image)
    g = cf.rgb[..., 1]                       # the green channel shows
    assert g.max() > 0.05
    one = render_channels(renderer, vols[:1], VIEW, "alpha")
    assert not np.array_equal(one.settings[0].tf.table[:, 0], one.settings[0].tf.table[:, 1])
