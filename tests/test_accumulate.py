"""Accumulative rendering equals a full ray cast of the volume so far.

Looking into the tissue (dstep_z > 0) each ray continues from its previous partial
pixel with the same compositing operations as the full render; with the float march
only the sample positions differ in the last bits (the slab's march starts at P + n0*D
instead of adding D n0 times); with the fixed-point march (MARCH=fixed) they are the
same integers.  Looking from below the new slab is composited over the image.
Tolerance: 1e-5 of the value range (12-bit data: 0.04 grey levels), alpha 1e-5
absolute (early termination off when looking from below, where it would cut the full
ray but not the accumulated one); the sets of samples must match exactly (counts).
"""

from __future__ import annotations

import numpy as np
import pytest

import lscem
from lscem.accumulate import Accumulator
from lscem.render import Renderer

from conftest import smooth_volume, value_range

VIEWS = [(0, 0, 0), (30, 20, 0), (-35, 25, 40), (180, 0, 0), (150, 30, 10)]
MODES = ["mip", "minip", "average", "nearest", "alpha"]


def _kw(mode, view_from_below):
    if mode == "nearest":
        return {"threshold": 0.62 * 4095}
    if mode == "alpha":
        return {"tf": lscem.TransferFunction.ramp(0.3 * 4095, 0.9 * 4095, opacity=0.25),
                "ert": 2.0 if view_from_below else 0.99}
    return {}


@pytest.fixture(scope="module", params=["ndrange", "pipeline", "ndrange-fixed"])
def renderer(request, runtime):
    variant, _, march = request.param.partition("-")
    return Renderer(variant=variant, runtime=runtime, MARCH=march or "float")


#: a clip box and two planes (µm) that cut every slab: accumulation stays exact with them
CLIP = {"clip_box": (1.0, 15.0, 1.5, 14.0, 0.0, 13.7),
        "clip_planes": ((0.2, 0.1, 1.0, 3.1), (1.0, -1.0, 0.3, -6.0))}


@pytest.mark.parametrize("clip", [{}, CLIP], ids=["", "clipped"])
@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("rot", VIEWS)
def test_accumulation_equals_full_render(renderer, mode, rot, clip):
    stack = smooth_volume((9, 27, 31), np.uint16, seed=11)
    spacing = (2.0, 0.6, 0.5)
    view = lscem.View(rotate=rot, size=(30, 26), zoom=0.9, **clip)
    below = lscem.ray_geometry(view, stack.shape, spacing).dstep[2] < 0
    kw = _kw(mode, below)
    vol = lscem.Volume.growing(stack.shape[1:], stack.shape[0], stack.dtype, spacing)
    acc = Accumulator(renderer, vol, view, mode, **kw)
    rng = value_range(stack.dtype)
    for k in range(stack.shape[0]):
        vol.append(stack[k])
        up = acc.update()
        assert up.slices == [k]
        if k == 0:
            continue
        # the same view: framed on the whole acquisition's box, as the growing volume is
        part = lscem.Volume(stack[: k + 1], spacing, global_nz=stack.shape[0])
        full = renderer.render(part, view, mode, **kw)
        if mode == "alpha":
            np.testing.assert_allclose(up.partial, full.partial, rtol=0, atol=1e-5)
        else:
            np.testing.assert_allclose(up.image, full.image, rtol=1e-5, atol=1e-5 * rng)
        if mode in ("mip", "minip", "average"):
            # the same samples, not one more or less: counts are exact
            np.testing.assert_array_equal(up.partial[..., 1], full.partial[..., 1])
        if mode in ("mip", "minip"):
            # where along the ray the extremum lies: the full render's sample
            np.testing.assert_array_equal(up.partial[..., 2], full.partial[..., 2])
        if mode == "nearest":
            np.testing.assert_array_equal(up.partial[..., 2], full.partial[..., 2])
            np.testing.assert_allclose(up.partial[..., 1], full.partial[..., 1], rtol=1e-6)
    assert acc.exact


def test_coalesced_update_absorbs_several_slices(renderer):
    stack = smooth_volume((8, 20, 22), np.uint16, seed=12)
    view = lscem.View(rotate=(25, -15, 0), size=(22, 20))
    vol = lscem.Volume.growing(stack.shape[1:], 8, stack.dtype, (1.5, 0.5, 0.5))
    acc = Accumulator(renderer, vol, view, "average")
    vol.append(stack[0])
    vol.append(stack[1])
    assert acc.update().slices == [0, 1]
    for k in range(2, 7):
        vol.append(stack[k])
    up = acc.update()
    assert up.slices == [2, 3, 4, 5, 6]
    assert acc.update().slices == []
    full = renderer.render(lscem.Volume(stack[:7], (1.5, 0.5, 0.5), global_nz=8), view,
                           "average")
    np.testing.assert_allclose(up.image, full.image, rtol=1e-6)


def test_view_change_rerenders_then_accumulates(renderer):
    stack = smooth_volume((7, 18, 20), np.uint16, seed=13)
    sp = (1.0, 0.5, 0.5)
    vol = lscem.Volume.growing(stack.shape[1:], 7, stack.dtype, sp)
    acc = Accumulator(renderer, vol, lscem.View(size=(20, 18)), "mip")
    for k in range(4):
        vol.append(stack[k])
        acc.update()
    v2 = lscem.View(rotate=(40, 10, 0), size=(24, 16))
    up = acc.set_view(v2)
    assert up.full_render and up.nz == 4
    full = renderer.render(lscem.Volume(stack[:4], sp, global_nz=7), v2, "mip")
    np.testing.assert_allclose(up.partial, full.partial, rtol=1e-5)
    for k in range(4, 7):
        vol.append(stack[k])
        up = acc.update()
    full = renderer.render(lscem.Volume(stack, sp), v2, "mip")
    np.testing.assert_allclose(up.partial, full.partial, rtol=1e-5)


def test_view_without_z_component_falls_back_to_rerender(renderer):
    stack = smooth_volume((6, 16, 18), np.uint16, seed=14)
    sp = (1.0, 1.0, 1.0)
    view = lscem.View(rotate=(90, 0, 0), size=(18, 16), zoom=0.8)
    vol = lscem.Volume.growing(stack.shape[1:], 6, stack.dtype, sp)
    acc = Accumulator(renderer, vol, view, "mip")
    assert not acc.exact
    for k in range(6):
        vol.append(stack[k])
        up = acc.update()
    assert up.full_render
    full = renderer.render(lscem.Volume(stack, sp), view, "mip")
    np.testing.assert_array_equal(up.partial, full.partial)


def test_display_never_blocks_and_catches_up(renderer):
    stack = smooth_volume((5, 16, 16), np.uint16, seed=15)
    vol = lscem.Volume.growing(stack.shape[1:], 5, stack.dtype, (1, 1, 1))
    acc = Accumulator(renderer, vol, lscem.View(size=(16, 16)), "mip")
    img, n = acc.display()
    assert n == 0 and not img.any()
    for k in range(5):
        vol.append(stack[k])
        acc.update()
    acc._wait_readbacks()
    img, n = acc.display()
    assert n == 5
    np.testing.assert_array_equal(img, stack.max(axis=0).astype(np.float32))


@pytest.mark.parametrize("variant", ["ndrange", "pipeline"])
@pytest.mark.parametrize("mode", MODES)
def test_fixed_point_march_accumulates_bit_exactly(runtime, variant, mode):
    """With MARCH=fixed a slab samples at the very integers the whole volume does, so
    continuing rays from the image so far (the slab behind) gives the full render bit
    for bit, every mode, after every slice (the float march differs in the last bits)."""
    stack = smooth_volume((8, 23, 29), np.uint16, seed=13)
    spacing = (2.0, 0.6, 0.5)
    view = lscem.View(rotate=(30, 20, 0), size=(27, 21))
    kw = _kw(mode, False)
    r = Renderer(variant=variant, runtime=runtime, MARCH="fixed")
    vol = lscem.Volume.growing(stack.shape[1:], stack.shape[0], stack.dtype, spacing)
    acc = Accumulator(r, vol, view, mode, **kw)
    for k in range(stack.shape[0]):
        vol.append(stack[k])
        up = acc.update()
        if k == 0:
            continue
        full = r.render(lscem.Volume(stack[: k + 1], spacing, global_nz=stack.shape[0]),
                        view, mode, **kw)
        np.testing.assert_array_equal(up.partial, full.partial)


@pytest.mark.parametrize("mode", ["mip", "nearest", "alpha"])
@pytest.mark.parametrize("rot", [(0, 0, 0), (25, 15, 0), (180, 0, 0), (160, -20, 10)])
def test_perspective_accumulation_equals_full_render(renderer, mode, rot):
    """With the eye above slice 0 (or below the last) every ray crosses the slices in
    order, so accumulation is exact under perspective too."""
    stack = smooth_volume((9, 27, 31), np.uint16, seed=11)
    spacing = (2.0, 0.6, 0.5)
    view = lscem.View(rotate=rot, size=(30, 26), perspective=50.0)
    g = lscem.ray_geometry(view, stack.shape, spacing)
    assert g.z_order == (1 if rot[0] < 90 else -1)
    kw = _kw(mode, g.z_order < 0)
    vol = lscem.Volume.growing(stack.shape[1:], stack.shape[0], stack.dtype, spacing)
    acc = Accumulator(renderer, vol, view, mode, **kw)
    for k in range(stack.shape[0]):
        vol.append(stack[k])
        up = acc.update()
        if k == 0:
            continue
        full = renderer.render(lscem.Volume(stack[: k + 1], spacing, global_nz=stack.shape[0]),
                               view, mode, **kw)
        if mode == "alpha":
            np.testing.assert_allclose(up.partial, full.partial, rtol=0, atol=1e-5)
        else:
            np.testing.assert_allclose(up.image, full.image, rtol=1e-5, atol=1e-5 * 4095)
        if mode == "nearest":
            np.testing.assert_array_equal(up.partial[..., 2], full.partial[..., 2])
        assert not up.full_render
    assert acc.exact


def test_perspective_eye_among_the_slices_is_refused(renderer):
    stack = smooth_volume((9, 27, 31), np.uint16, seed=11)
    spacing = (2.0, 0.6, 0.5)
    view = lscem.View(rotate=(90, 0, 0), size=(30, 26), perspective=50.0)
    assert lscem.ray_geometry(view, stack.shape, spacing).z_order == 0
    vol = lscem.Volume.growing(stack.shape[1:], stack.shape[0], stack.dtype, spacing)
    acc = Accumulator(renderer, vol, view, "mip")
    vol.append(stack[0])
    with pytest.raises(lscem.RenderError, match="eye above slice 0 or below the last"):
        acc.update()
    # a full render of the same view is fine
    assert renderer.render(lscem.Volume(stack, spacing), view, "mip").samples > 0
