"""INLINE_BUILTINS (kernels/include/builtins.h): the compiler built-ins that replace the
OpenCL library's select, min, max, clamp, fmin, fmax, floor and ceil in emulation builds
give the library's images bit for bit, in every mode, variant, march and feature that
reaches those functions (ray set-up, clipping, perspective, shading, skipping,
accumulation behind and in front, odd image widths where packets have idle lanes)."""

from __future__ import annotations

import numpy as np
import pytest

import lscem
from lscem.accumulate import Accumulator
from lscem.render import Renderer

from conftest import mode_kw, smooth_volume


def _pair(runtime, **kw):
    return [Renderer(runtime=runtime, INLINE_BUILTINS=v, **kw) for v in (1, 0)]


def test_the_parameter_reaches_the_build(runtime):
    on, off = _pair(runtime)
    assert on.base_params["INLINE_BUILTINS"] == 1 and off.base_params["INLINE_BUILTINS"] == 0
    assert "-DINLINE_BUILTINS=1" in runtime.options(on.base_params)


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.float32])
@pytest.mark.parametrize("mode", ["mip", "minip", "average", "nearest", "alpha"])
@pytest.mark.parametrize("variant", ["ndrange", "pipeline"])
def test_images_are_bit_identical(runtime, variant, mode, dtype):
    stack = smooth_volume((17, 29, 27), dtype, seed=11)
    vol = lscem.Volume(stack, spacing=(1.5, 0.6, 0.6))
    view = lscem.View(rotate=(35, -25, 10), size=(29, 23), zoom=0.9)   # odd width
    a, b = (r.render(vol, view, mode, **mode_kw(mode, dtype)) for r in _pair(runtime, variant=variant))
    np.testing.assert_array_equal(a.partial, b.partial)
    assert np.isfinite(a.image).any()


@pytest.mark.parametrize("case", ["fixed", "clip", "perspective", "shade", "skip", "cubic", "lanes16"])
def test_features_are_bit_identical(runtime, case):
    stack = smooth_volume((16, 30, 26), np.uint16, seed=4)
    vol = lscem.Volume(stack, spacing=(1.2, 0.7, 0.7))
    view_kw = dict(rotate=(25, 40, 0), size=(31, 22))
    kw, mode, build = {}, "alpha", {}
    if case == "fixed":
        build = {"MARCH": "fixed"}
    elif case == "clip":
        view_kw.update(clip_box=(2.0, 15.0, 3.0, 18.0, 1.0, 16.0),
                       clip_planes=((0.3, -0.2, 1.0, 6.0), (-1.0, 0.0, 0.0, -15.0)))
    elif case == "perspective":
        view_kw.update(perspective=35.0)
    elif case == "shade":
        kw["shading"] = lscem.Shading(gradient_opacity=200.0)
    elif case == "skip":
        build, mode = {"skip": True}, "mip"
    elif case == "cubic":
        build = {"layout": "cubic"}
    elif case == "lanes16":
        build, mode = {"LANES": 16}, "nearest"
    kw.update(mode_kw(mode, np.uint16))
    view = lscem.View(**view_kw)
    a, b = (r.render(vol, view, mode, **kw) for r in _pair(runtime, **build))
    np.testing.assert_array_equal(a.partial, b.partial)


@pytest.mark.parametrize("rotate", [(30, 20, 0), (180, 15, 0)], ids=["behind", "in-front"])
@pytest.mark.parametrize("mode", ["mip", "alpha"])
def test_accumulation_is_bit_identical(runtime, rotate, mode):
    stack = smooth_volume((9, 26, 33), np.uint16, seed=8)
    view = lscem.View(rotate=rotate, size=(35, 27))
    images = []
    for r in _pair(runtime):
        vol = lscem.Volume.growing(stack.shape[1:], stack.shape[0], stack.dtype, (1.5, 0.6, 0.6))
        acc = Accumulator(r, vol, view, mode, **mode_kw(mode, np.uint16))
        seq = []
        for s in stack:
            vol.append(s)
            seq.append(acc.update().partial)
        acc.close()
        images.append(np.stack(seq))
    np.testing.assert_array_equal(images[0], images[1])
