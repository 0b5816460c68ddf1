"""ON_SLICES=1 (kernels/include/sample.h, march.h): a packet whose every sample lies on
a slice -- the axis view, one slice per step -- fetches that slice's four corners
instead of the eight of two slices.  The images must be those of the eight-corner
fetch (ON_SLICES=0) bit for bit: in every mode, both marches, every packet width and
read path, looking into the tissue and from below, with the image turned in its plane,
at steps of two slices, in accumulation (where every update's samples sit on the
ring's last slice) and where the samples are not on slices (the test must fall back).
Accuracy against independent references is test_closed_form.py's and
test_render.py's; here only the equality of the two fetches."""

from __future__ import annotations

import numpy as np
import pytest

import lscem
from lscem.accumulate import Accumulator
from lscem.render import Renderer

from conftest import mode_kw, smooth_volume

MODES = ["mip", "minip", "average", "nearest", "alpha"]


def _pair(runtime, **build):
    return [Renderer(runtime=runtime, layout="linear", ON_SLICES=v, **build) for v in (1, 0)]


def _same(a, b):
    np.testing.assert_array_equal(a.partial, b.partial)
    assert a.samples == b.samples


def test_the_parameter_reaches_the_build(runtime):
    on, off = _pair(runtime)
    assert on.base_params["ON_SLICES"] == 1 and off.base_params["ON_SLICES"] == 0
    assert "-DON_SLICES=0" in runtime.options(off.base_params)


@pytest.mark.parametrize("view_kw,on", [(dict(), True), (dict(rotate=(0, 0, 35)), True),
                                        (dict(step=2.0), True), (dict(step=0.5), False),
                                        (dict(rotate=(20, 10, 0)), False),
                                        (dict(perspective=30.0, distance=80.0), False)])
def test_frames_off_slices_build_without_the_second_loop(runtime, view_kw, on):
    """The geometry decides (RayGeometry.on_slices): a frame none of whose samples can
    lie on slices is built with ON_SLICES=0, so its kernel has the one loop."""
    vol = lscem.Volume(smooth_volume((8, 20, 22), np.uint16, seed=1), spacing=(2.0, 0.5, 0.5))
    f = Renderer(runtime=runtime, layout="linear").render(vol, lscem.View(size=(24, 20), **view_kw), "mip")
    assert f.params["ON_SLICES"] == int(on)


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
@pytest.mark.parametrize("mode", MODES)
def test_axis_view_is_bit_identical(runtime, mode, dtype):
    stack = smooth_volume((13, 37, 41), dtype, seed=3)
    vol = lscem.Volume(stack, spacing=(2.0, 0.6, 0.6))
    view = lscem.View(size=(45, 33))                 # odd width: idle lanes in the last packet
    a, b = (r.render(vol, view, mode, **mode_kw(mode, dtype)) for r in _pair(runtime))
    _same(a, b)
    assert np.isfinite(a.image).any() and a.image.max() > 0


@pytest.mark.parametrize("build", [{"MARCH": "fixed"}, {"LANES": 1}, {"LANES": 8, "GATHER": 0},
                                   {"PAIR_READS": 0}, {"GATHER": 0}],
                         ids=lambda b: ",".join(f"{k}={v}" for k, v in b.items()))
def test_every_march_and_read_path(runtime, build):
    stack = smooth_volume((11, 29, 35), np.uint16, seed=5)
    vol = lscem.Volume(stack, spacing=(1.5, 0.7, 0.7))
    view = lscem.View(size=(37, 27))
    for mode in ("mip", "alpha"):
        a, b = (r.render(vol, view, mode, **mode_kw(mode, np.uint16)) for r in _pair(runtime, **build))
        _same(a, b)


@pytest.mark.parametrize("view_kw", [dict(rotate=(180, 0, 0)), dict(rotate=(0, 0, 35)),
                                     dict(step=2.0), dict(step=0.5), dict(rotate=(20, 10, 0)),
                                     dict(zoom=1.7, pan=(3.3, -2.1))],
                         ids=["from-below", "turned-in-plane", "two-slices", "half-slices",
                              "oblique", "zoomed"])
def test_other_views(runtime, view_kw):
    """From below and turned in the image plane: still on slices; half-slice steps and
    oblique views: not, so the test per packet must send them the eight-corner way."""
    stack = smooth_volume((12, 31, 33), np.uint16, seed=9)
    vol = lscem.Volume(stack, spacing=(2.5, 0.5, 0.5))
    view = lscem.View(size=(35, 29), **view_kw)
    for mode in ("mip", "nearest", "alpha"):
        a, b = (r.render(vol, view, mode, **mode_kw(mode, np.uint16)) for r in _pair(runtime))
        _same(a, b)


@pytest.mark.parametrize("mode", ["mip", "average", "alpha"])
@pytest.mark.parametrize("rotate", [(0, 0, 0), (180, 0, 0)], ids=["into", "from-below"])
def test_accumulation_on_slices(runtime, mode, rotate):
    """An update's samples lie on the device ring's last slice (offset fz = 1 in its
    first cell): every update as the eight-corner build's, and the last the full
    render's."""
    stack = smooth_volume((9, 26, 30), np.uint16, seed=12)
    spacing = (2.0, 0.6, 0.6)
    view = lscem.View(rotate=rotate, size=(34, 24))
    ups = []
    for r in _pair(runtime):
        vol = lscem.Volume.growing(stack.shape[1:], stack.shape[0], stack.dtype, spacing)
        acc = Accumulator(r, vol, view, mode, **mode_kw(mode, np.uint16))
        got = []
        for k in range(stack.shape[0]):
            vol.append(stack[k])
            got.append(acc.update().partial)
        acc.close()
        ups.append(got)
    for a, b in zip(*ups):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("view_kw", [dict(step=0.5), dict(rotate=(20, 10, 0)),
                                     dict(rotate=(0.5, 0, 0)), dict(step=1.5)],
                         ids=["half-slices", "oblique", "barely-tilted", "one-and-a-half"])
def test_the_kernel_falls_back_where_samples_are_off_slices(runtime, monkeypatch, view_kw):
    """With the host's test forced to say yes (RayGeometry.on_slices), frames whose
    samples are off slices build with ON_SLICES=1, and the kernel's own test per packet
    (march_on_slices) must send every packet the eight-corner way: the same image."""
    from lscem import view as view_mod

    stack = smooth_volume((12, 31, 33), np.uint16, seed=10)
    vol = lscem.Volume(stack, spacing=(2.5, 0.5, 0.5))
    view = lscem.View(size=(35, 29), **view_kw)
    b = {m: Renderer(runtime=runtime, layout="linear", ON_SLICES=0).render(
        vol, view, m, **mode_kw(m, np.uint16)) for m in ("mip", "nearest")}
    monkeypatch.setattr(view_mod.RayGeometry, "on_slices", property(lambda self: True))
    for m in ("mip", "nearest"):
        a = Renderer(runtime=runtime, layout="linear").render(vol, view, m, **mode_kw(m, np.uint16))
        assert a.params["ON_SLICES"] == 1
        _same(a, b[m])
