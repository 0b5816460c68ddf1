"""Bad input gets a clear exception naming the problem."""

from __future__ import annotations

import numpy as np
import pyopencl as cl
import pytest

import lscem
from lscem.render import Renderer, RenderError
from lscem.runtime import NoDeviceError, select_device
from lscem.view import ViewError
from lscem.volume import VolumeError


@pytest.mark.parametrize("data,message", [
    (np.zeros((0, 4, 4), np.uint16), "empty"),
    (np.zeros(16, np.uint16), "1-D"),
    (np.zeros((2, 3, 4, 5), np.uint16), "4-D"),
    (np.zeros((3, 4, 4), np.int64), "dtype int64"),
    (np.zeros((3, 4, 4), np.complex64), "dtype complex64"),
    (np.zeros((3, 1, 4), np.uint8), "at least 2 voxels along y and x"),
])
def test_bad_arrays(data, message):
    with pytest.raises(VolumeError, match=message):
        lscem.Volume(data)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_values(bad):
    a = np.ones((3, 4, 4), np.float32)
    a[1, 2, 3] = bad
    with pytest.raises(VolumeError, match="1 NaN or Inf"):
        lscem.Volume(a)


@pytest.mark.parametrize("spacing", [(1, 1), (0, 1, 1), (1, -2, 1), (1, np.nan, 1), "abc", None])
def test_bad_spacing(spacing):
    with pytest.raises(VolumeError, match="spacing"):
        lscem.Volume(np.zeros((3, 4, 4), np.uint8), spacing=spacing)


@pytest.mark.parametrize("kw,message", [
    ({"size": (0, 10)}, "at least 1x1"),
    ({"size": (10, -1)}, "at least 1x1"),
    ({"step": 0.0}, "step must be a positive"),
    ({"step": -1.0}, "step must be a positive"),
    ({"step": float("nan")}, "step must be a positive"),
    ({"zoom": 0.0}, "zoom"),
    ({"rotate": (0, float("inf"), 0)}, "rotate"),
    ({"size": (3.5, 4)}, "size must be"),
])
def test_bad_views(kw, message):
    with pytest.raises(ViewError, match=message):
        lscem.View(**kw)


def test_bad_render_requests(runtime):
    r = Renderer(runtime=runtime)
    vol = lscem.Volume(np.zeros((3, 4, 4), np.uint8))
    with pytest.raises(RenderError, match="unknown mode 'foo'"):
        r.render(vol, lscem.View(size=(4, 4)), "foo")
    with pytest.raises(RenderError, match="takes a lscem.Volume"):
        r.render(np.zeros((3, 4, 4)), lscem.View(size=(4, 4)))
    with pytest.raises(RenderError, match="unknown variant"):
        Renderer(runtime=runtime, variant="gpu")
    with pytest.raises(RenderError, match="threshold must be finite"):
        r.render(vol, lscem.View(size=(4, 4)), "nearest", threshold=float("nan"))


def test_volume_larger_than_device_memory_is_refused_before_allocating(runtime, monkeypatch):
    """The check uses the device's limits; shrink them rather than allocate gigabytes."""
    r = Renderer(runtime=runtime, layout="cubic")
    limit = 1 << 20

    class Tiny:
        def __init__(self, d):
            self._d = d

        def __getattr__(self, k):
            if k in ("max_mem_alloc_size", "global_mem_size"):
                return limit
            return getattr(self._d, k)

    monkeypatch.setattr(r.rt, "device", Tiny(r.rt.device))
    vol = lscem.Volume(np.zeros((20, 64, 64), np.uint16))     # cubic: ~1.3 MiB > 1 MiB
    with pytest.raises(MemoryError, match=r"cubic volume buffer .* needs 1\.\d MiB, more than the device"):
        r.render(vol, lscem.View(size=(8, 8)))


def test_no_opencl_platform_says_how_to_get_pocl(monkeypatch):
    def none():
        raise cl.LogicError("clGetPlatformIDs", cl.status_code.PLATFORM_NOT_FOUND_KHR, "none")

    monkeypatch.setattr(cl, "get_platforms", none)
    with pytest.raises(NoDeviceError, match="pip install pocl-binary-distribution"):
        select_device()


def test_unknown_device_lists_what_is_visible():
    with pytest.raises(NoDeviceError, match="no OpenCL device matches 'nonexistent-gpu'; visible: 0:0"):
        select_device("nonexistent-gpu")
