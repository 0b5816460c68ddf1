"""Gradient shading (SHADE=1) against the float64 reference, closed forms and itself.

Tolerances.  The reference takes the gradient of the trilinear field with
scipy.ndimage.map_coordinates in float64 at the same positions; the kernels in float32.
Shading amplifies the gradient direction's rounding: the specular term ks ndl^n changes
by n ndl^(n-1) per unit of ndl (n = 24 by default), so the shaded images agree to
1e-4 of the value range (nearest: value x shade) and 5e-5 in premultiplied RGBA
(alpha), against 2e-5 and 1e-5 unshaded (measured: at most 3.3e-5 and 1.7e-5 over the
views here, the largest under perspective with the fixed-point march).
"""

from __future__ import annotations

import numpy as np
import pytest

import lscem
from lscem import cli
from lscem.accumulate import Accumulator
from lscem.phantom import sphere
from lscem.reference import reference_finish, reference_render
from lscem.render import Renderer

from conftest import smooth_volume

SPACING = (2.0, 0.7, 0.5)
TOL_NEAREST = 1e-4 * 4095
TOL_ALPHA = 5e-5
SHADINGS = [lscem.Shading(), lscem.Shading(ambient=0.1, diffuse=0.9, specular=0.5,
                                           shininess=8.0, gradient_opacity=50.0)]
VIEWS = [{"rotate": (0, 0, 0)}, {"rotate": (30, 20, 0)}, {"rotate": (180, 0, 0)},
         {"rotate": (-40, 15, 60), "perspective": 40.0}]


def _kw(mode):
    if mode == "nearest":
        return {"threshold": 0.6 * 4095}
    return {"tf": lscem.TransferFunction.ramp(0.25 * 4095, 0.95 * 4095, opacity=0.2), "ert": 0.99}


def _geometry(g):
    if g.perspective:
        return (g.p00, g.ddu, g.ddv, g.dir00, g.dt, g.n_eye)
    return (g.p00, g.du, g.dv, g.dstep, g.dt)


@pytest.mark.parametrize("march", ["float", "fixed"])
@pytest.mark.parametrize("si", range(len(SHADINGS)))
@pytest.mark.parametrize("vi", range(len(VIEWS)))
@pytest.mark.parametrize("mode", ["nearest", "alpha"])
def test_shaded_render_matches_reference(runtime, mode, vi, si, march):
    stack = smooth_volume((20, 33, 47), np.uint16)
    vol = lscem.Volume(stack, SPACING)
    view = lscem.View(size=(40, 30), step=0.8, **VIEWS[vi])
    sh = SHADINGS[si]
    f = Renderer(runtime=runtime, MARCH=march).render(vol, view, mode, shading=sh, **_kw(mode))
    assert f.params["SHADE"] == 1 and f.shading == sh
    ref, info = reference_render(stack, SPACING, view, mode, geometry=_geometry(f.geometry),
                                 march=march, fix_bits=f.params["FIX_BITS"], shading=sh,
                                 **_kw(mode))
    assert f.samples == info["samples"] > 0
    if mode == "alpha":
        np.testing.assert_allclose(f.partial, ref, rtol=0, atol=TOL_ALPHA)
        assert ref[..., 3].max() > 0.3
    else:
        np.testing.assert_array_equal(f.partial[..., 2], ref[..., 2])
        np.testing.assert_allclose(f.image, reference_finish(mode, ref, shaded=True), rtol=0,
                                   atol=TOL_NEAREST)
        hit = ref[..., 2] > 0
        # the shade factor varies: lit and unlit sides, not a constant
        assert np.ptp(ref[..., 3][hit]) > 0.3


def test_shading_changes_the_picture(runtime):
    stack = smooth_volume((20, 33, 47), np.uint16)
    vol = lscem.Volume(stack, SPACING)
    view = lscem.View(size=(40, 30), rotate=(30, 20, 0))
    r = Renderer(runtime=runtime)
    plain = r.render(vol, view, "alpha", **_kw("alpha"))
    lit = r.render(vol, view, "alpha", shading=lscem.Shading(), **_kw("alpha"))
    assert plain.params["SHADE"] == 0
    assert np.abs(lit.image[..., :3] - plain.image[..., :3]).max() > 0.05
    # the opacity is the transfer function's unless gradient opacity is on
    np.testing.assert_allclose(lit.image[..., 3], plain.image[..., 3], atol=1e-6)
    gop = r.render(vol, view, "alpha", shading=lscem.Shading(gradient_opacity=1e4), **_kw("alpha"))
    assert (gop.image[..., 3] <= plain.image[..., 3] + 1e-6).all()
    assert gop.image[..., 3].mean() < 0.9 * plain.image[..., 3].mean()


@pytest.mark.parametrize("variant,layout", [("ndrange", "linear"), ("pipeline", "cubic"),
                                            ("pipeline", "linear"), ("ndrange", "pair"),
                                            ("pipeline", "pair")])
@pytest.mark.parametrize("mode", ["nearest", "alpha"])
def test_shaded_variants_agree(runtime, variant, layout, mode):
    stack = smooth_volume((18, 31, 26), np.uint16, seed=3)
    vol = lscem.Volume(stack, (1.5, 0.6, 0.6))
    view = lscem.View(rotate=(35, -25, 10), size=(29, 23))
    sh = lscem.Shading(gradient_opacity=80.0)
    base = Renderer(runtime=runtime, layout="cubic").render(vol, view, mode, shading=sh, **_kw(mode))
    got = Renderer(runtime=runtime, variant=variant, layout=layout).render(
        vol, view, mode, shading=sh, **_kw(mode))
    np.testing.assert_array_equal(got.partial, base.partial)


def test_head_lit_sphere_is_brightest_at_its_centre(runtime):
    """A ball seen from above with the light at the eye: the surface faces the light
    (N . L = 1) at the ball's centre pixel only, so the shaded first hit is brightest
    there; at the rim the normal turns away and only the ambient term is left."""
    spacing, R = (0.5, 0.5, 0.5), 15.0
    shape = (81, 81, 81)
    centre = tuple((n - 1) / 2 * s for n, s in zip(shape, spacing))
    ball = sphere(shape, spacing, R, center_um=centre) * 4000.0
    from scipy import ndimage

    ball = ndimage.gaussian_filter(ball, 1.5).astype(np.float32)    # a smooth surface
    sh = lscem.Shading(ambient=0.2, diffuse=0.8, specular=0.0)
    f = Renderer(runtime=runtime).render(lscem.Volume(ball, spacing),
                                         lscem.View(size=(81, 81), step=0.25), "nearest",
                                         threshold=2000.0, shading=sh)
    shade = np.where(f.partial[..., 2] > 0, f.partial[..., 3], np.nan)
    y, x = np.unravel_index(np.nanargmax(shade), shade.shape)
    assert abs(y - 40) <= 1 and abs(x - 40) <= 1
    assert shade[40, 40] == pytest.approx(1.0, abs=0.01)              # ka + kd at N . L = 1
    # diffuse falls as cos of the angle between normal and view: at radius r on the
    # image, N . L = sqrt(1 - (r/R)^2)
    r_px = 20                                                           # 10 um of 15
    want = 0.2 + 0.8 * np.sqrt(1 - (r_px * spacing[1] / R) ** 2)
    assert shade[40, 40 + r_px] == pytest.approx(want, abs=0.03)


def test_shading_reads_seven_samples_per_sample(runtime):
    stack = smooth_volume((12, 20, 24), np.uint16)
    vol = lscem.Volume(stack, SPACING)
    view = lscem.View(rotate=(20, 10, 0), size=(24, 20))
    for layout in ("cubic", "pair", "linear"):
        r = Renderer(runtime=runtime, layout=layout, COUNT_ACCESS=1)
        r.render(vol, view, "alpha", ert=2.0, tf=_kw("alpha")["tf"])
        a0 = r.last_access
        r.render(vol, view, "alpha", ert=2.0, tf=_kw("alpha")["tf"], shading=lscem.Shading())
        a1 = r.last_access
        assert a0["volume_words"] > 0
        assert a1["volume_words"] == 7 * a0["volume_words"]
        assert a1["volume_reads"] == 7 * a0["volume_reads"]


@pytest.mark.parametrize("mode", ["nearest", "alpha"])
@pytest.mark.parametrize("rot", [(0, 0, 0), (25, 15, 0), (170, 10, 0)])
def test_shaded_accumulation_lags_one_slice_then_equals_the_full_render(runtime, mode, rot):
    """After k slices the shaded live image holds the samples up to slice k - 2 (their
    gradients need the slice after): a full render of those slices clipped there; after
    the last slice, the full render."""
    stack = smooth_volume((9, 27, 31), np.uint16, seed=11)
    spacing = (2.0, 0.6, 0.5)
    view = lscem.View(rotate=rot, size=(30, 26), zoom=0.9)
    kw = _kw(mode)
    if mode == "alpha":
        kw["ert"] = 2.0
    sh = lscem.Shading()
    r = Renderer(runtime=runtime)
    vol = lscem.Volume.growing(stack.shape[1:], stack.shape[0], stack.dtype, spacing)
    acc = Accumulator(r, vol, view, mode, shading=sh, **kw)
    nz = stack.shape[0]
    for k in range(nz):
        vol.append(stack[k])
        up = acc.update()
        last = k == nz - 1
        cover = k + 1 if last else k          # slices 0 .. cover-1 composited
        if cover < 2:
            continue
        part = lscem.Volume(stack[: k + 1], spacing, global_nz=nz)
        clip = None if last else (0.0, (cover - 1) * spacing[0], -1e3, 1e3, -1e3, 1e3)
        full = r.render(part, view.replace(clip_box=clip), mode, shading=sh, **kw)
        if mode == "alpha":
            np.testing.assert_allclose(up.partial, full.partial, rtol=0, atol=1e-5)
        else:
            np.testing.assert_array_equal(up.partial[..., 2], full.partial[..., 2])
            np.testing.assert_allclose(up.image, full.image, rtol=0, atol=1e-5 * 4095)
    whole = r.render(lscem.Volume(stack, spacing), view, mode, shading=sh, **kw)
    if mode == "alpha":
        np.testing.assert_allclose(up.partial, whole.partial, rtol=0, atol=1e-5)
    else:
        np.testing.assert_allclose(up.image, whole.image, rtol=0, atol=1e-5 * 4095)


def test_shading_is_refused_where_it_does_not_apply(runtime):
    vol = lscem.Volume(smooth_volume((6, 16, 16), np.uint16), SPACING)
    r = Renderer(runtime=runtime)
    with pytest.raises(lscem.RenderError, match="shading applies to alpha and nearest, not mip"):
        r.render(vol, lscem.View(size=(16, 16)), "mip", shading=lscem.Shading())
    with pytest.raises(lscem.RenderError, match="lscem.Shading"):
        r.render(vol, lscem.View(size=(16, 16)), "alpha", shading={"ambient": 1})
    with pytest.raises(ValueError, match="shininess"):
        lscem.Shading(shininess=0)
    with pytest.raises(ValueError, match="gradient_opacity"):
        lscem.Shading(gradient_opacity=-1)


def test_cli_shade(tmp_path, capsys):
    p = tmp_path / "v.npy"
    np.save(p, smooth_volume((10, 32, 32), np.uint16))
    assert cli.main(["render", str(p), "--spacing", "2,0.5,0.5", "--mode", "nearest", "--shade",
                     "--phong", "0.1,0.8,0.3,16", "--size", "32x32", "-o", str(tmp_path / "n.png"),
                     "--json"]) == 0
    import json

    rec = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rec["samples"] > 0 and (tmp_path / "n.png").is_file()
    for bad, msg in ((["--mode", "mip", "--shade"], "--shade applies to --mode alpha and nearest"),
                     (["--mode", "alpha", "--phong", "1,1,1,1"], "add --shade"),
                     (["--mode", "nearest", "--shade", "--gradient-opacity", "5"],
                      "--gradient-opacity modulates alpha")):
        assert cli.main(["render", str(p), "--spacing", "2,0.5,0.5", *bad, "-o", "/dev/null"]) == 2
        assert msg in capsys.readouterr().err
