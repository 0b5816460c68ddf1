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


@pytest.mark.parametrize("z_range,message", [
    ((1.0,), "2 or 3 values, got 1"),
    ((0.0, 1.0, 0, 5), "2 or 3 values, got 4"),
    (3.0, "must be \\(z_lo, z_hi\\)"),
    (("a", 1.0), "must be numbers"),
    ((0.0, float("nan")), "finite"),
    ((0.0, 1.0, 2), "lo_open 0 or 1"),
    ((0.0, 5.0), "outside the volume's slices 0..2"),
])
def test_bad_z_ranges_are_named(runtime, z_range, message):
    r = Renderer(runtime=runtime)
    vol = lscem.Volume(np.zeros((3, 4, 4), np.uint8))
    with pytest.raises(RenderError, match=message):
        r.render(vol, lscem.View(size=(4, 4)), z_range=z_range)


def test_a_two_value_z_range_is_closed_below(runtime):
    """(lo, hi) means (lo, hi, 0): the same image as the three-value form."""
    r = Renderer(runtime=runtime)
    data = np.random.default_rng(3).integers(0, 255, (5, 8, 8), dtype=np.uint8)
    vol = lscem.Volume(data)
    view = lscem.View(size=(8, 8), rotate=(10, 20, 0))
    two = r.render(vol, view, "average", z_range=(1, 3))
    three = r.render(vol, view, "average", z_range=(1.0, 3.0, 0))
    whole = r.render(vol, view, "average")
    np.testing.assert_array_equal(two.partial, three.partial)
    assert two.samples < whole.samples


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
    # of the layouts that fit, the one with the fewest reads per sample is named: pair
    with pytest.raises(MemoryError, match=r"cubic volume buffer .* needs 1\.\d MiB, more than "
                       r"the device .* the pair layout fits \(0\.3 MiB"):
        r.render(vol, lscem.View(size=(8, 8)))
    big = lscem.Volume(np.zeros((80, 64, 64), np.uint16))     # linear 0.6, pair 1.2, cubic 5 MiB
    limit = 1 << 19
    for layout in ("linear", "pair", "cubic"):
        with pytest.raises(MemoryError, match=r"no layout fits it on this device: split it over "
                                              r"MPI ranks"):
            Renderer(runtime=r.rt, layout=layout).render(big, lscem.View(size=(8, 8)))


class _Limits:
    """A device with the given memory limits (the rest as the real one)."""

    def __init__(self, d, limit):
        self._d, self._limit = d, limit

    def __getattr__(self, k):
        if k in ("max_mem_alloc_size", "global_mem_size"):
            return self._limit
        return getattr(self._d, k)


def test_index_widths_are_checked_before_allocating(runtime, monkeypatch):
    """The linear layout's 32-bit signed voxel offsets end at 2**31 - 1 voxels, the cubic
    layout's cell indices at 2**32 - 1: a volume past them is refused, naming the layout
    that fits (a growing volume's host array is calloc'ed: nothing is touched here)."""
    from lscem import render as render_mod

    vol = lscem.Volume.growing((1024, 1024), 2049, np.uint8, (1, 1, 1))   # 2.15e9 voxels
    for _ in range(2):
        vol.append(np.zeros((1024, 1024), np.uint8))
    r = Renderer(runtime=runtime, layout="linear")
    monkeypatch.setattr(r.rt, "device", _Limits(r.rt.device, 1 << 40))     # memory no limit
    monkeypatch.setattr(render_mod, "_host_available", lambda: 1 << 40)
    with pytest.raises(lscem.RenderError, match=r"2148532224 voxels in the linear layout, more "
                       r"than the kernels' 32-bit signed indices address \(2147483647\); the "
                       r"cubic layout fits \(16\.\d+ GiB"):
        r.render(vol, lscem.View(size=(8, 8)))
    # the cubic layout's own limit, on its own rule (no 4e9-cell volume needed)
    nbytes, cells, limit = render_mod.layout_needs((2049, 1024, 1024), np.uint8, "cubic", 8)
    # (2049 - 1) cell layers of (1024 - 1)^2 cells, each axis padded to whole bricks of 8
    assert cells == 2048 * 1024 * 1024 and limit == 2 ** 32 - 1 and nbytes == 8 * cells
    monkeypatch.setattr(render_mod, "CUBIC_MAX_CELLS", cells - 1)
    monkeypatch.setattr(render_mod, "LINEAR_MAX_VOXELS", 2 ** 40)
    with pytest.raises(lscem.RenderError, match=r"cells in the cubic layout, more than the "
                       r"kernels' 32-bit unsigned indices .* the pair layout fits \(4\.00 GiB, "
                       r"entries within its index range\)"):
        Renderer(runtime=r.rt, layout="cubic").render(vol, lscem.View(size=(8, 8)))
    # the slice-pair layout's limit likewise: (2049 - 1) entry layers of 1024^2 entries
    nbytes, entries, limit = render_mod.layout_needs((2049, 1024, 1024), np.uint8, "pair", 8)
    assert entries == 2048 * 1024 * 1024 and limit == 2 ** 32 - 1 and nbytes == 2 * entries
    monkeypatch.setattr(render_mod, "PAIR_MAX_ENTRIES", entries - 1)
    with pytest.raises(lscem.RenderError, match=r"2147483648 entries in the pair layout, more "
                       r"than the kernels' 32-bit unsigned indices .* the linear layout fits"):
        Renderer(runtime=r.rt, layout="pair").render(vol, lscem.View(size=(8, 8)))


def test_no_opencl_platform_says_how_to_get_pocl(monkeypatch):
    def none():
        raise cl.LogicError("clGetPlatformIDs", cl.status_code.PLATFORM_NOT_FOUND_KHR, "none")

    monkeypatch.setattr(cl, "get_platforms", none)
    with pytest.raises(NoDeviceError, match="pip install pocl-binary-distribution"):
        select_device()


def _fake_pocl_devices(monkeypatch, failures):
    """list_devices gives two PoCL CPU devices, 3.1 then 3.0, and build_failure the
    given reasons (None: builds)."""
    from lscem import runtime as rtm

    class Plat:
        def __init__(self, version):
            self.name, self.version = "Portable Computing Language", version

    class Dev:
        type = cl.device_type.CPU

        def __init__(self, version, name):
            self.platform, self.name = Plat(version), name

    devs = [Dev("OpenCL 3.0 PoCL 3.1+debian", "pthread-skylake-avx512"),
            Dev("OpenCL 3.0 PoCL 3.0-rc2", "pthread-generic")]
    infos = [rtm.DeviceInfo(d.platform.name, d.platform.version, d.name, "", "", 2, 1, 1, f"{i}:0")
             for i, d in enumerate(devs)]
    monkeypatch.setattr(rtm, "list_devices", lambda: list(zip(infos, devs)))
    monkeypatch.setattr(rtm, "build_failure", lambda d: failures[d.name])


def test_default_device_passes_over_a_pocl_that_cannot_compile(monkeypatch):
    """A PoCL whose LLVM does not know the CPU lists a device and fails every build: the
    default is the next PoCL that builds, whatever the version order says."""
    _fake_pocl_devices(monkeypatch, {"pthread-skylake-avx512": "error: unknown target CPU 'generic'",
                                     "pthread-generic": None})
    info, _ = select_device()
    assert info.device == "pthread-generic"
    _fake_pocl_devices(monkeypatch, {"pthread-skylake-avx512": None, "pthread-generic": None})
    assert select_device()[0].device == "pthread-skylake-avx512"      # the highest version


def test_no_pocl_that_compiles_says_why_and_what_to_install(monkeypatch):
    _fake_pocl_devices(monkeypatch, {"pthread-skylake-avx512": "error: x",
                                     "pthread-generic": "error: unknown target CPU 'generic'"})
    with pytest.raises(NoDeviceError, match=r"no PoCL CPU device here can compile a kernel: "
                       r".*pthread-skylake-avx512.*error: x.*unknown target CPU 'generic'.*"
                       r"apt-get install pocl-opencl-icd"):
        select_device()


def test_build_failure_names_the_compiler_error(runtime):
    from lscem.runtime import build_failure

    assert build_failure(runtime.device) is None      # the device the suite runs on builds


def test_unknown_device_lists_what_is_visible():
    with pytest.raises(NoDeviceError, match="no OpenCL device matches 'nonexistent-gpu'; visible: 0:0"):
        select_device("nonexistent-gpu")


def test_cpu_device_needs_the_host_memory_too(runtime, monkeypatch):
    """On a CPU device the buffer is host memory, and the cubic layout also keeps its
    cells on the host: refused when the machine has less free, naming what fits."""
    from lscem import render as render_mod

    if not render_mod._is_cpu(runtime.device):
        pytest.skip("the host-memory rule is for CPU devices")
    vol = lscem.Volume(np.zeros((40, 64, 64), np.uint16))   # linear 320 KiB, pair 624 KiB x 2,
    monkeypatch.setattr(render_mod, "_host_available", lambda: 2 << 20)   # cubic 2.5 MiB x 2
    with pytest.raises(MemoryError, match=r"cubic volume of .* needs 5\.\d MiB of this "
                       r"machine's memory \(the host cells and the CPU device's buffer\), "
                       r"more than the 2\.0 MiB available; the pair layout fits"):
        Renderer(runtime=runtime, layout="cubic").render(vol, lscem.View(size=(8, 8)))
    monkeypatch.setattr(render_mod, "_host_available", lambda: 1 << 20)
    with pytest.raises(MemoryError, match=r"pair volume of .* needs 1\.2 MiB of this "
                       r"machine's memory \(the host entries and the CPU device's buffer\), "
                       r"more than the 1\.0 MiB available; the linear layout fits"):
        Renderer(runtime=runtime, layout="pair").render(vol, lscem.View(size=(8, 8)))
    img = Renderer(runtime=runtime, layout="linear").render(vol, lscem.View(size=(8, 8))).image
    assert img.shape == (8, 8)
