"""The slice-pair layout (LAYOUT=pair): host buffer, renders, accumulation, counts, limits.

Entry (k, j, i) holds (v[k, j, i], v[k+1, j, i]); a sample reads two adjacent entries
twice (kernels/include/sample.h, lscem.layout.SlicePair).  Every layout hands the same
eight corners to the same interpolation, so a pair render equals the linear and cubic
renders *bit for bit* (assert_array_equal, NaN-aware), and the independent reference
(scipy.ndimage.map_coordinates in float64, lscem.reference) within the tolerances of
tests/test_render.py: 2e-5 of the value range, alpha 1e-5 absolute.  Accumulation over a
growing volume uses the tolerances of tests/test_accumulate.py and must take exactly the
full render's samples.  Odd volume and image sizes leave partial ray packets.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyopencl as cl
import pytest

import lscem
from lscem import params
from lscem.accumulate import Accumulator
from lscem.bench import model
from lscem.layout import LayoutError, SlicePair, pair_from_stack, pair_to_stack
from lscem.reference import reference_finish, reference_render
from lscem.render import Renderer

from conftest import smooth_volume, value_range

SHAPE = (11, 23, 19)              # odd: partial packets, no layout can hide a stride error
SIZE = (21, 17)
SPACING = (1.5, 0.6, 0.7)
AXIS, OBLIQUE = (0.0, 0.0, 0.0), (30.0, 20.0, 0.0)
DTYPES = [np.uint8, np.uint16, np.float32]


def _kw(mode, dtype=np.uint16):
    rng = value_range(dtype)
    if mode == "nearest":
        return {"threshold": 0.6 * rng}
    if mode == "alpha":
        return {"tf": lscem.TransferFunction.ramp(0.25 * rng, 0.95 * rng, opacity=0.2),
                "ert": 0.99}
    return {}


# --------------------------------------------------------------------- host layout
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("shape", [(2, 2, 2), (5, 9, 17), (11, 20, 13)])
def test_round_trip_recovers_every_voxel(dtype, shape):
    rng = np.random.default_rng(7)
    stack = (rng.random(shape) * 250).astype(dtype)
    sp = pair_from_stack(stack)
    assert sp.entries.shape == (shape[0] - 1,) + shape[1:] + (2,)
    np.testing.assert_array_equal(pair_to_stack(sp), stack)


def test_entries_are_a_voxel_and_the_one_below():
    """Independent check of the documented order: entry (k*ny + j)*nx + i of the flat
    buffer the kernels read is (v[k, j, i], v[k+1, j, i])."""
    rng = np.random.default_rng(10)
    stack = rng.integers(0, 60000, (7, 11, 13)).astype(np.uint16)
    flat = pair_from_stack(stack).flat()
    nz, ny, nx = stack.shape
    for (k, j, i) in [(0, 0, 0), (5, 10, 12), (3, 4, 7), (2, 8, 1)]:
        np.testing.assert_array_equal(flat[(k * ny + j) * nx + i], [stack[k, j, i], stack[k + 1, j, i]])
    # the two entries one read takes are adjacent in memory: four corners of row j
    e = (3 * ny + 4) * nx + 7
    np.testing.assert_array_equal(flat[e:e + 2].ravel(),
                                  [stack[3, 4, 7], stack[4, 4, 7], stack[3, 4, 8], stack[4, 4, 8]])


@pytest.mark.parametrize("dtype", DTYPES)
def test_slice_by_slice_equals_whole_build(dtype):
    rng = np.random.default_rng(8)
    stack = (rng.random((9, 14, 19)) * 250).astype(dtype)
    whole = pair_from_stack(stack)
    grown = SlicePair(stack.shape[1:], stack.shape[0], stack.dtype)
    written = []
    for k, s in enumerate(stack):
        written.append(grown.append(s))
        if k == 0:
            # the provisional layer 0: both planes slice 0, so z = 0 samples before slice 1
            np.testing.assert_array_equal(grown.entries[0, ..., 0], s)
            np.testing.assert_array_equal(grown.entries[0, ..., 1], s)
            np.testing.assert_array_equal(pair_to_stack(grown), stack[:1])
    assert written == [0] + list(range(stack.shape[0] - 1))
    np.testing.assert_array_equal(grown.entries, whole.entries)
    np.testing.assert_array_equal(pair_to_stack(grown), stack)


def test_append_touches_only_its_entry_layer():
    rng = np.random.default_rng(9)
    stack = rng.integers(1, 255, (6, 10, 12)).astype(np.uint8)
    sp = SlicePair(stack.shape[1:], 6, np.uint8)
    for s in stack[:4]:
        sp.append(s)
    before = sp.entries.copy()
    k = sp.append(stack[4])
    assert k == 3 and sp.layer_range(3) == (3 * 120, 4 * 120)
    changed = np.argwhere(np.any(before != sp.entries, axis=-1))
    assert len(changed) > 0 and np.all(changed[:, 0] == 3)


def test_memory_is_twice_the_raw_volume():
    from lscem.render import layout_needs

    shape = (40, 1024, 1024)
    raw = np.prod(shape) * 2
    assert SlicePair.nbytes_for(shape, np.uint16) == 39 * 1024 * 1024 * 4
    assert SlicePair.nbytes_for(shape, np.uint16) / raw == pytest.approx(2 * 39 / 40)
    assert pair_from_stack(np.zeros((5, 3, 4), np.float32)).nbytes == \
        SlicePair.nbytes_for((5, 3, 4), np.float32)
    nbytes, entries, limit = layout_needs(shape, np.uint16, "pair", 8)
    assert (nbytes, entries, limit) == (39 * 2 ** 22, 39 * 2 ** 20, 2 ** 32 - 1)
    lin = layout_needs(shape, np.uint16, "linear", 8)[0]
    cub = layout_needs(shape, np.uint16, "cubic", 8)[0]
    assert lin < nbytes < cub


def test_bad_slices_are_rejected():
    sp = SlicePair((4, 5), 3, np.uint16)
    with pytest.raises(LayoutError, match="shape"):
        sp.append(np.zeros((5, 4), np.uint16))
    with pytest.raises(LayoutError, match="dtype"):
        sp.append(np.zeros((4, 5), np.uint8))
    for _ in range(3):
        sp.append(np.zeros((4, 5), np.uint16))
    with pytest.raises(LayoutError, match="full"):
        sp.append(np.zeros((4, 5), np.uint16))
    with pytest.raises(LayoutError, match="at least 2"):
        SlicePair((1, 5), 3, np.uint16)
    with pytest.raises(LayoutError, match="3-D"):
        pair_from_stack(np.zeros((4, 5), np.uint16))


def test_the_table_and_the_renderer_know_the_layout(runtime):
    assert "pair" in params.LAYOUTS and "pair" in params.PARAMS["LAYOUT"].help
    assert params.PARAMS["LAYOUT"].to_define("pair") == "-DLAYOUT_PAIR"
    r = Renderer(runtime=runtime, layout="pair")
    assert r.layout == "pair" and r.base_params["LAYOUT"] == "pair"
    assert r.describe()["layout"] == "pair"
    # auto keeps its choice (linear on CPU devices; measured, README)
    if runtime.device.type & cl.device_type.CPU:
        assert Renderer(runtime=runtime).layout == "linear"


# --------------------------------------------------------------------- renders
_RENDERERS: dict = {}


def _renderer(runtime, variant, layout, march="float", **build):
    key = (variant, layout, march, tuple(sorted(build.items())))
    if key not in _RENDERERS:
        _RENDERERS[key] = Renderer(runtime=runtime, variant=variant, layout=layout,
                                   MARCH=march, **build)
    return _RENDERERS[key]


def _same(a, b):
    np.testing.assert_array_equal(a.partial, b.partial)
    assert a.samples == b.samples


@pytest.mark.parametrize("rot", [AXIS, OBLIQUE], ids=["axis", "oblique"])
@pytest.mark.parametrize("march", ["float", "fixed"])
@pytest.mark.parametrize("mode", params.MODES)
def test_pair_equals_linear_and_cubic_bit_for_bit(runtime, mode, march, rot):
    """Every mode, both variants, both marches, axis and oblique views (uint16; the other
    voxel types below)."""
    stack = smooth_volume(SHAPE, np.uint16, seed=4)
    vol = lscem.Volume(stack, SPACING)
    view = lscem.View(rotate=rot, size=SIZE, zoom=0.9)
    kw = _kw(mode)
    base = _renderer(runtime, "ndrange", "linear", march).render(vol, view, mode, **kw)
    assert base.samples > 0
    for variant in ("ndrange", "pipeline"):
        got = _renderer(runtime, variant, "pair", march).render(vol, view, mode, **kw)
        assert got.layout == "pair" and got.params["MARCH"] == march
        _same(got, base)
        _same(_renderer(runtime, variant, "cubic", march).render(vol, view, mode, **kw), base)


@pytest.mark.parametrize("dtype", [np.uint8, np.float32])
@pytest.mark.parametrize("mode", ["mip", "alpha", "nearest"])
def test_pair_equals_linear_and_cubic_for_every_voxel_type(runtime, mode, dtype):
    stack = smooth_volume(SHAPE, dtype, seed=5)
    vol = lscem.Volume(stack, SPACING)
    kw = _kw(mode, dtype)
    for rot in (AXIS, (-50.0, 10.0, 70.0)):
        view = lscem.View(rotate=rot, size=SIZE)
        base = _renderer(runtime, "ndrange", "linear").render(vol, view, mode, **kw)
        for variant in ("ndrange", "pipeline"):
            _same(_renderer(runtime, variant, "pair").render(vol, view, mode, **kw), base)
        _same(_renderer(runtime, "ndrange", "cubic").render(vol, view, mode, **kw), base)


def test_axis_mip_of_pair_is_numpy_max(runtime):
    rng = np.random.default_rng(1)
    for dtype in DTYPES:
        stack = (rng.random((13, 29, 37)) * (250 if dtype == np.uint8 else 4095)).astype(dtype)
        vol = lscem.Volume(stack, spacing=(3.0, 0.5, 0.5))
        for variant in ("ndrange", "pipeline"):
            f = _renderer(runtime, variant, "pair").render(vol, lscem.View(size=(37, 29)), "mip")
            np.testing.assert_array_equal(f.image, stack.max(axis=0).astype(np.float32))


@pytest.mark.parametrize("march", ["float", "fixed"])
@pytest.mark.parametrize("mode", params.MODES)
def test_pair_matches_the_reference(runtime, mode, march):
    """The independent reference (float64 map_coordinates at the march's positions)."""
    stack = smooth_volume((20, 33, 47), np.uint16)
    spacing = (2.0, 0.7, 0.5)
    view = lscem.View(rotate=(-50, 10, 70), size=(40, 30), zoom=0.8, step=0.8)
    kw = _kw(mode)
    f = _renderer(runtime, "pipeline", "pair", march).render(lscem.Volume(stack, spacing), view,
                                                             mode, **kw)
    g = f.geometry
    ref, info = reference_render(stack, spacing, view, mode,
                                 geometry=(g.p00, g.du, g.dv, g.dstep, g.dt), march=march,
                                 fix_bits=f.params["FIX_BITS"], **kw)
    assert f.samples == info["samples"] > 0
    if mode == "alpha":
        np.testing.assert_allclose(f.partial, ref, rtol=0, atol=1e-5)
        assert ref[..., 3].max() > 0.3
        return
    np.testing.assert_allclose(f.image, reference_finish(mode, ref), rtol=0,
                               atol=2e-5 * value_range(np.uint16))
    if mode in ("mip", "minip", "average"):
        np.testing.assert_array_equal(f.partial[..., 1], ref[..., 1])
    if mode == "nearest":
        np.testing.assert_array_equal(f.partial[..., 2], ref[..., 2])


@pytest.mark.parametrize("variant", ["ndrange", "pipeline"])
def test_pair_with_skipping_shading_perspective_and_clip(runtime, variant):
    """The features that fetch elsewhere (six shading neighbours, clamped at the box) or
    fewer samples (skipping, the clip) read the pair layout as the linear one."""
    stack = smooth_volume(SHAPE, np.uint16, seed=6)
    stack[:, :, : SHAPE[2] // 2] = 0                          # blocks to skip
    vol = lscem.Volume(stack, SPACING)
    tf = _kw("alpha")["tf"]
    cases = [
        ("alpha", lscem.View(rotate=OBLIQUE, size=SIZE), {"tf": tf}, {"skip": True}),
        ("nearest", lscem.View(rotate=OBLIQUE, size=SIZE),
         {"threshold": 1800.0, "shading": lscem.Shading()}, {}),
        ("alpha", lscem.View(rotate=(160.0, 20.0, 0.0), size=SIZE),
         {"tf": tf, "shading": lscem.Shading(gradient_opacity=60.0)}, {}),
        ("mip", lscem.View(rotate=(25.0, 15.0, 0.0), size=SIZE, perspective=45.0,
                           clip_box=(1.0, 14.0, 1.0, 12.0, 0.5, 11.0),
                           clip_planes=((0.3, 0.0, 1.0, 5.0),)), {}, {}),
    ]
    for mode, view, kw, build in cases:
        skip = build.get("skip", False)
        a = Renderer(runtime=runtime, variant=variant, layout="pair", skip=skip).render(
            vol, view, mode, **kw)
        b = Renderer(runtime=runtime, variant=variant, layout="linear", skip=skip).render(
            vol, view, mode, **kw)
        _same(a, b)


# --------------------------------------------------------------------- accumulation
@pytest.mark.parametrize("renderer_kind", ["ndrange", "pipeline", "ndrange-fixed"])
@pytest.mark.parametrize("mode,rot", [("mip", (30.0, 20.0, 0.0)), ("alpha", (30.0, 20.0, 0.0)),
                                      ("nearest", (-35.0, 25.0, 40.0)),
                                      ("average", (150.0, 30.0, 10.0)),     # from below
                                      ("alpha", (180.0, 0.0, 0.0))])        # from below
def test_accumulation_over_a_growing_pair_volume_equals_the_full_render(runtime, renderer_kind,
                                                                        mode, rot):
    """tests/test_accumulate.py's check with layout pair: after every slice the live
    image equals the full render of the slices so far (the same samples exactly), and
    the pair volume's device buffer holds exactly the entries of the slices so far
    (appending slice k uploads entry layer k-1 only; the first slice a provisional
    layer 0)."""
    variant, _, march = renderer_kind.partition("-")
    r = _renderer(runtime, variant, "pair", march or "float")
    stack = smooth_volume((9, 27, 31), np.uint16, seed=11)
    spacing = (2.0, 0.6, 0.5)
    view = lscem.View(rotate=rot, size=(30, 26), zoom=0.9)
    below = lscem.ray_geometry(view, stack.shape, spacing).dstep[2] < 0
    kw = {"threshold": 0.62 * 4095} if mode == "nearest" else \
        {"tf": lscem.TransferFunction.ramp(0.3 * 4095, 0.9 * 4095, opacity=0.25),
         "ert": 2.0 if below else 0.99} if mode == "alpha" else {}
    vol = lscem.Volume.growing(stack.shape[1:], stack.shape[0], stack.dtype, spacing)
    acc = Accumulator(r, vol, view, mode, **kw)
    host = SlicePair(stack.shape[1:], stack.shape[0], stack.dtype)
    for k in range(stack.shape[0]):
        vol.append(stack[k])
        host.append(stack[k])
        up = acc.update()
        assert up.slices == [k]
        dv = r.device_volume(vol)
        assert dv.layout == "pair" and dv.nbytes == host.nbytes
        got = np.empty_like(host.entries)
        cl.enqueue_copy(runtime.queue, got, dv.buffer).wait()
        # the layers written so far (the rest of the buffer is not yet defined)
        np.testing.assert_array_equal(got[: max(k, 1)], host.entries[: max(k, 1)])
        if k == 0:
            continue
        part = lscem.Volume(stack[: k + 1], spacing, global_nz=stack.shape[0])
        full = r.render(part, view, mode, **kw)
        if mode == "alpha":
            np.testing.assert_allclose(up.partial, full.partial, rtol=0, atol=1e-5)
        else:
            np.testing.assert_allclose(up.image, full.image, rtol=1e-5, atol=1e-5 * 4095)
        if mode in ("mip", "average"):
            np.testing.assert_array_equal(up.partial[..., 1], full.partial[..., 1])
        if mode == "nearest":
            np.testing.assert_array_equal(up.partial[..., 2], full.partial[..., 2])
    assert acc.exact
    # and the finished volume: the linear layout's full render, bit for bit
    lin = _renderer(runtime, variant, "linear", march or "float")
    _same(r.render(lscem.Volume(stack, spacing), view, mode, **kw),
          lin.render(lscem.Volume(stack, spacing), view, mode, **kw))


# --------------------------------------------------------------------- access counts
def test_access_counts_are_two_reads_and_eight_words_per_sample(runtime):
    stack = smooth_volume((16, 24, 32), np.uint16)
    vol = lscem.Volume(stack)
    view = lscem.View(size=(32, 24), rotate=(20, 10, 0))
    for lanes in (1, 8):
        r = Renderer(runtime=runtime, layout="pair", COUNT_ACCESS=1, LANES=lanes)
        f = r.render(vol, view, "mip")
        a = f.access
        assert a["volume_words"] == 4 * a["volume_reads"] and a["volume_bytes"] == 2 * a["volume_words"]
        if lanes == 1:                       # one lane: exactly the samples inside
            assert a["volume_reads"] == 2 * f.samples and a["volume_words"] == 8 * f.samples
        else:                                # lanes march the union of their ranges
            assert a["volume_reads"] >= 2 * f.samples
    # the pipeline counts the same; shading takes seven samples per sample
    p = Renderer(runtime=runtime, variant="pipeline", layout="pair", COUNT_ACCESS=1, LANES=1)
    fp = p.render(vol, view, "mip")
    assert fp.access["volume_reads"] == 2 * fp.samples
    tf = lscem.TransferFunction.ramp(800, 3500, opacity=0.2)
    a0 = p.render(vol, view, "alpha", tf=tf, ert=2.0).access
    a1 = p.render(vol, view, "alpha", tf=tf, ert=2.0, shading=lscem.Shading()).access
    assert a1["volume_reads"] == 7 * a0["volume_reads"] == 7 * 2 * fp.samples
    # against the other layouts, same frame
    lin = Renderer(runtime=runtime, layout="linear", COUNT_ACCESS=1, LANES=1, PAIR_READS=0)
    cub = Renderer(runtime=runtime, layout="cubic", COUNT_ACCESS=1, LANES=1)
    assert lin.render(vol, view, "mip").access["volume_reads"] == 8 * fp.samples
    assert cub.render(vol, view, "mip").access["volume_reads"] == fp.samples


def test_fpga_model_has_a_pair_row():
    """The model reads two reads of four voxels per sample from the kernel's loop table:
    two bus words where cubic needs one and linear eight."""
    assert model.volume_reads("pair") == (2, 4)
    assert model.words_per_sample("pair", "uint16", 512) == 2
    assert model.words_per_sample("pair", "float32", 64) == 4
    kw = dict(samples=10_000_000, rays=262_144, mode="mip", dtype="uint16")
    fps = {lay: model.predict("stratix10", layout=lay, **kw)["fps"] for lay in params.LAYOUTS}
    assert fps["linear"] < fps["pair"] <= fps["cubic"]


# --------------------------------------------------------------------- limits
class _Limits:
    def __init__(self, d, limit):
        self._d, self._limit = d, limit

    def __getattr__(self, k):
        if k in ("max_mem_alloc_size", "global_mem_size"):
            return self._limit
        return getattr(self._d, k)


def test_too_large_pair_volume_is_refused_naming_what_fits(runtime, monkeypatch):
    """Device limits shrunk, nothing large allocated: a pair buffer past them is refused
    before allocation, naming the layout that fits (linear here: 1x), or none."""
    from lscem import render as render_mod

    monkeypatch.setattr(render_mod, "_host_available", lambda: 1 << 40)
    r = Renderer(runtime=runtime, layout="pair")
    monkeypatch.setattr(r.rt, "device", _Limits(r.rt.device, 1 << 19))
    vol = lscem.Volume(np.zeros((40, 64, 64), np.uint16))        # linear 320 KiB, pair 624 KiB
    with pytest.raises(MemoryError, match=r"the pair volume buffer of 40x64x64 uint16 needs "
                       r"0\.6 MiB, more than the device .* allows \(0\.5 MiB per buffer, 0\.5 MiB "
                       r"in all\); the linear layout fits \(0\.3 MiB, voxels within its index "
                       r"range\): layout='linear' / --layout linear"):
        r.render(vol, lscem.View(size=(8, 8)))
    big = lscem.Volume.growing((64, 64), 80, np.uint16, (1, 1, 1))   # linear 0.6 MiB
    big.append(np.zeros((64, 64), np.uint16))
    big.append(np.zeros((64, 64), np.uint16))
    with pytest.raises(MemoryError, match=r"pair volume buffer of 80x64x64 .* no layout fits it "
                                          r"on this device: split it over MPI ranks"):
        r.render(big, lscem.View(size=(8, 8)))


# --------------------------------------------------------------------- CLI and MPI
def test_cli_render_and_acquire_take_layout_pair(tmp_path, capsys):
    from lscem.cli import main

    common = ["--phantom-shape", "9x40x36", "--rotate", "30,20,0", "--size", "37x29"]
    for layout in ("pair", "linear"):
        assert main(["render", *common, "--layout", layout, "-o", str(tmp_path / f"{layout}.npy"),
                     "--json"]) == 0
        rec = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        assert rec["layout"] == layout and rec["params"]["LAYOUT"] == layout
    np.testing.assert_array_equal(np.load(tmp_path / "pair.npy"), np.load(tmp_path / "linear.npy"))
    tiny = ["--interval", "0", "--phantom-shape", "5x48x40", "--size", "40x32",
            "--overview-size", "32x24"]
    for layout in ("pair", "linear"):
        assert main(["acquire", *tiny, "--layout", layout, "--out", str(tmp_path / layout)]) == 0
    capsys.readouterr()
    rep = json.loads((tmp_path / "pair" / "session.json").read_text())
    assert '"layout": "pair"' in json.dumps(rep)
    from PIL import Image

    for k in range(1, 6):
        a, b = (np.asarray(Image.open(tmp_path / lay / "slices" / f"acc-{k:04d}.png"))
                for lay in ("pair", "linear"))
        np.testing.assert_array_equal(a, b)


MPIEXEC = Path(sys.executable).with_name("mpiexec")


@pytest.mark.mpi
def test_mpi_render_with_layout_pair(tmp_path):
    """Sort-last over 2 ranks, each rank's slab (with its ghost slices) in the pair
    layout: the single process's image."""
    import importlib.util

    if not MPIEXEC.exists():
        pytest.skip(f"no mpiexec next to {sys.executable} (pip install mpich)")
    if importlib.util.find_spec("mpi4py") is None:
        pytest.skip("mpi4py is not installed")
    from lscem.cli import main

    common = ["--phantom-shape", "12x40x36", "--rotate", "30,20,0", "--size", "37x29",
              "--layout", "pair", "--mode", "alpha", "--shade"]
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(Path(lscem.__file__).parent.parent),
                                                      env.get("PYTHONPATH")]))
    env.pop("POCL_MAX_PTHREAD_COUNT", None)
    r = subprocess.run([str(MPIEXEC), "-n", "2", sys.executable, "-m", "lscem.cli", "render",
                        "--mpi", *common, "-o", str(tmp_path / "mpi.npy"), "--json"],
                       capture_output=True, text=True, env=env, timeout=180)
    assert r.returncode == 0, r.stderr[-3000:]
    rec = json.loads([ln for ln in r.stdout.splitlines() if ln.strip()][-1])
    assert rec["ranks"] == 2 and rec["layout"] == "pair"
    assert main(["render", *common, "-o", str(tmp_path / "one.npy")]) == 0
    np.testing.assert_allclose(np.load(tmp_path / "mpi.npy"), np.load(tmp_path / "one.npy"),
                               rtol=0, atol=1e-5)
