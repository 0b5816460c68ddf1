"""Launch strategies, the frame_t argument struct, prebuilt binaries, ICD registration and
the build-log filter, on PoCL (no FPGA emulator needed; tests/test_fpga_emulator.py runs
the device pipeline).

References: the NDRange kernel's image (variants must be bit-identical: they share one
march), layouts computed independently from the OpenCL C alignment rules, and the
device's own report of the header's offsets."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pyopencl as cl
import pytest

import lscem
from lscem import binary, frame, icd, launch, params
from lscem.binary import BinaryError
from lscem.runtime import _meaningful_log, kernel_dir

from conftest import smooth_volume

MODES = list(lscem.MODES)


def _kw(mode):
    if mode == "alpha":
        return {"tf": lscem.TransferFunction.ramp(900, 3600, opacity=0.3)}
    if mode == "nearest":
        return {"threshold": 2300.0}
    return {}


# --------------------------------------------------------------------- strategies
def test_strategies_on_pocl(runtime):
    nd = lscem.Renderer(runtime=runtime)
    pl = lscem.Renderer(runtime=runtime, variant="pipeline")
    assert isinstance(nd.strategy, launch.NDRange) and nd.describe()["strategy"] == "ndrange"
    assert isinstance(pl.strategy, launch.EmulatedPipeline)
    d = pl.describe()
    assert d["strategy"] == "emulated-pipeline" and d["target"] is None and d["preset"] == "pocl"
    assert runtime.target is None and runtime.options(params.resolve()) == params.build_options(
        params.resolve())


@pytest.mark.parametrize("skip", [False, True])
@pytest.mark.parametrize("mode", MODES)
def test_pipeline_and_ndrange_are_bit_identical(runtime, mode, skip):
    """One march (kernels/include/march.h): the variants differ only in schedule."""
    stack = smooth_volume((11, 29, 35), np.uint16, seed=4)
    if skip:
        stack[:, :, :12] = 0
    vol = lscem.Volume(stack, (1.7, 0.6, 0.5))
    view = lscem.View(rotate=(25, -30, 15), size=(37, 27))
    for layout in params.LAYOUTS:
        a = lscem.Renderer(runtime=runtime, layout=layout, skip=skip).render(vol, view, mode, **_kw(mode))
        b = lscem.Renderer(runtime=runtime, layout=layout, skip=skip, variant="pipeline").render(
            vol, view, mode, **_kw(mode))
        np.testing.assert_array_equal(a.partial, b.partial)


def test_emulated_channels_follow_the_element_size(runtime):
    """A shaded frame's samples (value, N.L, |g|) are three times as wide as an unshaded
    one's: a renderer that draws both at the same view and tile must not reuse the
    narrower channel buffers (it did: the kernel then wrote past them, corrupting the
    host heap)."""
    vol = lscem.Volume(smooth_volume((16, 24, 32), np.uint16), (1.0, 1.0, 1.0))
    view = lscem.View(size=(32, 24), rotate=(20, 10, 0))
    kw = {"tf": lscem.TransferFunction.ramp(800, 3500, opacity=0.2), "ert": 2.0}
    r = lscem.Renderer(runtime=runtime, variant="pipeline", LANES=1)
    r.render(vol, view, "alpha", **kw)
    got = r.render(vol, view, "alpha", shading=lscem.Shading(), **kw)
    sizes = r.strategy._channel_sizes(got.params)
    # the one set of channels the strategy keeps is the one the shaded frame ran on
    (used,) = [ch for k, ch in r.strategy._channels.items() if k[0] != "sizes"]
    for ch in used.values():
        assert ch.data.size >= sizes[ch.name] * ch.capacity * ch.num_cu, ch.name
    fresh = lscem.Renderer(runtime=runtime, variant="pipeline", LANES=1)
    np.testing.assert_array_equal(got.partial,
                                  fresh.render(vol, view, "alpha", shading=lscem.Shading(), **kw).partial)


def test_host_and_kernel_argument_lists_must_agree(runtime, monkeypatch):
    monkeypatch.setitem(launch.KERNEL_ARGS, "composite",
                        launch.KERNEL_ARGS["composite"][:-1])   # drop `counts`
    vol = lscem.Volume(smooth_volume((4, 8, 8), np.uint16), (1, 1, 1))
    with pytest.raises(TypeError, match="kernel composite takes 15 arguments.*has 14"):
        lscem.Renderer(runtime=runtime, variant="pipeline").render(vol, lscem.View(size=(8, 8)))


def test_vitis_device_pipeline_is_refused_clearly(runtime, monkeypatch):
    monkeypatch.setattr(runtime, "target", "XILINX_FPGA")
    with pytest.raises(lscem.RenderError, match="Vitis device pipeline .* not implemented"):
        lscem.Renderer(runtime=runtime, variant="pipeline")


def test_watchdog_must_be_positive(runtime):
    with pytest.raises(lscem.RenderError, match="watchdog_s must be a positive"):
        lscem.Renderer(runtime=runtime, watchdog_s=0)


# --------------------------------------------------------------------- frame_t
def test_frame_layout_from_the_header():
    fields = frame.frame_fields()
    names = [n for _, n in fields]
    assert names[:5] == ["p00", "du", "dv", "dstep", "cp"] and len(names) == len(set(names))
    dt = frame.frame_dtype()
    # OpenCL C rules by hand: five float4 (80 bytes), 4-byte scalars in groups of four
    # (so no padding), then the clip box and planes, the voxel spacing and the shading
    # parameters, float4 each
    assert dt.fields["cp"][1] == 64 and dt.fields["nx"][1] == 80
    vec = [n for c, n in fields if c == "float4"]
    assert vec[5:] == (["clip_lo", "clip_hi"] + [f"plane{i}" for i in range(6)]
                       + ["spacing", "light", "phong"])
    nscalar = len(names) - len(vec)
    assert nscalar % 4 == 0 and dt.fields["clip_lo"][1] == 80 + 4 * nscalar
    assert dt.itemsize == 16 * len(vec) + 4 * nscalar
    assert frame.clip_planes_max() == 6


def test_clip_plane_count_is_declared_once():
    text = (frame.frame_fields.__globals__["_header_text"])()
    assert frame.clip_planes_max(text) == 6
    with pytest.raises(frame.FrameLayoutError, match="CLIP_PLANES"):
        frame.clip_planes_max(text.replace("#define CLIP_PLANES 6", "#define CLIP_PLANES 5"))


def test_frame_layout_checked_on_the_device(runtime):
    assert frame.device_dtype(runtime) == frame.frame_dtype()
    src = frame.probe_source()
    assert all(f"__builtin_offsetof(frame_t, {n})" in src for _, n in frame.frame_fields())


def test_unreadable_header_is_named():
    with pytest.raises(frame.FrameLayoutError, match="cannot read field declaration 'double z'"):
        frame.frame_fields("/* FRAME_FIELDS_BEGIN */ typedef struct { float4 a; double z; } "
                           "frame_t; /* FRAME_FIELDS_END */")
    with pytest.raises(frame.FrameLayoutError, match="no `typedef struct"):
        frame.frame_fields("nothing here")


def test_pack_names_missing_fields():
    with pytest.raises(TypeError, match="missing fields.*'cp'"):
        frame.pack(p00=(0, 0, 0))


# --------------------------------------------------------------------- binaries
@pytest.fixture()
def saved(runtime, tmp_path):
    r = lscem.Renderer(runtime=runtime, variant="pipeline", layout="cubic")
    values = r.params_for("mip", np.uint16)
    path, side = binary.save(runtime, tmp_path / "design.bin", variant="pipeline", values=values)
    return path, side


def test_binary_round_trip_on_pocl(runtime, saved):
    path, side = saved
    meta = json.loads(side.read_text())
    assert meta["format"] == "lscem-binary/1" and meta["target"] is None
    assert meta["frame_t"] == frame.layout_record()
    vol = lscem.Volume(smooth_volume((7, 21, 19), np.uint16, seed=2), (2, 1, 1))
    view = lscem.View(rotate=(30, 20, 0), size=(19, 21))
    rt2 = lscem.runtime.Runtime(runtime.info.index)
    rb = lscem.Renderer(runtime=rt2, binary=path)
    assert (rb.variant, rb.layout) == ("pipeline", "cubic")
    ref = lscem.Renderer(runtime=runtime, variant="pipeline", layout="cubic").render(vol, view)
    np.testing.assert_array_equal(rb.render(vol, view).partial, ref.partial)
    with pytest.raises(lscem.RenderError, match="MODE: binary 'mip', requested 'average'"):
        rb.render(vol, view, "average")


def test_binary_refuses_what_it_cannot_serve(runtime, saved):
    path, _ = saved
    with pytest.raises(BinaryError, match="layout='linear'"):
        lscem.Renderer(runtime=runtime, binary=path, layout="linear")
    with pytest.raises(BinaryError, match="BRICK=16"):
        lscem.Renderer(runtime=runtime, binary=path, BRICK=16)
    with pytest.raises(BinaryError, match="preset="):
        lscem.Renderer(runtime=runtime, binary=path, preset="pocl")


def test_bad_binaries_and_sidecars_are_named(runtime, saved, tmp_path):
    path, side = saved
    with pytest.raises(BinaryError, match="no such binary"):
        binary.load(tmp_path / "nope.aocx")
    lone = tmp_path / "lone.aocx"
    lone.write_bytes(b"x")
    with pytest.raises(BinaryError, match="no sidecar"):
        binary.load(lone)
    meta = json.loads(side.read_text())
    side.write_text("{not json")
    with pytest.raises(BinaryError, match="not a readable JSON sidecar"):
        binary.load(path)
    side.write_text(json.dumps({**meta, "params": {**meta["params"], "BRICK": 3}}))
    with pytest.raises(BinaryError, match="invalid build parameters.*BRICK"):
        binary.load(path)
    side.write_text(json.dumps({**meta, "frame_t": {"size": 1, "offsets": {}}}))
    with pytest.raises(BinaryError, match="another frame_t layout"):
        lscem.Renderer(runtime=lscem.runtime.Runtime(runtime.info.index), binary=path)
    side.write_text(json.dumps({**meta, "target": "INTEL_FPGA"}))
    with pytest.raises(BinaryError, match="built for INTEL_FPGA"):
        lscem.Renderer(runtime=runtime, binary=path)


def _cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "lscem.cli", *args], capture_output=True,
                          text=True, timeout=300, cwd=cwd)


def test_cli_build_and_render_binary(tmp_path):
    b = tmp_path / "alpha.bin"
    r = _cli("build", "-o", str(b), "--mode", "alpha", "--variant", "ndrange", "--param", "LANES=4")
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "alpha.bin.json").read_text())["params"]["LANES"] == 4
    out = tmp_path / "a.png"
    r = _cli("render", "--phantom-shape", "8x40x40", "--size", "40x40", "--mode", "alpha",
             "--binary", str(b), "--json", "-o", str(out))
    assert r.returncode == 0, r.stderr
    rec = json.loads(r.stdout.strip().splitlines()[-1])
    assert rec["binary"] == str(b) and rec["variant"] == "ndrange" and rec["params"]["LANES"] == 4
    assert out.is_file()
    r = _cli("render", "--phantom-shape", "8x40x40", "--mode", "mip", "--binary", str(b),
             "-o", str(tmp_path / "m.png"))
    assert r.returncode == 2 and "MODE: binary 'alpha', requested 'mip'" in r.stderr
    assert "Traceback" not in r.stderr


def test_cli_sidecar_only_prints_the_vendor_command(tmp_path):
    r = _cli("build", "-o", str(tmp_path / "d.aocx"), "--sidecar-only", "--target", "intel")
    assert r.returncode == 0, r.stderr
    side = json.loads((tmp_path / "d.aocx.json").read_text())
    assert side["target"] == "INTEL_FPGA" and side["params"]["NUM_CU"] == 4    # stratix10
    assert "aoc " in r.stdout and "-DINTEL_FPGA" in r.stdout and "-DPAIR_READS=0" in r.stdout
    assert binary.load  # the sidecar validates once a binary exists beside it
    (tmp_path / "d.aocx").write_bytes(b"\0aocx")
    assert binary.load(tmp_path / "d.aocx").target == "INTEL_FPGA"
    r = _cli("build", "-o", str(tmp_path / "e"), "--sidecar-only", "--param", "BRICK=3")
    assert r.returncode == 2 and "BRICK=3" in r.stderr


# --------------------------------------------------------------------- ICDs
def test_register_appends_and_keeps_what_the_user_set(monkeypatch):
    monkeypatch.setattr(icd, "intel_libraries", lambda: [Path("/opt/x/libintelocl_emu.so")])
    env = {"OCL_ICD_FILENAMES": "/board/libaltera.so", "OCL_ICD_VENDORS": "/my/vendors"}
    assert icd.register(env) == ["/opt/x/libintelocl_emu.so"]
    assert env["OCL_ICD_FILENAMES"] == "/board/libaltera.so:/opt/x/libintelocl_emu.so"
    assert env["OCL_ICD_VENDORS"] == "/my/vendors"
    assert icd.register(env) == []                                  # once
    off = {"LSCEM_NO_INTEL_ICD": "1"}
    assert icd.register(off) == [] and "OCL_ICD_FILENAMES" not in off


_AMD_ZEN5 = ("processor\t: 0\nvendor_id\t: AuthenticAMD\ncpu family\t: 26\n"
             "flags\t\t: fpu sse2 avx avx2 fma avx512f avx512dq avx512cd avx512bw avx512vl "
             "avx512_bf16 avx512_vp2intersect\n\nprocessor\t: 1\nvendor_id\t: AuthenticAMD\n")


@pytest.mark.parametrize("cpuinfo,arch", [
    (_AMD_ZEN5, "skx"),
    (_AMD_ZEN5.replace("avx512bw ", ""), "core-avx2"),     # AVX-512 without BW: not skx
    ("vendor_id\t: AuthenticAMD\nflags\t\t: sse2 avx\n", None),
    ("vendor_id\t: GenuineIntel\nflags\t\t: avx2 avx512f avx512dq avx512cd avx512bw avx512vl\n",
     None),                                                 # Intel's runtimes know it
    ("", None),
])
def test_intel_runtime_target_on_cpus_it_does_not_know(cpuinfo, arch):
    assert icd.cpu_target_arch(cpuinfo) == arch


def test_register_names_the_target_unless_the_user_did(monkeypatch):
    monkeypatch.setattr(icd, "intel_libraries", lambda: [Path("/opt/x/libintelocl_emu.so")])
    monkeypatch.setattr(icd, "cpu_target_arch", lambda: "skx")
    env = {}
    icd.register(env)
    assert env["CL_CONFIG_CPU_TARGET_ARCH"] == "skx"
    mine = {"CL_CONFIG_CPU_TARGET_ARCH": "core-avx2"}
    icd.register(mine)
    assert mine["CL_CONFIG_CPU_TARGET_ARCH"] == "core-avx2"
    monkeypatch.setattr(icd, "intel_libraries", lambda: [])
    none = {}
    icd.register(none)                     # no Intel runtime: the environment is left alone
    assert "CL_CONFIG_CPU_TARGET_ARCH" not in none


def test_vendors_folder_entries_stay_listed(tmp_path):
    """An ICD in OCL_ICD_VENDORS (here: a second registration of pyopencl's PoCL, as
    Debian's pocl-opencl-icd would be in /etc/OpenCL/vendors) is still listed after
    `import lscem` adds Intel's runtimes."""
    libs = Path(cl.__file__).parent / ".libs"
    pocl = next(libs.glob("libpocl*.so*"), None)
    if pocl is None:
        pytest.skip("pyopencl's wheel bundles no PoCL here")
    (tmp_path / "extra-pocl.icd").write_text(str(pocl) + "\n")
    # the folder replaces the system's: what that lists (Debian's PoCL, say) stays listed
    system = Path(os.environ.get("OCL_ICD_VENDORS", "/etc/OpenCL/vendors"))
    for icd_file in (system.glob("*.icd") if system.is_dir() else ()):
        (tmp_path / icd_file.name).write_text(icd_file.read_text())
    code = ("import lscem, pyopencl as cl; "
            "print(sum('Portable' in p.name for p in cl.get_platforms()))")
    env = dict(os.environ, OCL_ICD_VENDORS=str(tmp_path))
    with_vendor = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                                 text=True, timeout=120)
    plain = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                           timeout=120)
    assert with_vendor.returncode == 0, with_vendor.stderr
    assert int(with_vendor.stdout) == int(plain.stdout) + 1


# --------------------------------------------------------------------- build logs
def test_benign_intel_log_lines_are_dropped_and_the_rest_kept():
    log = ("Build on <pyopencl.Device 'Intel(R) FPGA Emulation Device' on 'x'> succeeded, but said:\n\n"
           "Compilation started\nCompilation done\nLinking started\nLinking done\n"
           "Device build started\nOptions used by backend compiler: -DX=1\nDevice build done\n"
           'Kernel "ray_setup_0" was not vectorized\n'
           "remark: <unknown>:0:0: 615 instructions in function\n"
           "remark: <unknown>:0:0: loop not vectorized: call instruction cannot be vectorized\n"
           "Reload Program Binary Object.\n")
    plat = "Intel(R) FPGA Emulation Platform for OpenCL(TM)"
    assert _meaningful_log(log, plat) == ""
    assert _meaningful_log(log + "warning: Large channel may lead to memory allocation failure",
                           plat) == "warning: Large channel may lead to memory allocation failure"
    # on PoCL nothing is benign
    assert "Compilation started" in _meaningful_log(log, "Portable Computing Language")


def test_a_vendor_attribute_leaking_into_the_pocl_build_still_warns(runtime):
    src = "__attribute__((max_global_work_dim(0))) __kernel void k(__global int* o) { o[0] = 1; }"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with runtime.build_log_filter():
            cl.Program(runtime.context, src).build()
    msgs = [str(w.message) for w in caught if issubclass(w.category, cl.CompilerWarning)]
    assert msgs and "max_global_work_dim" in msgs[0]


def test_kernel_files_and_headers_ship(runtime):
    inc = kernel_dir() / "include"
    for h in ("frame.h", "march.h", "target.h"):
        assert (inc / h).is_file()


def test_a_missing_intel_device_says_why(monkeypatch):
    from lscem import runtime as rtm

    pocl_only = [(i, d) for i, d in rtm.list_devices() if "Portable" in i.platform]
    monkeypatch.setattr(rtm, "list_devices", lambda: pocl_only)
    monkeypatch.setattr(icd, "intel_libraries", lambda: [])
    with pytest.raises(rtm.NoDeviceError, match=r"pip install 'lscem\[intel\]'"):
        rtm.select_device("FPGA Emulation")
    monkeypatch.setattr(icd, "intel_libraries", lambda: [Path("/x/libintelocl_emu.so")])
    monkeypatch.delenv("LSCEM_NO_INTEL_ICD", raising=False)
    with pytest.raises(rtm.NoDeviceError, match="import lscem before the first OpenCL call"):
        rtm.select_device("FPGA Emulation")
    with pytest.raises(rtm.NoDeviceError) as e:
        rtm.select_device("no such board")
    assert "lscem[intel]" not in str(e.value)
