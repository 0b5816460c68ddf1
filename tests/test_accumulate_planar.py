"""The one-channel NDRange live image: four planes updated in place (PARTIAL_PLANAR=1).

test_accumulate.py shows that its images, depths and counts equal a full render's in
every mode and view; here, what the form itself promises (kernels/include/composite.h):
an update reads only what its mode continues from, writes only the pixels it changed,
and is the same at every packet width and image width (packets that start anywhere in
a plane, and images narrower than a packet).
"""

from __future__ import annotations

import numpy as np
import pyopencl as cl
import pytest

import lscem
from lscem.accumulate import Accumulator, _Deferred
from lscem.render import Renderer

from conftest import smooth_volume, value_range


def _kw(mode):
    if mode == "nearest":
        return {"threshold": 0.55 * 4095}
    if mode == "alpha":
        return {"tf": lscem.TransferFunction.ramp(0.3 * 4095, 0.9 * 4095, opacity=0.25)}
    return {}


def test_the_live_image_is_planar_only_where_it_can_be(runtime):
    stack = smooth_volume((4, 12, 14), np.uint16, seed=1)
    view = lscem.View(size=(16, 12))
    vol = lscem.Volume.growing(stack.shape[1:], 4, stack.dtype, (1.0, 1.0, 1.0))
    acc = Accumulator(Renderer(runtime=runtime), vol, view, "mip")
    assert acc.planar and len(acc._fb) == 1                  # one image, in place
    acc.close()
    acc = Accumulator(Renderer(runtime=runtime, variant="pipeline"), vol, view, "mip")
    assert not acc.planar and len(acc._fb) == 2              # the pipeline's float4 images
    acc.close()


@pytest.mark.parametrize("mode,words", [("mip", 2), ("minip", 2), ("average", 2),
                                        ("nearest", 4), ("alpha", 4)])
def test_an_update_reads_what_its_mode_continues_from(runtime, mode, words):
    """COUNT_ACCESS=1: framebuffer words read per pixel by an update looking into the
    tissue -- MIP two (its maximum and count), not the float4 it read before."""
    stack = smooth_volume((5, 20, 24), np.uint16, seed=2)
    view = lscem.View(size=(32, 16))
    r = Renderer(runtime=runtime, COUNT_ACCESS=1)
    vol = lscem.Volume.growing(stack.shape[1:], 5, stack.dtype, (1.0, 1.0, 1.0))
    acc = Accumulator(r, vol, view, mode, **_kw(mode))
    vol.append(stack[0])
    vol.append(stack[1])
    acc.update()
    assert r.last_access["framebuffer_words"] == 0             # the first render reads none
    vol.append(stack[2])
    acc.update()
    assert r.last_access["framebuffer_words"] == words * 32 * 16
    acc.close()


def _device_planes(acc):
    w, h = acc.view.size
    out = np.empty((4, h, w), np.float32)
    cl.enqueue_copy(acc.renderer.rt.queue, out, acc._fb[0]).wait()
    return out


def _set_device_planes(acc, planes):
    cl.enqueue_copy(acc.renderer.rt.queue, acc._fb[0], np.ascontiguousarray(planes)).wait()


def test_an_update_writes_only_the_pixels_it_changes(runtime):
    """A marker in the depth plane survives an update wherever the maximum did not move,
    and is overwritten where it did: MIP writes nothing else."""
    stack = smooth_volume((4, 24, 40), np.uint16, seed=3)
    stack[2, :, :26] = 0                                  # the left part cannot move,
    stack[2, :, 30:] = 4095                               # the right part must
    view = lscem.View(size=(40, 24))
    vol = lscem.Volume.growing(stack.shape[1:], 4, stack.dtype, (1.0, 1.0, 1.0))
    acc = Accumulator(Renderer(runtime=runtime), vol, view, "mip")
    vol.append(stack[0])
    vol.append(stack[1])
    acc.update()
    before = _device_planes(acc)
    marked = before.copy()
    marked[2] = -7.0                                       # no depth is negative
    marked[3] = -9.0                                       # w: MIP never writes it
    _set_device_planes(acc, marked)
    vol.append(stack[2])
    acc.update(read=False)
    after = _device_planes(acc)
    moved = after[0] != before[0]
    assert moved[:, 32:].all() and not moved[:, :20].any()
    np.testing.assert_array_equal(after[2][~moved], -7.0)  # not written where nothing moved
    assert (after[2][moved] >= 0).all()                    # written where the maximum moved
    np.testing.assert_array_equal(after[3], -9.0)
    acc.close()


@pytest.mark.parametrize("lanes", [1, 4, 8, 16])
@pytest.mark.parametrize("width", [5, 17, 33])
@pytest.mark.parametrize("mode", ["mip", "average", "nearest", "alpha"])
def test_planar_updates_at_every_packet_and_image_width(runtime, lanes, width, mode):
    """Packets that start anywhere in a plane (widths not a multiple of LANES), images
    narrower than a packet: the accumulated image is the full render's."""
    stack = smooth_volume((6, 19, 23), np.uint16, seed=4)
    view = lscem.View(rotate=(20, 15, 0), size=(width, 11))
    r = Renderer(runtime=runtime, LANES=lanes, GATHER=int(lanes in (8, 16)), WG_X=1)
    kw = _kw(mode)
    vol = lscem.Volume.growing(stack.shape[1:], 6, stack.dtype, (1.0, 1.0, 1.0))
    acc = Accumulator(r, vol, view, mode, **kw)
    for k in range(6):
        vol.append(stack[k])
        up = acc.update()
    full = r.render(lscem.Volume(stack), view, mode, **kw)
    if mode == "alpha":
        np.testing.assert_allclose(up.partial, full.partial, rtol=0, atol=1e-5)
    else:
        np.testing.assert_allclose(up.image, full.image, rtol=1e-5, atol=1e-5 * value_range(stack.dtype))
        np.testing.assert_array_equal(up.partial[..., 1] > 0, full.partial[..., 1] > 0)
    if mode in ("mip", "average"):
        np.testing.assert_array_equal(up.partial[..., 1], full.partial[..., 1])
    acc.close()


def test_an_updates_partial_is_its_own_after_later_updates(runtime):
    """The planar image's partial form is made from the planes when first read: what an
    update returned stays that update's after the image has moved on in place, and is
    the partial form (h, w, 4) of a full render of the slices it held."""
    stack = smooth_volume((5, 20, 24), np.uint16, seed=5)
    view = lscem.View(rotate=(15, -10, 0), size=(28, 22))
    r = Renderer(runtime=runtime)
    vol = lscem.Volume.growing(stack.shape[1:], 5, stack.dtype, (1.0, 1.0, 1.0))
    acc = Accumulator(r, vol, view, "mip")
    ups = []
    for k in range(5):
        vol.append(stack[k])
        ups.append(acc.update())
    acc.close()
    for k in (1, 3):
        full = r.render(lscem.Volume(stack[:k + 1], (1.0, 1.0, 1.0), global_nz=5), view, "mip")
        part = ups[k].partial
        assert part.shape == (22, 28, 4) and part.flags.c_contiguous
        np.testing.assert_array_equal(part[..., 1], full.partial[..., 1])     # counts
        np.testing.assert_allclose(part[..., 0], full.partial[..., 0], rtol=1e-5)   # float march
        np.testing.assert_array_equal(ups[k].image, np.where(part[..., 1] > 0, part[..., 0], 0))
    assert not np.array_equal(ups[1].partial[..., 0], ups[3].partial[..., 0])
    # pickled (a worker process, a saved result): with the partial form it made
    import pickle

    assert isinstance(ups[2].__dict__["_partial"], _Deferred)        # not read yet
    fresh = pickle.loads(pickle.dumps(ups[2]))
    np.testing.assert_array_equal(fresh.partial, ups[2].partial)
    np.testing.assert_array_equal(fresh.image, ups[2].image)
