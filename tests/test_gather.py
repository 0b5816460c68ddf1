"""GATHER=1 (kernels/include/lanes.h): x86 gather built-ins in CPU builds give the images
of the per-lane loads (GATHER=0) bit for bit, in every layout and voxel type whose fetch
has a gathered path (sample.h: linear's corner pairs and float32 corners, the pair
layout's entries, the cubic cell's words), in the modes whose compositing gathers too
(alpha's transfer-function rows, composite.h) and with empty-space skipping (the block
keys, skip.h).

On a device without AVX2 gathers both builds are the same code and these tests compare
it with itself; the bench's `codegen` rows show whether the gathered build ran."""

from __future__ import annotations

import re

import numpy as np
import pyopencl as cl
import pytest

import lscem
from lscem.render import Renderer

from conftest import mode_kw, smooth_volume


_CACHE: dict = {}


def _renderers(runtime, layout="linear", skip=False):
    """GATHER=1 and GATHER=0 renderers of one layout (cached for the module)."""
    key = (layout, skip)
    if key not in _CACHE:
        # GATHER_TF=1, GATHER_CELLS=1 explicitly: the table's and the pair / cubic
        # layouts' gathers are tested on every CPU, also where the device's defaults
        # leave them out (lscem.runtime.CPU_PARAMS)
        _CACHE[key] = [Renderer(runtime=runtime, GATHER=g, GATHER_TF=1, GATHER_CELLS=1,
                                layout=layout, skip=skip)
                       for g in (1, 0)]
    return _CACHE[key]


def test_the_parameter_reaches_the_build(runtime):
    on, off = _renderers(runtime)
    assert on.base_params["GATHER"] == 1 and off.base_params["GATHER"] == 0
    assert "-DGATHER=0" in runtime.options(off.base_params)


def test_the_table_without_gathers_is_the_same_image(runtime):
    """GATHER_TF=0 (AMD CPUs' default): alpha's table by one load per lane, the voxels
    still gathered; the image of GATHER_TF=1 bit for bit."""
    stack = smooth_volume((15, 27, 37), np.uint16, seed=7)
    vol = lscem.Volume(stack, spacing=(1.4, 0.6, 0.6))
    view = lscem.View(rotate=(30, -20, 15), size=(37, 21), zoom=0.9)
    a, b = (Renderer(runtime=runtime, GATHER=1, GATHER_TF=t).render(
        vol, view, "alpha", **mode_kw("alpha", np.uint16)) for t in (1, 0))
    np.testing.assert_array_equal(a.partial, b.partial)


@pytest.mark.parametrize("layout", ["pair", "cubic"])
@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.float32])
def test_cells_without_gathers_are_the_same_image(runtime, layout, dtype):
    """GATHER_CELLS=0 (AMD CPUs' default): the pair entries and cubic cells by one wide
    load per lane, the rest still gathered; the image of GATHER_CELLS=1 bit for bit."""
    stack = smooth_volume((11, 23, 29), dtype, seed=8)
    vol = lscem.Volume(stack, spacing=(1.4, 0.6, 0.6))
    view = lscem.View(rotate=(25, 35, -10), size=(33, 19), zoom=0.9)
    for mode in ("mip", "alpha"):
        a, b = (Renderer(runtime=runtime, GATHER=1, GATHER_CELLS=g, layout=layout).render(
            vol, view, mode, **mode_kw(mode, dtype)) for g in (1, 0))
        np.testing.assert_array_equal(a.partial, b.partial)
        assert b.params["GATHER_CELLS"] == 0


def test_amd_cpus_default_to_the_tables_lane_loads(runtime, monkeypatch):
    from lscem import runtime as rtm

    if runtime.target is not None or not runtime.device.type & cl.device_type.CPU:
        pytest.skip("vendor defaults are for CPU devices in emulation")
    amd = bool(re.search("AMD", f"{runtime.device.vendor} {runtime.device.name}"))
    assert runtime.platform_params().get("GATHER_TF", 1) == (0 if amd else 1)
    assert runtime.platform_params().get("GATHER_CELLS", 1) == (0 if amd else 1)
    assert Renderer(runtime=runtime, GATHER_CELLS=1).base_params["GATHER_CELLS"] == 1
    monkeypatch.setitem(rtm.CPU_PARAMS, re.escape(runtime.device.name), {"GATHER_TF": 0})
    assert runtime.platform_params()["GATHER_TF"] == 0
    assert Renderer(runtime=runtime, GATHER_TF=1).base_params["GATHER_TF"] == 1   # asked: wins


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.float32])
@pytest.mark.parametrize("layout", ["linear", "pair", "cubic"])
@pytest.mark.parametrize("mode", ["mip", "nearest", "alpha"])
def test_images_are_bit_identical(runtime, layout, dtype, mode):
    stack = smooth_volume((15, 27, 37), dtype, seed=5)
    vol = lscem.Volume(stack, spacing=(1.4, 0.6, 0.6))
    view = lscem.View(rotate=(30, -20, 15), size=(37, 21), zoom=0.9)   # odd width: idle lanes
    a, b = (r.render(vol, view, mode, **mode_kw(mode, dtype)) for r in _renderers(runtime, layout))
    np.testing.assert_array_equal(a.partial, b.partial)
    assert np.isfinite(a.image).any() and np.ptp(a.image[np.isfinite(a.image)]) > 0


@pytest.mark.parametrize("layout", ["linear", "pair"])
def test_with_skipping(runtime, layout):
    stack = smooth_volume((15, 27, 37), np.uint16, seed=6)
    stack[:, :, :12] = 0                                   # empty blocks to skip
    vol = lscem.Volume(stack, spacing=(1.4, 0.6, 0.6))
    view = lscem.View(rotate=(25, 35, 0), size=(40, 24))
    for mode in ("mip", "alpha"):
        a, b = (r.render(vol, view, mode, **mode_kw(mode, np.uint16))
                for r in _renderers(runtime, layout, skip=True))
        np.testing.assert_array_equal(a.partial, b.partial)
