"""Several channels in one launch (issue 13's kernel part): the CHANNELS build, against
independent references.

* grey modes: each channel of the one-launch render equals the one-channel render of
  that channel bit for bit (the same march, the same corners and lerps per channel) and
  the float64 reference (lscem.reference.reference_render);
* alpha: equals lscem.colour.composite_rays on the samples a float64 model takes
  (positions P + n*D, scipy.ndimage.map_coordinates), with 2, 3 and 4 channels;
* every layout (linear, pair, cubic), both variants, the generic loads and the gathers
  (presets pocl and LANES=8 GATHER=0), the accumulation;
* bad inputs are clear errors.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

import lscem
from lscem import params as P
from lscem.channels import ChannelSettings
from lscem.colour import composite_rays
from lscem.multichannel import ChannelAccumulator, render_channels
from lscem.reference import reference_finish, reference_render
from lscem.render import ERT_DEFAULT, Renderer, RenderError
from lscem.volume import ChannelVolume, VolumeError

from conftest import shared_data_dir, smooth_volume

SPACING = (2.0, 0.7, 0.5)
GREY = ("mip", "minip", "average", "nearest")
VIEW = lscem.View(rotate=(30.0, 20.0, 0.0), size=(40, 30), zoom=0.8, step=0.8)
LAYOUTS = ("linear", "pair", "cubic")
COLOURS = [(0.0, 1.0, 0.0), (1.0, 0.0, 1.0), (0.0, 1.0, 1.0), (1.0, 0.5, 0.0)]


def stacks(c, shape=(14, 33, 47), dtype=np.uint16):
    return np.stack([smooth_volume(shape, dtype, seed=21 + k) for k in range(c)])


@pytest.fixture(scope="module")
def renderers(runtime):
    out = {}
    for variant in ("ndrange", "pipeline"):
        for layout in LAYOUTS:
            out[(variant, layout, "pocl")] = Renderer(variant=variant, layout=layout,
                                                      runtime=runtime)
    # the generic per-lane loads (no gathers), and the Intel emulator's MARCH=fixed
    for layout in LAYOUTS:
        out[("ndrange", layout, "plain")] = Renderer(layout=layout, runtime=runtime, LANES=8,
                                                     GATHER=0, PAIR_READS=0)
    return out


def _threshold_kw(mode, data):
    if mode == "nearest":
        return {"threshold": [float(np.percentile(d, 70)) for d in data]}
    return {}


# --------------------------------------------------------------------- grey modes
@pytest.mark.parametrize("mode", GREY)
@pytest.mark.parametrize("c", [2, 3, 4])
@pytest.mark.parametrize("key", [("ndrange", "linear", "pocl"), ("ndrange", "pair", "pocl"),
                                 ("ndrange", "cubic", "pocl"), ("pipeline", "linear", "pocl"),
                                 ("ndrange", "linear", "plain"), ("ndrange", "cubic", "plain")],
                         ids="-".join)
def test_grey_channels_equal_single_channel_renders(renderers, key, c, mode):
    r = renderers[key]
    data = stacks(c)
    kw = _threshold_kw(mode, data)
    f = r.render(ChannelVolume(data, SPACING), VIEW, mode, **kw)
    assert f.params["CHANNELS"] == c
    assert f.partial.shape == (c, 30, 40, 4) and f.image.shape == (c, 30, 40)
    for k in range(c):
        one = {"threshold": kw["threshold"][k]} if kw else {}
        g = r.render(lscem.Volume(data[k], SPACING), VIEW, mode, **one)
        assert g.params["CHANNELS"] == 1
        assert f.partial[k].tobytes() == g.partial.tobytes(), f"channel {k}"
        if f.depth is not None:
            np.testing.assert_array_equal(f.depth[k], g.depth)
    if mode == "nearest":
        assert f.threshold == tuple(kw["threshold"])


@pytest.mark.parametrize("mode", GREY)
def test_grey_channels_match_float64_reference(renderers, mode):
    r = renderers[("ndrange", "pair", "pocl")]
    data = stacks(3)
    kw = _threshold_kw(mode, data)
    f = r.render(ChannelVolume(data, SPACING), VIEW, mode, **kw)
    g = f.geometry
    for k in range(3):
        ref, info = reference_render(data[k], SPACING, VIEW, mode,
                                     geometry=(g.p00, g.du, g.dv, g.dstep, g.dt),
                                     **({"threshold": kw["threshold"][k]} if kw else {}))
        np.testing.assert_allclose(f.image[k], reference_finish(mode, ref), rtol=0,
                                   atol=2e-5 * 4095)
        if mode in ("mip", "minip", "average"):
            np.testing.assert_array_equal(f.partial[k, ..., 1], ref[..., 1])
        if mode == "nearest":
            np.testing.assert_array_equal(f.partial[k, ..., 2], ref[..., 2])
            assert 0 < (ref[..., 2] > 0).sum() < ref[..., 2].size


def test_nearest_channel_keeps_its_first_hit(renderers):
    """A channel that has hit takes no later sample though another is still marching
    (a kernel that let it would move its hit deeper)."""
    r = renderers[("ndrange", "linear", "pocl")]
    data = stacks(2)
    th = [float(np.percentile(data[0], 40)), float(data[1].max())]   # early hit; no hit
    f = r.render(ChannelVolume(data, SPACING), VIEW, "nearest", threshold=th)
    g = r.render(lscem.Volume(data[0], SPACING), VIEW, "nearest", threshold=th[0])
    assert f.partial[0].tobytes() == g.partial.tobytes()
    assert (f.partial[1, ..., 2] == 0).sum() > 0


# --------------------------------------------------------------------- alpha
def float64_samples(data, view, geometry, z_offset=0, spacing=SPACING):
    """Every channel's value along every ray at the exact positions P + n*D (float32
    origins in the kernel's order, float64 steps) by scipy's trilinear interpolation,
    over the sample ranges of the float64 model (reference_render): (C, R, S), counts."""
    _, nz, ny, nx = data.shape
    _, info = reference_render(data[0], spacing, view, "mip", geometry=geometry)
    n0, count = info["n0"].reshape(-1), info["count"].reshape(-1)
    p00, du, dv, dstep = (np.asarray(x, np.float64) for x in geometry[:4])
    w, h = view.size
    f32 = np.float32
    px = np.arange(w, dtype=f32)[None, :, None]
    py = np.arange(h, dtype=f32)[:, None, None]
    p = ((p00.astype(f32) + px * du.astype(f32)) + py * dv.astype(f32)).astype(np.float64)
    p = p.reshape(-1, 3)
    S = int(count.max())
    n = n0[:, None] + np.arange(S)[None, :]
    pos = p[:, None, :] + n[..., None] * dstep[:3]
    coords = np.stack([np.clip(pos[..., 2] - z_offset, 0, nz - 1), np.clip(pos[..., 1], 0, ny - 1),
                       np.clip(pos[..., 0], 0, nx - 1)]).reshape(3, -1)
    vals = np.stack([ndimage.map_coordinates(d.astype(np.float64), coords, order=1,
                                             mode="nearest").reshape(-1, S) for d in data])
    return vals, count


def tfs_for(c):
    return [lscem.TransferFunction.ramp(lo * 4095, hi * 4095, opacity=op)
            for lo, hi, op in [(0.3, 0.9, 0.25), (0.2, 0.95, 0.15), (0.4, 0.8, 0.3),
                               (0.1, 0.7, 0.1)][:c]]


@pytest.mark.parametrize("c", [2, 3, 4])
@pytest.mark.parametrize("key", [("ndrange", "linear", "pocl"), ("pipeline", "pair", "pocl"),
                                 ("ndrange", "cubic", "plain")], ids="-".join)
def test_alpha_equals_composite_rays(renderers, key, c):
    r = renderers[key]
    data = stacks(c)
    tfs = tfs_for(c)
    f = r.render(ChannelVolume(data, SPACING), VIEW, "alpha", tf=tfs, colours=COLOURS[:c],
                 ert=0.99)
    assert f.partial.shape == (30, 40, 4) and f.params["CHANNELS"] == c
    g = f.geometry
    geometry = (g.p00, g.du, g.dv, g.dstep, g.dt)
    vals, count = float64_samples(data, VIEW, geometry)
    ref = composite_rays(vals, COLOURS[:c], tfs=tfs, dt=g.dt, count=count, ert=0.99,
                         tf_size=f.params["TF_SIZE"]).reshape(30, 40, 4)
    np.testing.assert_allclose(f.partial, ref, rtol=0, atol=2e-5)
    assert ref[..., 3].max() > 0.3 and ref[..., :3].max() > 0.3     # real colour and opacity
    # each channel matters: dropping the last changes the image
    ref_less = composite_rays(vals[:-1], COLOURS[:c - 1], tfs=tfs[:-1], dt=g.dt, count=count,
                              ert=0.99).reshape(30, 40, 4)
    assert np.abs(ref_less - ref).max() > 1e-2


def test_alpha_layouts_and_variants_agree(renderers):
    data = stacks(2)
    cv = ChannelVolume(data, SPACING)
    tfs = tfs_for(2)
    base = renderers[("ndrange", "linear", "pocl")].render(cv, VIEW, "alpha", tf=tfs,
                                                            colours=COLOURS[:2])
    assert base.partial[..., 3].max() > 0.3
    for key, r in renderers.items():
        f = r.render(cv, VIEW, "alpha", tf=tfs, colours=COLOURS[:2])
        if key[2] == "pocl":       # the same build but layout and variant: the same bits
            np.testing.assert_array_equal(f.partial, base.partial, err_msg="-".join(key))
        else:                      # 8 lanes, no gathers: float32 rounding apart
            np.testing.assert_allclose(f.partial, base.partial, rtol=0, atol=2e-6,
                                       err_msg="-".join(key))


def test_alpha_one_white_channel_is_todays_alpha(renderers):
    """The merge reduces to single-channel compositing for one white channel: a
    ChannelVolume of two channels whose second is transparent gives the one-channel
    image (up to the merge's rounding)."""
    r = renderers[("ndrange", "linear", "pocl")]
    data = stacks(2)
    tf = tfs_for(1)[0]
    clear = lscem.TransferFunction.ramp(1e6, 2e6, opacity=0.0)
    f = r.render(ChannelVolume(data, SPACING), VIEW, "alpha", tf=[tf, clear],
                 colours=[(1, 1, 1), (1, 1, 1)])
    g = r.render(lscem.Volume(data[0], SPACING), VIEW, "alpha", tf=tf)
    np.testing.assert_allclose(f.partial, g.partial, rtol=0, atol=1e-6)


def test_alpha_early_termination(renderers):
    """ERT stops a ray once the merged opacity reaches ert: both channels' samples
    behind it are left out."""
    r = renderers[("ndrange", "linear", "pocl")]
    data = stacks(2)
    tfs = [lscem.TransferFunction.ramp(0, 1, opacity=0.1), tfs_for(2)[1]]
    cv = ChannelVolume(data, SPACING)
    f = r.render(cv, VIEW, "alpha", tf=tfs, colours=COLOURS[:2], ert=0.5)
    free = r.render(cv, VIEW, "alpha", tf=tfs, colours=COLOURS[:2], ert=2.0)
    a, a_free = f.partial[..., 3], free.partial[..., 3]
    assert (a_free > 0.7).sum() > 50                 # rays that would go on
    assert a.max() < 0.7 and (a >= 0.5).sum() > 50   # stopped soon after crossing 0.5
    g = f.geometry
    vals, count = float64_samples(data, VIEW, (g.p00, g.du, g.dv, g.dstep, g.dt))
    ref = composite_rays(vals, COLOURS[:2], tfs=tfs, dt=g.dt, count=count,
                         ert=0.5).reshape(30, 40, 4)
    np.testing.assert_allclose(f.partial, ref, rtol=0, atol=2e-5)


# --------------------------------------------------------------------- accumulation
@pytest.mark.parametrize("mode", ["mip", "nearest", "alpha"])
@pytest.mark.parametrize("variant", ["ndrange", "pipeline"])
def test_accumulation_equals_full_render(renderers, variant, mode):
    r = renderers[(variant, "linear", "pocl")]
    data = stacks(2, shape=(8, 33, 47))
    nz = data.shape[1]
    vols = [lscem.Volume.growing(data.shape[2:], nz, data.dtype, SPACING) for _ in range(2)]
    view = lscem.View(rotate=(10.0, 0.0, 0.0), size=(40, 30))
    s = ChannelSettings.build([0, 1], windows=None if mode == "alpha" else [(0, 4095)] * 2,
                              tfs=tfs_for(2) if mode == "alpha" else None,
                              thresholds=[2000.0, 2400.0] if mode == "nearest" else None)
    acc = ChannelAccumulator(r, vols, view, mode, s)
    try:
        assert len(acc.accumulators) == 1           # one launch for both channels
        for k in range(nz):
            for c in range(2):
                vols[c].append(data[c, k])
            up = acc.update()
            assert up.slices == [k] and not up.full_render
        full = render_channels(r, data, view, mode, acc.settings, spacing=SPACING)
        for u, f in zip(up.updates, full.frames):
            np.testing.assert_allclose(u.partial, f.partial, rtol=1e-5, atol=1e-3)
        np.testing.assert_allclose(up.image, full.rgb, atol=1e-4)
    finally:
        acc.close()


# --------------------------------------------------------------------- the rest
def test_bad_inputs_are_clear_errors(renderers):
    r = renderers[("ndrange", "linear", "pocl")]
    data = stacks(2)
    with pytest.raises(VolumeError, match="1..4 channels"):
        ChannelVolume(np.zeros((5, 4, 8, 8), np.uint16))
    with pytest.raises(P.ParamError, match="CHANNELS"):
        P.resolve(CHANNELS=5)
    with pytest.raises(P.ParamError, match="SHADE=1 takes CHANNELS=1"):
        P.resolve(CHANNELS=2, SHADE=1)
    with pytest.raises(P.ParamError, match="SKIP=1 takes CHANNELS=1"):
        P.resolve(CHANNELS=2, SKIP=1)
    cv = ChannelVolume(data, SPACING)
    with pytest.raises(RenderError, match="3 transfer functions for 2 channels"):
        r.render(cv, VIEW, "alpha", tf=tfs_for(3))
    with pytest.raises(RenderError, match="1 thresholds for 2 channels"):
        r.render(cv, VIEW, "nearest", threshold=[100.0])
    with pytest.raises(RenderError, match="shading takes one channel"):
        r.render(cv, VIEW, "alpha", shading=lscem.Shading())
    with pytest.raises(RenderError, match="colours"):
        r.render(cv, VIEW, "alpha", colours=[(1, 1, 1)])
    with pytest.raises(RenderError, match="skipping.*takes one channel"):
        Renderer(runtime=r.rt, skip=True).render(cv, VIEW, "mip")
    with pytest.raises(RenderError, match="CHANNELS is chosen per render"):
        Renderer(runtime=r.rt, CHANNELS=2)


def test_kernel_rechecks_channels(runtime):
    """params.h refuses what the table refuses, for builds that bypass it."""
    import pyopencl as cl

    from lscem.runtime import kernel_dir

    v = P.resolve("pocl", **runtime.platform_params())
    for bad, msg in ((5, "CHANNELS must be in 1..4"), (0, "CHANNELS must be in 1..4")):
        opts = [o for o in P.build_options(v) if not o.startswith("-DCHANNELS=")]
        src = (kernel_dir() / "raycast_ndrange.cl").read_text()
        prg = cl.Program(runtime.context, src)
        with pytest.raises(cl.RuntimeError) as e:
            prg.build(options=opts + [f"-DCHANNELS={bad}", "-I", str(kernel_dir() / "include")])
        assert msg in str(e.value) or msg in prg.get_build_info(
            runtime.device, cl.program_build_info.LOG)


DNA = shared_data_dir() / "neubias_xyzc_16bit__dna_conf_wf.tif"


@pytest.mark.skipif(not DNA.is_file(), reason="../shared/data is not here")
def test_real_two_channel_stack_alpha(renderers):
    from lscem.io import read_channels

    cs = read_channels(DNA, [0, 1])
    view = lscem.View(rotate=(20.0, 10.0, 0.0), size=(96, 96))
    r = renderers[("ndrange", "linear", "pocl")]
    cf = render_channels(r, cs, view, "alpha")
    img = cf.frames[0].image
    assert img.shape == (96, 96, 4) and img[..., 3].max() > 0.05
    assert cf.rgb8.any() and len(cf.frames) == 2
    # the same against the float64 model
    g = cf.frames[0].geometry
    data = cs.data.astype(np.float32)
    vals, count = float64_samples(data, view, (g.p00, g.du, g.dv, g.dstep, g.dt),
                                  spacing=cs.spacing)
    ref = composite_rays(vals, cf.settings.colours, tfs=[f.tf for f in cf.frames], dt=g.dt,
                         count=count, ert=ERT_DEFAULT).reshape(96, 96, 4)
    np.testing.assert_allclose(img, ref, rtol=0, atol=1e-4)
