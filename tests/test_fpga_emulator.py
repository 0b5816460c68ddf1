"""The FPGA design executed: the -DINTEL_FPGA pipeline on Intel's FPGA emulator.

Intel's FPGA emulator (``pip install 'lscem[intel]'``, registered by lscem.icd) runs every
task kernel on a thread of its own and its channels are real FIFOs of the declared depth,
so the design is exercised as a board would run it: NUM_CU replicas per stage, each on a
command queue of its own, blocking on full and empty channels.  Each test renders on the
emulator and compares with the NDRange kernel on PoCL at the same view.

Reference and tolerance: both builds run the same operations in the same order (one
march, kernels/include/march.h; FP_CONTRACT OFF), so the images agree to float32
rounding: within TOL (1e-5) of the value range for the scalar modes, 1e-5 per RGBA
channel for alpha; nearest's depth maps agree to 1e-4 µm where both hit.  (Measured:
identical in every case here.)  Odd image and volume sizes leave partial ray packets
and partial bricks.  Each parameter value is covered at least once, not the cross
product, so that the tier stays well under 10 minutes on two cores.

Skipped, with the reason, where the emulator cannot load.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import numpy as np
import pyopencl as cl
import pytest

import lscem
from lscem.accumulate import Accumulator
from lscem.binary import BinaryError
from lscem.runtime import NoDeviceError, Runtime, platform_target

from conftest import smooth_volume, value_range

EMU = "FPGA Emulation"
TOL = 1e-5
SHAPE = (9, 37, 45)                  # z, y, x: odd, partial bricks of 8
SIZE = (43, 29)                      # image: partial packets of 8
SPACING = (2.0, 0.7, 0.6)
OBLIQUE = (30.0, 20.0, 0.0)


@pytest.fixture(scope="module")
def emu():
    try:
        rt = Runtime(EMU)
    except NoDeviceError as e:
        pytest.skip(f"Intel's FPGA emulator is not available: pip install 'lscem[intel]' ({e})")
    assert rt.target == "INTEL_FPGA"
    return rt


@pytest.fixture(scope="module")
def vol():
    return lscem.Volume(smooth_volume(SHAPE, np.uint16, seed=3), SPACING)


def _tf():
    return lscem.TransferFunction.ramp(800, 3500, opacity=0.4, unit=0.6)


def _kw(mode):
    return {"tf": _tf()} if mode == "alpha" else {"threshold": 2200.0} if mode == "nearest" else {}


def _reference(runtime, vol, view, mode, layout="cubic", march="fixed", **build):
    """PoCL's NDRange image with the emulator preset's march (intel-fpga-emu: fixed)."""
    r = lscem.Renderer(runtime=runtime, variant="ndrange", layout=layout, MARCH=march, **build)
    return r.render(vol, view, mode, **_kw(mode))


def _assert_same(got, ref, vol):
    scale = 1.0 if got.mode == "alpha" else value_range(vol.dtype)
    diff = np.abs(got.image.astype(np.float64) - ref.image) / scale
    assert np.nanmax(diff) <= TOL, f"max |emulator - PoCL| = {np.nanmax(diff) * scale:g}"
    if got.mode == "nearest":
        hit = np.isfinite(got.depth)
        assert np.array_equal(hit, np.isfinite(ref.depth))
        np.testing.assert_allclose(got.depth[hit], ref.depth[hit], atol=1e-4)
    assert got.samples == ref.samples


def _emu_renderer(emu, **kw):
    r = lscem.Renderer(runtime=emu, variant="pipeline", **kw)
    assert r.strategy.name == "device-pipeline"
    return r


def test_the_intel_fpga_build_is_what_runs(emu, vol):
    """The emulator runs the replicated task kernels of the -DINTEL_FPGA build."""
    r = _emu_renderer(emu, NUM_CU=3)
    assert r.describe()["target"] == "-DINTEL_FPGA" and r.preset == "intel-fpga-emu"
    f = r.render(vol, lscem.View(size=SIZE), "mip")
    assert f.params["NUM_CU"] == 3
    values = f.params
    prg = emu.program("raycast_pipeline.cl", values)
    names = set(prg.get_info(cl.program_info.KERNEL_NAMES).split(";"))
    want = {f"{s}_{c}" for s in ("ray_setup", "sample_fetch", "composite", "write_out")
            for c in range(values["NUM_CU"])}
    assert want == names, names                  # no emulation kernels (channel_sizes, ray_setup)
    assert f.strategy == "device-pipeline"
    assert "-DINTEL_FPGA" in emu.options(values)


@pytest.mark.parametrize("mode", lscem.MODES)
def test_every_mode_matches_pocl(emu, runtime, vol, mode):
    view = lscem.View(rotate=OBLIQUE, size=SIZE)
    got = _emu_renderer(emu, NUM_CU=2).render(vol, view, mode, **_kw(mode))
    _assert_same(got, _reference(runtime, vol, view, mode), vol)


@pytest.mark.parametrize("mode", ["mip", "alpha"])
def test_linear_layout(emu, runtime, vol, mode):
    view = lscem.View(rotate=(-25.0, 40.0, 10.0), size=SIZE)
    got = _emu_renderer(emu, layout="linear").render(vol, view, mode, **_kw(mode))
    assert got.params["PAIR_READS"] == 0 and got.layout == "linear"
    _assert_same(got, _reference(runtime, vol, view, mode, layout="linear"), vol)


@pytest.mark.parametrize("mode", ["mip", "alpha", "nearest"])
def test_pair_layout(emu, runtime, vol, mode):
    """The slice-pair layout's FPGA read (vload4 of two adjacent entries) in the device
    pipeline: PoCL's pair image, which is the linear layout's bit for bit."""
    view = lscem.View(rotate=(-25.0, 40.0, 10.0), size=SIZE)
    got = _emu_renderer(emu, layout="pair").render(vol, view, mode, **_kw(mode))
    assert got.layout == "pair" and got.params["LAYOUT"] == "pair"
    ref = _reference(runtime, vol, view, mode, layout="pair")
    _assert_same(got, ref, vol)
    np.testing.assert_array_equal(
        ref.partial, _reference(runtime, vol, view, mode, layout="linear").partial)


def test_pair_layout_ndrange_on_the_emulator(emu, runtime, vol):
    """The NDRange kernel of the -DINTEL_FPGA build reads the pair layout alike."""
    view = lscem.View(rotate=OBLIQUE, size=SIZE)
    got = lscem.Renderer(runtime=emu, variant="ndrange", layout="pair").render(vol, view, "alpha",
                                                                               tf=_tf())
    assert "-DINTEL_FPGA" in emu.options(got.params)
    _assert_same(got, _reference(runtime, vol, view, "alpha", layout="pair"), vol)


@pytest.mark.parametrize("mode", ["alpha", "nearest", "mip"])
def test_skipping_on(emu, runtime, mode):
    data = smooth_volume(SHAPE, np.uint16, seed=5)
    data[:, :, : SHAPE[2] // 2] = 0                     # empty half: blocks to skip
    v = lscem.Volume(data, SPACING)
    view = lscem.View(rotate=OBLIQUE, size=SIZE)
    got = _emu_renderer(emu, skip=True).render(v, view, mode, **_kw(mode))
    assert got.params["SKIP"] == 1
    _assert_same(got, _reference(runtime, v, view, mode), v)


@pytest.mark.parametrize("lanes,num_cu,mode", [(1, 1, "mip"), (8, 4, "alpha"), (4, 2, "average")])
def test_lanes_and_replicas(emu, runtime, vol, lanes, num_cu, mode):
    view = lscem.View(rotate=(10.0, -35.0, 0.0), size=SIZE)
    got = _emu_renderer(emu, LANES=lanes, NUM_CU=num_cu).render(vol, view, mode, **_kw(mode))
    assert (got.params["LANES"], got.params["NUM_CU"]) == (lanes, num_cu)
    _assert_same(got, _reference(runtime, vol, view, mode, LANES=lanes), vol)


@pytest.mark.parametrize("depth", [1, 512])
def test_channel_depth_extremes(emu, runtime, depth):
    """Depth 1 (the smallest legal FIFO: every element hands over between threads) and
    512 both work: the design does not depend on FIFO depth.  Depth 1 is slow on the
    emulator (a thread switch per element), so its frame is small."""
    v = lscem.Volume(smooth_volume((5, 19, 21), np.uint16, seed=9), SPACING)
    view = lscem.View(rotate=OBLIQUE, size=(17, 13))
    got = _emu_renderer(emu, CHANNEL_DEPTH=depth).render(v, view, "alpha", tf=_tf())
    assert got.params["CHANNEL_DEPTH"] == depth
    _assert_same(got, _reference(runtime, v, view, "alpha"), v)


@pytest.mark.parametrize("mode,rotate,layout", [("mip", (20.0, 30.0, 0.0), "cubic"),   # behind
                                                ("alpha", (160.0, 20.0, 0.0), "cubic"),  # in front
                                                ("mip", (20.0, 30.0, 0.0), "pair")])
def test_accumulation_through_the_device_pipeline(emu, runtime, mode, rotate, layout):
    """After every slice the accumulated image equals PoCL's full render of the slices
    so far (behind: rays continue from the image; in front: the slab goes over it;
    tolerances as tests/test_accumulate.py: the march starts at P + n0*D rather than
    adding D n0 times, and 'over' rounds)."""
    stack = smooth_volume((6, 27, 33), np.uint16, seed=11)
    view = lscem.View(rotate=rotate, size=(31, 23))
    below = lscem.ray_geometry(view, stack.shape, SPACING).dstep[2] < 0
    assert below == (mode == "alpha")
    kw = {"tf": _tf(), "ert": 2.0} if mode == "alpha" else {}
    r = _emu_renderer(emu, layout=layout)
    live = lscem.Volume.growing(stack.shape[1:], len(stack), stack.dtype, SPACING)
    acc = Accumulator(r, live, view, mode, **kw)
    ref_r = lscem.Renderer(runtime=runtime, variant="ndrange", layout=r.layout, MARCH="fixed")
    for k, s in enumerate(stack):
        live.append(s)
        up = acc.update()
        assert up.slices == [k]
        if k == 0:
            continue
        assert not up.full_render
        part = lscem.Volume(stack[: k + 1], SPACING, global_nz=len(stack))
        full = ref_r.render(part, view, mode, **kw)
        if mode == "alpha":
            np.testing.assert_allclose(up.partial, full.partial, rtol=0, atol=1e-5)
        else:
            np.testing.assert_allclose(up.image, full.image, rtol=1e-5,
                                       atol=1e-5 * value_range(stack.dtype))
            np.testing.assert_array_equal(up.partial[..., 1], full.partial[..., 1])
    acc.close()


def test_binary_saved_and_reloaded(emu, runtime, vol, tmp_path):
    from lscem import binary

    r = _emu_renderer(emu)
    values = r.params_for("mip", vol.dtype)
    path, side = binary.save(emu, tmp_path / "design.aocx", variant="pipeline", values=values)
    meta = json.loads(side.read_text())
    assert meta["target"] == "INTEL_FPGA" and meta["params"]["MODE"] == "mip"
    rt2 = Runtime(EMU)                                    # a fresh context: no program cache
    rb = lscem.Renderer(runtime=rt2, binary=path)
    assert rb.variant == "pipeline" and rb.describe()["binary"] == str(path)
    view = lscem.View(rotate=OBLIQUE, size=SIZE)
    _assert_same(rb.render(vol, view, "mip"), _reference(runtime, vol, view, "mip"), vol)
    assert rt2.binaries["raycast_pipeline.cl"].path == path
    with pytest.raises(lscem.RenderError, match="MODE: binary 'mip', requested 'alpha'"):
        rb.render(vol, view, "alpha", tf=_tf())
    with pytest.raises(lscem.RenderError, match="VOXEL_TYPE"):
        rb.render(lscem.Volume(vol.data.astype(np.float32), SPACING), view, "mip")
    with pytest.raises(BinaryError, match="variant='ndrange'"):
        lscem.Renderer(runtime=rt2, binary=path, variant="ndrange")
    with pytest.raises(BinaryError, match="built for INTEL_FPGA"):
        lscem.Renderer(runtime=runtime, binary=path)      # PoCL builds for emulation


@pytest.mark.parametrize("mode", ["mip", "nearest", "alpha"])
def test_clipped_view_on_the_emulator(emu, runtime, vol, mode):
    """The clip box and planes in ray set-up: the emulator takes PoCL's samples."""
    view = lscem.View(rotate=OBLIQUE, size=SIZE, clip_box=(1.0, 15.0, 2.0, 24.0, 1.0, 25.0),
                      clip_planes=((0.3, 0.2, 1.0, 6.0), (-1.0, 0.5, 0.0, -20.0)))
    got = _emu_renderer(emu).render(vol, view, mode, **_kw(mode))
    ref = _reference(runtime, vol, view, mode)
    full = _reference(runtime, vol, view.replace(clip_box=None, clip_planes=()), mode)
    assert got.samples < full.samples
    _assert_same(got, ref, vol)


@pytest.mark.parametrize("mode", ["mip", "nearest"])
def test_perspective_view_on_the_emulator(emu, runtime, vol, mode):
    """Perspective: a step per ray, carried with the packet through the rays channel to
    the fetch stage; the emulator's fixed-point march against PoCL's."""
    view = lscem.View(rotate=OBLIQUE, size=SIZE, perspective=45.0)
    got = _emu_renderer(emu).render(vol, view, mode, **_kw(mode))
    assert got.params["PERSPECTIVE"] == 1 and got.params["MARCH"] == "fixed"
    _assert_same(got, _reference(runtime, vol, view, mode), vol)


@pytest.mark.parametrize("mode", ["nearest", "alpha"])
def test_shaded_view_on_the_emulator(emu, runtime, vol, mode):
    """Gradient shading: the fetch stage sends (value, N.L, |g|) per lane down the samples
    channel; the emulator's image equals PoCL's."""
    view = lscem.View(rotate=OBLIQUE, size=SIZE)
    sh = lscem.Shading(gradient_opacity=60.0) if mode == "alpha" else lscem.Shading()
    got = _emu_renderer(emu).render(vol, view, mode, shading=sh, **_kw(mode))
    assert got.params["SHADE"] == 1
    ref = lscem.Renderer(runtime=runtime, variant="ndrange", layout="cubic", MARCH="fixed").render(
        vol, view, mode, shading=sh, **_kw(mode))
    _assert_same(got, ref, vol)


# In-process device-pipeline renders come before the tests that run the emulator in
# subprocesses (stalls, CLI): measured, an in-process render placed after those stalls
# (every stage still running at the watchdog, even a plain MIP) although each pair alone
# passed.  One cause found since: Intel's CPU runtime first used after the emulator
# (test_intels_cpu_runtime_after_the_emulator, lscem.runtime.intel_cpu_runtime_first);
# the order is kept.
_STALL = textwrap.dedent("""
    import sys, time, os
    import numpy as np
    import lscem
    from lscem.launch import PipelineStall
    from lscem.runtime import RuntimeBroken
    vol = lscem.Volume(lscem.phantom((6, 32, 32)), (3.0, 0.5, 0.5))
    r = lscem.Renderer("FPGA Emulation", variant="pipeline", watchdog_s=float(sys.argv[2]))
    view = lscem.View(size=(32, 32))
    r.render(vol, view, "mip")                       # fine
    r.strategy.fault = {sys.argv[1]: 1}              # one packet more than its neighbour sends
    t = time.monotonic()
    try:
        r.render(vol, view, "mip")
    except PipelineStall as e:
        print("STALL", round(time.monotonic() - t, 1), e, flush=True)
    try:
        r.render(vol, view, "mip")
    except RuntimeBroken as e:
        print("BROKEN", e, flush=True)
    os._exit(0)                                      # blocked tasks: no normal exit
""")


@pytest.mark.parametrize("stage,named", [("composite", "composite"), ("write_out", "write_out"),
                                         ("sample_fetch", "sample_fetch")])
def test_a_stalled_stage_is_an_error_naming_it(emu, stage, named):
    """A stage that waits for one packet more than its producer sends never finishes;
    the watchdog names it and the runtime refuses further work.  In a subprocess: the
    blocked tasks cannot be cancelled."""
    r = subprocess.run([sys.executable, "-c", _STALL, stage, "3"], capture_output=True,
                       text=True, timeout=180)
    out = r.stdout
    assert r.returncode == 0, r.stderr[-2000:]
    line = next(line for line in out.splitlines() if line.startswith("STALL"))
    assert f"stage {named} did not finish within 3 s" in line, out
    assert "start a new process" in line
    assert float(line.split()[1]) >= 3.0
    assert any(line.startswith("BROKEN") and "unusable" in line for line in out.splitlines())


def test_cli_render_json_names_the_device_pipeline(emu, tmp_path):
    """The issue's acceptance command."""
    out = tmp_path / "emu.png"
    r = subprocess.run([sys.executable, "-m", "lscem.cli", "render", "--phantom-shape", "16x64x64",
                        "--size", "64x64", "--variant", "pipeline", "--device", EMU, "--json",
                        "-o", str(out)], capture_output=True, text=True, timeout=300,
                       cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    rec = json.loads(r.stdout.strip().splitlines()[-1])
    assert rec["strategy"] == "device-pipeline" and rec["target"] == "-DINTEL_FPGA"
    assert rec["preset"] == "intel-fpga-emu" and rec["platform"].startswith("OpenCL 1.2 Intel(R) FPGA")
    assert out.is_file() and rec["samples"] > 0


_CLI_STALL = textwrap.dedent("""
    import sys
    import lscem.launch as L
    init = L.DevicePipeline.__init__
    def faulty(self, *a, **k):
        init(self, *a, **k)
        self.fault = {"composite": 1}
    L.DevicePipeline.__init__ = faulty
    from lscem.cli import main
    sys.exit(main(sys.argv[1:]))
""")


def test_cli_stall_exits_with_a_message(emu, tmp_path):
    """`lscem render` on a stalled pipeline prints the error and exits (status 3) rather
    than hanging on the blocked tasks at interpreter exit."""
    r = subprocess.run([sys.executable, "-c", _CLI_STALL, "render", "--phantom-shape", "6x32x32",
                        "--size", "32x32", "--variant", "pipeline", "--device", EMU,
                        "--watchdog", "2", "-o", str(tmp_path / "x.png")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 3, (r.returncode, r.stderr)
    assert "stage composite did not finish within 2 s" in r.stderr
    assert not (tmp_path / "x.png").exists()


def test_cli_acquire_keeps_everything_when_the_pipeline_stalls(emu, tmp_path):
    """A stall during acquisition: every slice is still recorded, the report names the
    stall, and the process exits (status 1, a render error) instead of hanging."""
    import tifffile

    out = tmp_path / "s"
    r = subprocess.run([sys.executable, "-c", _CLI_STALL, "acquire", "--device", EMU,
                        "--variant", "pipeline", "--phantom-shape", "6x32x32", "--size", "32x32",
                        "--overview-size", "32x32", "--interval", "0", "--watchdog", "2",
                        "--out", str(out), "--quiet"], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 1, (r.returncode, r.stderr)
    assert "stage composite did not finish" in r.stderr and "all 6 slices are in" in r.stderr
    rep = json.loads((out / "session.json").read_text())
    assert rep["totals"]["slices"] == 6
    # the session's kernel warm-up stalls first (and is not fatal); the live render then
    # finds the runtime broken, with the stall's message
    assert rep["render_error"]["type"] in ("PipelineStall", "RuntimeBroken")
    assert "stage composite did not finish" in rep["render_error"]["message"]
    with tifffile.TiffFile(out / "recording.tif") as t:
        assert len(t.pages) == 6


def test_cli_acquire_accumulates_through_the_device_pipeline(emu, tmp_path):
    out = tmp_path / "session"
    r = subprocess.run([sys.executable, "-m", "lscem.cli", "acquire", "--device", EMU,
                        "--variant", "pipeline", "--phantom-shape", "6x48x48", "--size", "48x48",
                        "--overview-size", "48x48", "--interval", "0", "--out", str(out),
                        "--quiet"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    rep = json.loads((out / "session.json").read_text())
    text = json.dumps(rep)
    assert '"strategy": "device-pipeline"' in text and '"-DINTEL_FPGA"' in text
    assert len(list((out / "slices").glob("acc-*.png"))) == 6


def test_platform_targets():
    assert platform_target("Intel(R) FPGA Emulation Platform for OpenCL(TM)") == "INTEL_FPGA"
    assert platform_target("Intel(R) FPGA SDK for OpenCL(TM)") == "INTEL_FPGA"
    assert platform_target("Intel(R) OpenCL") is None
    assert platform_target("Portable Computing Language") is None
    assert platform_target("Xilinx") == "XILINX_FPGA"


_FIFO_SRC = """
#pragma OPENCL EXTENSION cl_intel_channels : enable
channel int c __attribute__((depth(DEPTH)));
__attribute__((max_global_work_dim(0))) __kernel void produce(int n)
{ for (int i = 0; i < n; i++) write_channel_intel(c, i); }
__attribute__((max_global_work_dim(0))) __kernel void consume(int n, __global int* out)
{ int s = 0; for (int i = 0; i < n; i++) s += read_channel_intel(c) == i; out[0] = s; }
"""


@pytest.mark.parametrize("depth", [4, 512])
def test_the_emulator_honours_channel_depth(emu, depth):
    """The premise of the depth tests: a producer alone fills exactly `depth` elements
    and then blocks until a consumer drains the channel (so a design that needs deeper
    FIFOs deadlocks here as on hardware)."""
    import time

    with emu.build_log_filter():
        prg = cl.Program(emu.context, _FIFO_SRC).build(options=[f"-DDEPTH={depth}"])
    produce, consume = cl.Kernel(prg, "produce"), cl.Kernel(prg, "consume")
    qp, qc = emu.stage_queue("fifo-p", depth), emu.stage_queue("fifo-c", depth)
    out = cl.Buffer(emu.context, cl.mem_flags.READ_WRITE, size=4)
    fits = produce(qp, (1,), (1,), np.int32(depth))
    qp.flush()
    fits.wait()                                         # depth elements fit: it finishes
    drain = consume(qc, (1,), (1,), np.int32(depth), out)
    drain.wait()
    n = depth + 16
    ev = produce(qp, (1,), (1,), np.int32(n))
    qp.flush()
    time.sleep(1.0)
    assert ev.command_execution_status != cl.command_execution_status.COMPLETE
    done = consume(qc, (1,), (1,), np.int32(n), out)
    qc.flush()
    done.wait()
    ev.wait()
    got = np.empty(1, np.int32)
    cl.enqueue_copy(qc, got, out).wait()
    assert got[0] == n                                  # every element, in order


@pytest.mark.parametrize("variant", ["ndrange", "pipeline"])
def test_intels_cpu_runtime_renders_what_pocl_does(runtime, vol, variant):
    """The other runtime lscem[intel] brings: an ordinary CPU device (emulated channels),
    its benign build logs filtered under the strict warning rules."""
    try:
        rt = Runtime("Intel(R) OpenCL")
    except NoDeviceError as e:
        pytest.skip(f"Intel's CPU runtime is not available: pip install 'lscem[intel]' ({e})")
    assert rt.target is None
    view = lscem.View(rotate=OBLIQUE, size=SIZE)
    r = lscem.Renderer(runtime=rt, variant=variant)
    for mode in ("mip", "alpha"):
        got = r.render(vol, view, mode, **_kw(mode))
        _assert_same(got, _reference(runtime, vol, view, mode, layout=r.layout,
                                     march=got.params["MARCH"]), vol)


_CPU_AFTER_EMULATOR = textwrap.dedent("""
    import os, sys, time, numpy as np, pyopencl as cl, lscem
    from lscem import runtime as R
    sys.path.insert(0, sys.argv[1])
    from conftest import smooth_volume
    vol = lscem.Volume(smooth_volume((6, 20, 24), np.uint16, seed=3), (2.0, 0.7, 0.6))
    view = lscem.View(rotate=(30, 20, 0), size=(24, 16))
    if sys.argv[2] == "unguarded":           # what a process did before the guard
        R.intel_cpu_runtime_first = lambda device: None
    def emu(num_cu):
        r = lscem.Renderer("FPGA Emulation", variant="pipeline", watchdog_s=20, NUM_CU=num_cu)
        return r.render(vol, view, "mip").image
    a = emu(1)
    R.Runtime("Intel(R) OpenCL")             # the CPU runtime's first context, after
    try:
        b = emu(2)                               # eight concurrent tasks
        print("SAME" if np.array_equal(a, b) else "DIFFERENT", flush=True)
    except lscem.launch.PipelineStall as e:
        print("STALL", e, flush=True)
    os._exit(0)                              # blocked tasks: no normal exit
""")


@pytest.mark.parametrize("guard", ["guarded", "unguarded"])
def test_intels_cpu_runtime_after_the_emulator(emu, guard):
    """Intel's CPU runtime first used after the emulator has run: the emulator's
    multi-task designs still run (lscem.runtime.intel_cpu_runtime_first made the CPU
    runtime's context before the emulator's).  Without that guard the same process
    stalls with no stage finished (measured with the 2025.0.5 wheels; skipped where a
    runtime does not), so the guard is what makes the difference, not luck."""
    try:
        Runtime("Intel(R) OpenCL")
    except NoDeviceError as e:
        pytest.skip(f"Intel's CPU runtime is not available: pip install 'lscem[intel]' ({e})")
    import pathlib

    here = str(pathlib.Path(__file__).resolve().parent)
    r = subprocess.run([sys.executable, "-c", _CPU_AFTER_EMULATOR, here, guard],
                       capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stdout + r.stderr[-2000:]
    if guard == "guarded":
        assert "SAME" in r.stdout, r.stdout
    elif "STALL" not in r.stdout:
        pytest.skip("these runtimes do not stall in that order here: the guard is not "
                    f"needed with them ({r.stdout.strip()})")
    else:
        assert "finished: none" in r.stdout, r.stdout


_TWO_CHANNELS = textwrap.dedent("""
    import sys, numpy as np, lscem
    from lscem.runtime import Runtime
    from lscem.volume import ChannelVolume
    sys.path.insert(0, sys.argv[1])
    from conftest import smooth_volume
    SHAPE, SIZE, SPACING = (9, 37, 45), (43, 29), (2.0, 0.7, 0.6)
    tf0 = lscem.TransferFunction.ramp(800, 3500, opacity=0.4, unit=0.6)
    tf1 = lscem.TransferFunction.ramp(500, 3000, opacity=0.3, unit=0.6)
    data = np.stack([smooth_volume(SHAPE, np.uint16, seed=3 + k) for k in range(2)])
    cv = ChannelVolume(data, SPACING)
    view = lscem.View(rotate=(30.0, 20.0, 0.0), size=SIZE)
    # pixels of two planes are twice as wide: 1024 deep (the preset) is a "large channel"
    emu = lscem.Renderer(runtime=Runtime("FPGA Emulation"), variant="pipeline",
                         layout="linear", CHANNEL_DEPTH=256)
    ref = lscem.Renderer(variant="ndrange", layout="linear", MARCH="fixed")
    for mode in ("mip", "nearest", "alpha"):
        kw = {"nearest": {"threshold": [2200.0, 1900.0]},
              "alpha": {"tf": [tf0, tf1], "colours": [(0, 1, 0), (1, 0, 1)]}}.get(mode, {})
        got = emu.render(cv, view, mode, **kw)
        assert got.params["CHANNELS"] == 2 and got.strategy == "device-pipeline"
        want = ref.render(cv, view, mode, **kw)
        scale = 1.0 if mode == "alpha" else 4095.0
        err = float(np.max(np.abs(got.image.astype(np.float64) - want.image))) / scale
        assert err <= 1e-5, (mode, err)
        if mode == "alpha":
            assert got.image[..., 3].max() > 0.3
        else:
            assert got.image.shape == (2, SIZE[1], SIZE[0])
        print(mode, "ok", err)
""")


def test_two_channels_match_pocl(emu):
    """A 2-channel frame (CHANNELS=2, kernels/include/channels.h) through the device
    pipeline: every channel's sample in one element of the samples channel, the grey
    modes' two partial planes (with their plane stride) or alpha's merged RGBA through
    the pixels channel; the same image as PoCL's NDRange build, mip, nearest and alpha.

    In a process of its own: after this file's ~40 other designs in one process, the
    emulator left the 2-channel design's tasks unstarted (a stall with no stage
    finished; every subset of the file passed with it in-process), an emulator resource
    limit rather than the design's, which a fresh process does not meet."""
    import pathlib

    here = str(pathlib.Path(__file__).resolve().parent)
    r = subprocess.run([sys.executable, "-c", _TWO_CHANNELS, here], capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.count(" ok ") == 3, r.stdout
