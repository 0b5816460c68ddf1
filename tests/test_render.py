"""The ray caster against independent references.

Tolerances.  Both sides sample the same float32 ray parameters (their float64 origin is
checked separately against an independent geometry); the kernel marches by repeated
float32 addition and interpolates in float32, the reference interpolates in float64 at
the exact positions with scipy.ndimage.map_coordinates(order=1).  On the smooth test
volumes the difference stays below 1e-5 of the value range per sample; the tests allow
2e-5 of the range (12-bit data: 0.08 of a grey level).  Alpha: 1e-5 absolute in opacity
and premultiplied colour.
"""

from __future__ import annotations

import numpy as np
import pytest

import lscem
from lscem.reference import reference_finish, reference_geometry, reference_render
from lscem.render import Renderer

from conftest import smooth_volume, value_range

SPACING = (2.0, 0.7, 0.5)
VIEWS = [(0, 0, 0), (30, 20, 0), (-50, 10, 70), (180, 0, 0), (90, 0, 0), (0, -90, 0)]
VARIANTS = [("ndrange", "cubic"), ("pipeline", "cubic"), ("ndrange", "linear"),
            ("pipeline", "linear"), ("ndrange", "pair"), ("pipeline", "pair")]


@pytest.fixture(scope="module")
def renderers(runtime):
    return {vl: Renderer(variant=vl[0], layout=vl[1], runtime=runtime) for vl in VARIANTS}


def _kw(mode, dtype):
    rng = value_range(dtype)
    if mode == "nearest":
        return {"threshold": 0.6 * rng}
    if mode == "alpha":
        return {"tf": lscem.TransferFunction.ramp(0.25 * rng, 0.95 * rng, opacity=0.2),
                "ert": 0.99}
    return {}




@pytest.mark.parametrize("rot", VIEWS)
def test_geometry_matches_independent_derivation(rot):
    view = lscem.View(rotate=rot, size=(40, 30), zoom=0.8, pan=(1.5, -2.0), step=0.7)
    g = lscem.ray_geometry(view, (20, 33, 47), SPACING)
    p00, du, dv, dstep, dt = reference_geometry(view, (20, 33, 47), SPACING)
    for a, b in [(g.p00, p00), (g.du, du), (g.dv, dv), (g.dstep, dstep)]:
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-9)
    assert g.dt == pytest.approx(dt, rel=1e-12)
    # step is a max-norm in index space
    assert np.max(np.abs(g.dstep)) == pytest.approx(0.7, rel=1e-12)


@pytest.mark.parametrize("variant", VARIANTS, ids=lambda v: "-".join(v))
@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.float32])
def test_axis_aligned_mip_equals_numpy_max(renderers, variant, dtype):
    rng = np.random.default_rng(1)
    hi = 255 if dtype == np.uint8 else 4095
    stack = rng.integers(0, hi + 1, (13, 29, 37)).astype(dtype)
    if dtype == np.float32:
        stack = rng.random((13, 29, 37)).astype(np.float32)
    # anisotropic: z much coarser, still one slice per step for the axis view
    vol = lscem.Volume(stack, spacing=(3.0, 0.5, 0.5))
    f = renderers[variant].render(vol, lscem.View(size=(37, 29)), "mip")
    np.testing.assert_array_equal(f.image, stack.max(axis=0).astype(np.float32))
    np.testing.assert_array_equal(f.partial[..., 1], 13)
    # the slice of the max: NumPy's first argmax (integer data tie often)
    np.testing.assert_allclose(f.geometry.sample_z(f.depth), stack.argmax(axis=0), atol=1e-4)
    fmin = renderers[variant].render(vol, lscem.View(size=(37, 29)), "minip")
    np.testing.assert_array_equal(fmin.image, stack.min(axis=0).astype(np.float32))
    np.testing.assert_allclose(fmin.geometry.sample_z(fmin.depth), stack.argmin(axis=0),
                               atol=1e-4)
    # looking from below (rotate 180 about x) mirrors rows
    fb = renderers[variant].render(vol, lscem.View(size=(37, 29), rotate=(180, 0, 0)), "mip")
    np.testing.assert_array_equal(fb.image, stack.max(axis=0)[::-1].astype(np.float32))
    # from below the first max along the ray is the deepest one
    last = stack.shape[0] - 1 - stack[::-1].argmax(axis=0)
    np.testing.assert_allclose(fb.geometry.sample_z(fb.depth), last[::-1], atol=1e-4)


@pytest.mark.parametrize("march", ["float", "fixed"])
@pytest.mark.parametrize("mode", ["mip", "minip", "average", "nearest", "alpha"])
@pytest.mark.parametrize("rot", VIEWS)
def test_ndrange_matches_reference(renderers, runtime, mode, rot, march):
    """Both marches against the reference that follows them (float: the exact positions
    P + n*D; fixed: the kernel's integer positions, exactly)."""
    dtype = np.uint16
    stack = smooth_volume((20, 33, 47), dtype)
    vol = lscem.Volume(stack, spacing=SPACING)
    view = lscem.View(rotate=rot, size=(40, 30), zoom=0.8, step=0.8)
    kw = _kw(mode, dtype)
    r = renderers[("ndrange", "cubic")] if march == "float" else \
        Renderer(layout="cubic", runtime=runtime, MARCH="fixed")
    f = r.render(vol, view, mode, **kw)
    assert f.params["MARCH"] == march
    g = f.geometry
    ref, info = reference_render(stack, SPACING, view, mode,
                                 geometry=(g.p00, g.du, g.dv, g.dstep, g.dt), march=march,
                                 fix_bits=f.params["FIX_BITS"], **kw)
    assert f.samples == info["samples"] > 0
    if mode == "alpha":
        np.testing.assert_allclose(f.partial, ref, rtol=0, atol=1e-5)
        assert ref[..., 3].max() > 0.3          # the test sees real opacity
        return
    tol = 2e-5 * value_range(dtype)
    np.testing.assert_allclose(f.image, reference_finish(mode, ref), rtol=0, atol=tol)
    if mode in ("mip", "minip", "average"):
        np.testing.assert_array_equal(f.partial[..., 1], ref[..., 1])
    if mode in ("mip", "minip"):
        _check_extremum_depth(f, ref, info, stack, tol)
    if mode == "nearest":
        np.testing.assert_array_equal(f.partial[..., 2], ref[..., 2])
        hit = ref[..., 2] > 0
        assert 0 < hit.sum() < hit.size
        np.testing.assert_allclose(f.depth[hit], ref[..., 1][hit], rtol=1e-6)
        assert np.isnan(f.depth[~hit]).all()


def _check_extremum_depth(f, ref, info, stack, tol):
    """MIP/minIP depth: the sample the kernel names holds the extremum (the reference's
    value there, at the exact position, equals the reference's extremum within the
    tolerance), it lies on the ray's range, and it is the reference's own first extremum
    except where another sample ties within the tolerance."""
    from scipy import ndimage

    g, dt = f.geometry, f.geometry.dt
    some = ref[..., 1] > 0
    assert np.array_equal(np.isfinite(f.depth), some)
    assert np.isinf(f.partial[..., 2][~some]).all()       # +inf: no sample
    n = f.depth[some] / dt
    k = np.rint(n)
    np.testing.assert_allclose(n, k, rtol=0, atol=1e-3)  # a whole sample index
    assert ((k >= info["n0"][some]) & (k < info["n0"][some] + info["count"][some])).all()
    if f.params["MARCH"] == "fixed":        # the kernel's integer positions exactly
        from lscem.render import _rays32

        one = 2.0 ** f.params["FIX_BITS"]
        p32, d32 = _rays32(g)
        p0 = np.rint(p32.astype(np.float64) * one)[some]
        d0 = np.rint(np.broadcast_to(d32, p32.shape).astype(np.float64) * one)[some]
        pos = (p0 + k[:, None] * d0) / one
    else:
        pos = g.origins()[some] + k[:, None] * g.steps()[some]
    nz, ny, nx = stack.shape
    coords = np.stack([np.clip(pos[:, 2], 0, nz - 1), np.clip(pos[:, 1], 0, ny - 1),
                       np.clip(pos[:, 0], 0, nx - 1)])
    at = ndimage.map_coordinates(stack.astype(np.float64), coords, order=1, mode="nearest")
    np.testing.assert_allclose(at, ref[..., 0][some], rtol=0, atol=2 * tol)
    same = k == np.rint(ref[..., 2][some] / dt)
    assert same.mean() > 0.99, f"only {same.mean():.1%} of depths equal the reference's"


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.float32])
@pytest.mark.parametrize("mode", ["mip", "average", "nearest", "alpha"])
def test_all_variants_agree(renderers, runtime, dtype, mode):
    """Pipeline and NDRange, every layout, every brick preset: the same image."""
    stack = smooth_volume((18, 31, 26), dtype, seed=3)
    vol = lscem.Volume(stack, spacing=(1.5, 0.6, 0.6))
    view = lscem.View(rotate=(35, -25, 10), size=(29, 23), zoom=0.9)
    kw = _kw(mode, dtype)
    base = renderers[("ndrange", "cubic")].render(vol, view, mode, **kw).partial
    others = [r.render(vol, view, mode, **kw).partial for r in renderers.values()]
    for preset in ("pocl-small-brick", "pocl-large-brick", "pocl-unbricked"):
        for variant in ("ndrange", "pipeline"):
            r = Renderer(variant=variant, layout="cubic", preset=preset, runtime=runtime)
            others.append(r.render(vol, view, mode, **kw).partial)
    for variant in ("ndrange", "pipeline"):          # eight narrow reads, not pairs
        r = Renderer(variant=variant, layout="linear", runtime=runtime, PAIR_READS=0)
        others.append(r.render(vol, view, mode, **kw).partial)
    for lanes in (1, 4):                              # other packet widths
        r = Renderer(variant="ndrange", layout="linear", runtime=runtime, LANES=lanes)
        others.append(r.render(vol, view, mode, **kw).partial)
    for o in others:
        np.testing.assert_allclose(o, base, rtol=1e-6, atol=1e-6 * value_range(dtype))


def test_single_plane_renders_as_thin_slab(renderers):
    img = smooth_volume((1, 20, 24), np.uint16)[0]
    vol = lscem.Volume(img, spacing=(1.0, 0.5, 0.5))
    f = renderers[("ndrange", "cubic")].render(vol, lscem.View(size=(24, 20)), "mip")
    np.testing.assert_array_equal(f.image, img.astype(np.float32))


def test_pipeline_with_one_compute_unit_and_small_tiles(runtime, monkeypatch):
    """Many tiles, one compute unit: channels reset and counts add up across tiles."""
    import lscem.launch as launch_mod

    monkeypatch.setattr(launch_mod, "SAMPLE_BUDGET", 200)
    stack = smooth_volume((12, 21, 19), np.uint16, seed=5)
    vol = lscem.Volume(stack, spacing=(1.0, 1.0, 1.0))
    view = lscem.View(rotate=(20, 30, 0), size=(19, 21))
    a = Renderer(variant="pipeline", runtime=runtime, NUM_CU=1).render(vol, view, "average")
    b = Renderer(variant="ndrange", runtime=runtime).render(vol, view, "average")
    np.testing.assert_allclose(a.partial, b.partial, rtol=1e-6)


def test_channel_overflow_is_caught(runtime, monkeypatch):
    """An emulated channel too small for its stream raises, never writes out of bounds."""
    import lscem.render as render_mod
    from lscem.render import Renderer as R
    from lscem.runtime import ChannelError

    monkeypatch.setattr(render_mod, "packet_steps", lambda *a: 3)
    stack = smooth_volume((12, 16, 16), np.uint16)
    with pytest.raises(ChannelError, match="samples.*overflowed"):
        R(variant="pipeline", runtime=runtime).render(
            lscem.Volume(stack), lscem.View(size=(16, 16)), "mip")


@pytest.mark.parametrize("variant", ["ndrange", "pipeline"])
@pytest.mark.parametrize("mode", ["mip", "minip", "average", "nearest", "alpha"])
def test_empty_space_skipping_changes_nothing(runtime, variant, mode):
    """Sparse data (bright blobs in zeros): skipping gives the same image, fewer reads."""
    rng = np.random.default_rng(21)
    stack = np.zeros((24, 40, 44), np.uint16)
    for _ in range(6):
        z, y, x = rng.integers(3, 20), rng.integers(5, 35), rng.integers(5, 39)
        stack[z - 2:z + 2, y - 3:y + 3, x - 3:x + 3] = rng.integers(1500, 4095)
    from scipy import ndimage
    stack = ndimage.uniform_filter(stack, 3).astype(np.uint16)
    vol = lscem.Volume(stack, spacing=(1.0, 0.8, 0.8))
    view = lscem.View(rotate=(25, 35, 0), size=(40, 36))
    kw = _kw(mode, np.uint16)
    plain = Renderer(variant=variant, runtime=runtime, COUNT_ACCESS=1)
    skip = Renderer(variant=variant, runtime=runtime, skip=True, SKIP_BLOCK=4, COUNT_ACCESS=1)
    a = plain.render(vol, view, mode, **kw)
    b = skip.render(vol, view, mode, **kw)
    np.testing.assert_allclose(b.partial, a.partial, rtol=1e-6, atol=1e-6 * 4095)
    static_only = variant == "pipeline" and mode in ("mip", "minip")
    if static_only:
        assert b.access["volume_words"] == a.access["volume_words"]
    else:
        assert b.access["volume_words"] < 0.8 * a.access["volume_words"]


def test_access_counts_match_the_sample_count(runtime):
    """The instrumented build counts 8 words per fetched lane-sample: at least the
    samples inside the volume (lanes march the union of their ranges)."""
    stack = smooth_volume((16, 24, 32), np.uint16)
    vol = lscem.Volume(stack)
    for lanes in (1, 8):
        r = Renderer(runtime=runtime, COUNT_ACCESS=1, LANES=lanes)
        f = r.render(vol, lscem.View(size=(32, 24), rotate=(20, 10, 0)), "mip")
        words = f.access["volume_words"]
        assert words >= 8 * f.samples
        if lanes == 1:
            assert words == 8 * f.samples


def test_renderer_releases_device_buffers_of_dropped_volumes(runtime):
    """A renderer used on many volumes (a benchmark sweep, a session per patient) must not
    keep their device buffers alive."""
    import gc
    import weakref

    r = Renderer(runtime=runtime, layout="cubic")
    refs = []
    for seed in range(3):
        vol = lscem.Volume(smooth_volume((6, 12, 12), np.uint16, seed=seed))
        r.render(vol, lscem.View(size=(8, 8)), "nearest")
        refs.append(weakref.ref(vol))
        del vol
    gc.collect()
    assert all(ref() is None for ref in refs)
    assert len(r._volumes) == 0 and len(r._thresholds) == 0


CLIPS = [
    {"clip_box": (5.0, 31.0, 3.5, 18.0, 4.0, 19.5)},
    {"clip_planes": ((0.3, -0.2, 1.0, 12.0),)},
    {"clip_box": (0.0, 40.0, 2.0, 21.0, 0.0, 23.0),
     "clip_planes": ((1.0, 0.0, 0.0, 3.3), (-0.5, 1.0, 0.7, -4.0), (0.0, 0.0, -1.0, -30.0))},
]


@pytest.mark.parametrize("march", ["float", "fixed"])
@pytest.mark.parametrize("mode", ["mip", "average", "nearest", "alpha"])
@pytest.mark.parametrize("rot", [(0, 0, 0), (30, 20, 0), (-50, 10, 70), (180, 0, 0)])
@pytest.mark.parametrize("clip", CLIPS, ids=["box", "plane", "box+3planes"])
def test_clipped_render_matches_reference(renderers, runtime, clip, rot, mode, march):
    """Clip box and planes (µm) against the reference's own reading of them: the same
    samples (exact counts) and values."""
    dtype = np.uint16
    stack = smooth_volume((20, 33, 47), dtype)
    vol = lscem.Volume(stack, spacing=SPACING)
    view = lscem.View(rotate=rot, size=(40, 30), zoom=0.8, step=0.8, **clip)
    kw = _kw(mode, dtype)
    r = renderers[("ndrange", "cubic")] if march == "float" else \
        Renderer(layout="cubic", runtime=runtime, MARCH="fixed")
    f = r.render(vol, view, mode, **kw)
    g = f.geometry
    ref, info = reference_render(stack, SPACING, view, mode,
                                 geometry=(g.p00, g.du, g.dv, g.dstep, g.dt), march=march,
                                 fix_bits=f.params["FIX_BITS"], **kw)
    _, unclipped = reference_render(stack, SPACING, view.replace(clip_box=None, clip_planes=()), mode,
                               geometry=(g.p00, g.du, g.dv, g.dstep, g.dt), march=march,
                               fix_bits=f.params["FIX_BITS"], **kw)
    assert f.samples == info["samples"] > 0
    assert info["samples"] < unclipped["samples"]          # the clip does take samples away
    if mode == "alpha":
        np.testing.assert_allclose(f.partial, ref, rtol=0, atol=1e-5)
        return
    tol = 2e-5 * value_range(dtype)
    np.testing.assert_allclose(f.image, reference_finish(mode, ref), rtol=0, atol=tol)
    if mode in ("mip", "average"):
        np.testing.assert_array_equal(f.partial[..., 1], ref[..., 1])
    if mode == "nearest":
        np.testing.assert_array_equal(f.partial[..., 2], ref[..., 2])


@pytest.mark.parametrize("variant", VARIANTS, ids=lambda v: "-".join(v))
def test_clipped_variants_agree(renderers, variant):
    stack = smooth_volume((18, 31, 26), np.uint16, seed=3)
    vol = lscem.Volume(stack, spacing=(1.5, 0.6, 0.6))
    view = lscem.View(rotate=(35, -25, 10), size=(29, 23), zoom=0.9, **CLIPS[2])
    base = renderers[("ndrange", "cubic")].render(vol, view, "mip").partial
    np.testing.assert_array_equal(renderers[variant].render(vol, view, "mip").partial, base)


def test_clip_plane_through_a_ball_leaves_a_disc_of_known_radius(runtime):
    """A solid ball of radius R cut by the plane z >= zc (a distance h below its centre)
    seen from above: the first hit is on the cut face, a disc of radius sqrt(R^2 - h^2);
    outside it the ball's own surface, deeper."""
    from lscem.phantom import sphere

    spacing, R, h = (1.0, 0.5, 0.5), 20.0, 12.0
    shape = (60, 120, 120)
    centre = (29.5, 29.75, 29.75)
    ball = sphere(shape, spacing, R, center_um=centre)
    vol = lscem.Volume(ball, spacing)
    zc = centre[0] - h
    f = Renderer(runtime=runtime).render(
        vol, lscem.View(size=(120, 120), step=0.25, clip_planes=((0, 0, 1, zc),)), "nearest",
        threshold=0.5)
    z = f.geometry.sample_z(f.depth) * spacing[0]
    face = np.abs(z - zc) <= 0.25                      # within one step of the cut
    r_meas = np.sqrt(face.sum() * spacing[1] * spacing[2] / np.pi)
    assert r_meas == pytest.approx(np.sqrt(R**2 - h**2), abs=0.5)
    hit = np.isfinite(z)
    assert (z[hit] >= zc - 1e-3).all()                 # nothing taken above the plane
    assert np.sqrt(hit.sum() * 0.25 / np.pi) == pytest.approx(R, abs=0.5)   # the ball's outline


PERSPECTIVE_VIEWS = [
    {"rotate": (0, 0, 0), "perspective": 40.0},
    {"rotate": (30, 20, 0), "perspective": 60.0, "zoom": 1.3},
    {"rotate": (180, 0, 0), "perspective": 35.0, "distance": 80.0, "pan": (3.0, -2.0)},
    {"rotate": (-50, 10, 70), "perspective": 50.0, "clip_planes": ((0.0, 0.3, 1.0, 10.0),)},
]


def test_perspective_geometry_matches_independent_derivation():
    for kw in PERSPECTIVE_VIEWS:
        view = lscem.View(size=(40, 30), step=0.8, **kw)
        g = lscem.ray_geometry(view, (20, 33, 47), SPACING)
        ref = reference_geometry(view, (20, 33, 47), SPACING)
        assert g.perspective
        for a, b in zip((g.p00, g.ddu, g.ddv, g.dir00), ref[:4]):
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-9)
        assert g.dt == pytest.approx(ref[4], rel=1e-12) and g.n_eye == ref[5]
        # each ray's step is dt µm long, and the central ray looks along the view axis
        steps = g.steps()
        np.testing.assert_allclose(np.linalg.norm(steps * g.spacing, axis=-1), g.dt, rtol=1e-12)


@pytest.mark.parametrize("march", ["float", "fixed"])
@pytest.mark.parametrize("mode", ["mip", "minip", "average", "nearest", "alpha"])
@pytest.mark.parametrize("vi", range(len(PERSPECTIVE_VIEWS)))
def test_perspective_matches_reference(renderers, runtime, vi, mode, march):
    dtype = np.uint16
    stack = smooth_volume((20, 33, 47), dtype)
    vol = lscem.Volume(stack, spacing=SPACING)
    view = lscem.View(size=(40, 30), step=0.8, **PERSPECTIVE_VIEWS[vi])
    kw = _kw(mode, dtype)
    r = renderers[("ndrange", "cubic")] if march == "float" else \
        Renderer(layout="cubic", runtime=runtime, MARCH="fixed")
    f = r.render(vol, view, mode, **kw)
    assert f.params["PERSPECTIVE"] == 1
    g = f.geometry
    ref, info = reference_render(stack, SPACING, view, mode, march=march,
                                 geometry=(g.p00, g.ddu, g.ddv, g.dir00, g.dt, g.n_eye),
                                 fix_bits=f.params["FIX_BITS"], **kw)
    assert f.samples == info["samples"] > 0
    if mode == "alpha":
        np.testing.assert_allclose(f.partial, ref, rtol=0, atol=1e-5)
        return
    tol = 2e-5 * value_range(dtype)
    np.testing.assert_allclose(f.image, reference_finish(mode, ref), rtol=0, atol=tol)
    if mode in ("mip", "minip", "average"):
        np.testing.assert_array_equal(f.partial[..., 1], ref[..., 1])
    if mode in ("mip", "minip"):
        _check_extremum_depth(f, ref, info, stack, tol)
    if mode == "nearest":
        np.testing.assert_array_equal(f.partial[..., 2], ref[..., 2])


@pytest.mark.parametrize("variant", VARIANTS, ids=lambda v: "-".join(v))
@pytest.mark.parametrize("mode", ["mip", "nearest", "alpha"])
def test_perspective_variants_agree(renderers, variant, mode):
    stack = smooth_volume((18, 31, 26), np.uint16, seed=3)
    vol = lscem.Volume(stack, spacing=(1.5, 0.6, 0.6))
    view = lscem.View(rotate=(35, -25, 10), size=(29, 23), perspective=45.0)
    kw = _kw(mode, np.uint16)
    base = renderers[("ndrange", "cubic")].render(vol, view, mode, **kw).partial
    np.testing.assert_array_equal(renderers[variant].render(vol, view, mode, **kw).partial, base)


def test_perspective_cube_has_its_projected_size(runtime):
    """A cube of side a, centred, seen from the eye at distance D from its centre along
    z: its silhouette is the near face, a / (D - a/2) wide in units of the distance, so
    a / (D - a/2) / pitch pixels with pitch = 2 tan(fov/2) / (H - 1)."""
    shape, spacing, a = (81, 81, 81), (0.5, 0.5, 0.5), 20.0
    z, y, x = (np.arange(n) * s - (n - 1) / 2 * s for n, s in zip(shape, spacing))
    cube = ((np.abs(z)[:, None, None] <= a / 2) & (np.abs(y)[None, :, None] <= a / 2)
            & (np.abs(x)[None, None, :] <= a / 2)).astype(np.float32)
    fov, dist, size = 30.0, 90.0, 201
    f = Renderer(runtime=runtime).render(
        lscem.Volume(cube, spacing),
        lscem.View(size=(size, size), perspective=fov, distance=dist, step=0.25), "mip")
    pitch = 2 * np.tan(np.radians(fov) / 2) / (size - 1)
    # voxel centres within a/2 are 1; trilinear 0.5 lies half a voxel beyond the last
    a = a + spacing[0]
    want = a / (dist - a / 2) / pitch
    row = f.image[size // 2] > 0.5
    col = f.image[:, size // 2] > 0.5
    assert row.sum() == pytest.approx(want, abs=1.5) and col.sum() == pytest.approx(want, abs=1.5)
    # farther away, smaller: parallax the parallel view has not
    far = Renderer(runtime=runtime).render(
        lscem.Volume(cube, spacing),
        lscem.View(size=(size, size), perspective=fov, distance=2 * dist, step=0.25), "mip")
    assert (far.image[size // 2] > 0.5).sum() == pytest.approx(a / (2 * dist - a / 2) / pitch, abs=1.5)
