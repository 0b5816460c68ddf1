"""``lscem devices``, ``lscem params``, ``lscem render``, ``lscem build``, ``lscem emit``.

::

    lscem devices
    lscem render [STACK] -o out.png --mode mip --rotate 30,20,0 --size 512x512 [--json]
    lscem build -o design.aocx [--mode M] [--sidecar-only]
    lscem emit --target intel|xilinx -o DIR
"""

from __future__ import annotations

import json
import statistics
import time

from .. import params as _params
from .common import (DEFAULT_OUT, CliError, json_record, add_attenuation_arg, add_input_args,
                     add_render_args, add_view_args, load_input, mode_options, output_path, param_overrides, renderer_from_args,
                     view_from_args, write_render_outputs)

__all__ = ["add_parsers", "cmd_devices", "cmd_render", "cmd_build", "cmd_emit"]


def cmd_devices(args) -> int:
    from ..runtime import NoDeviceError, _pocl_version, build_failure, list_devices, select_device

    devs = list_devices()
    if not devs:
        print("no OpenCL devices")
        return 1
    try:
        default, _ = select_device(args.device)
    except NoDeviceError as e:
        default, problem = None, str(e)
    else:
        problem = None
    for info, d in devs:
        mark = "*" if default is not None and info.index == default.index else " "
        # a PoCL whose LLVM does not know this CPU lists a device that cannot build
        why = build_failure(d) if _pocl_version(d.platform) is not None else None
        note = f"; cannot compile here: {why}" if why else ""
        print(f"{mark} {info.index}  {info.platform} [{info.platform_version}] / {info.device} "
              f"({info.compute_units} CU, {info.global_mem >> 20} MiB{note})")
    if problem:
        print(f"no default device: {problem}")
        return 1
    print("* = the device lscem uses by default (PYOPENCL_CTX or --device choose another)")
    return 0


def cmd_render(args) -> int:
    if args.repeat < 1:
        raise CliError("--repeat must be at least 1")
    out = output_path(args)                      # before any work
    if getattr(args, "channels", None) is not None:
        from .channels import render_channels_cmd

        return render_channels_cmd(args, out)
    vol, desc = load_input(args)
    attenuation = None
    if getattr(args, "attenuation", "off") != "off":
        from ..attenuation import compensate_stack
        from ..volume import Volume

        # offline: one fit over the whole stack, gains applied before rendering
        data, attenuation = compensate_stack(vol.data, float(vol.spacing[0]), args.attenuation)
        vol = Volume(data, vol.spacing)
    opts = mode_options(args, vol)
    view = view_from_args(args)
    r = renderer_from_args(args)
    frames = []
    t0 = time.perf_counter()
    for _ in range(args.repeat):
        frames.append(r.render(vol, view, args.mode, threshold=opts["threshold"], tf=opts["tf"],
                               shading=opts["shading"]))
    wall = time.perf_counter() - t0
    f = frames[-1]
    window = opts["window"]
    meta = {"input": desc["input"]}
    extra = write_render_outputs(out, args.mode, f, window, meta, spacing=vol.spacing)
    ms = [x.kernel_ms for x in frames]
    shown = str(out) if out is not None else "/dev/null"
    if args.json:
        rec = {
            **json_record(r, args, view, f.samples, ms, wall, shown, extra, desc),
            "window": list(window) if window else None,
            "params": {k: v for k, v in f.params.items()},
        }
        if f.threshold is not None:
            rec["threshold"] = f.threshold
        if f.tf is not None:
            rec["tf"] = f.tf.to_json()
        rec["attenuation"] = attenuation if attenuation is not None else {"mode": "off"}
        print(json.dumps(rec))
    else:
        win = f", window {window[0]:g}..{window[1]:g}" if window else ""
        print(f"{desc['input']} {tuple(desc['shape'])} {desc['dtype']} -> {shown} "
              f"({args.mode}{win}, {view.size[0]}x{view.size[1]}, {r.strategy.name}/{r.layout}) on "
              f"{r.device_info.device} [{r.device_info.platform_version}]: "
              f"{statistics.median(ms):.1f} ms/frame, {f.samples / (statistics.median(ms) * 1e3):.0f} Msamples/s")
        if attenuation is not None:
            mu = attenuation["mu_per_um"]
            print(f"attenuation {attenuation['mode']}: mu {'-' if mu is None else f'{mu:.4g}'} "
                  f"/µm, gains {min(attenuation['gains']):.3g}..{max(attenuation['gains']):.3g}")
    return 0


def cmd_build(args) -> int:
    """``lscem build``: a program binary and its sidecar, or the sidecar alone."""
    from .. import binary as _binary

    variant = args.variant or "pipeline"
    overrides = param_overrides(args.param)
    if args.sidecar_only:
        target = {"intel": "INTEL_FPGA", "xilinx": "XILINX_FPGA", "none": None}[args.target]
        preset = args.preset or {"INTEL_FPGA": "stratix10", "XILINX_FPGA": "alveo-u280"}.get(
            target, "pocl")
        try:
            values = _params.resolve(preset, MODE=args.mode, VOXEL_TYPE=args.dtype,
                                     LAYOUT=args.layout or "cubic", **overrides)
        except _params.ParamError as e:
            raise CliError(str(e)) from None
        sp = _binary.write_sidecar(args.output, variant=variant, values=values, target=target)
        opts = " ".join(_params.build_options(values) + ([f"-D{target}"] if target else []))
        tool = {"INTEL_FPGA": f"aoc {opts} -I <lscem kernels>/include "
                              f"<lscem kernels>/{_binary.KERNEL_FILES[variant]} -o {args.output}",
                "XILINX_FPGA": f"v++ -c {opts} -I <lscem kernels>/include "
                               f"<lscem kernels>/{_binary.KERNEL_FILES[variant]} (then v++ -l "
                               f"... -o {args.output})"}.get(target, opts)
        print(f"wrote {sp}; build the binary with:\n  {tool}")
        return 0
    from ..render import Renderer

    r = Renderer(args.device, variant=variant, layout=args.layout, preset=args.preset, **overrides)
    values = r.params_for(args.mode, args.dtype)
    path, sp = _binary.save(r.rt, args.output, variant=variant, values=values)
    print(f"wrote {path} ({path.stat().st_size} bytes, {r.strategy.kernel_file} for "
          f"{r.rt.target or 'emulation'} on {r.device_info.device}) and {sp}")
    return 0


def cmd_emit(args) -> int:
    """``lscem emit``: self-contained sources and build lines for a vendor compiler."""
    from ..emit import EmitError, emit

    try:
        files = emit(args.target, args.output, preset=args.preset, mode=args.mode,
                     dtype=args.dtype, layout=args.layout, **param_overrides(args.param))
    except EmitError as e:
        raise CliError(str(e)) from None
    for f in files:
        print(f)
    return 0


def add_parsers(sub) -> None:
    """Register devices, params, render, build, emit."""
    d = sub.add_parser("devices", help="list OpenCL platforms and devices")
    d.add_argument("--device", default=None, help="show which device this choice selects")
    d.set_defaults(func=cmd_devices)

    pp = sub.add_parser("params", help="print the kernel build parameters and presets (markdown)")
    pp.set_defaults(func=lambda args: (print(_params.parameters_doc(), end=""), 0)[1])

    r = sub.add_parser("render", help="render a stack (or the built-in phantom) to PNG")
    r.add_argument("stack", nargs="?", default=None, help="TIFF/OME-TIFF/LSM or .npy stack (default: built-in phantom)")
    r.add_argument("-o", "--output", default=None,
                   help=f"file to write, by extension: .png (8-bit picture), .tif/.tiff (float32, "
                        f"ImageJ), .npy (float32); /dev/null: none (default {DEFAULT_OUT}/render-MODE.png)")
    r.add_argument("--tf-from", default=None, metavar="SESSION.json",
                   help="the transfer function, threshold and display window a session report "
                        "recorded (to compare a full render with the last live image)")
    r.add_argument("--repeat", type=int, default=1, help="render N times (timings over all)")
    r.add_argument("--json", action="store_true", help="print one JSON line: device, mode, size, samples, kernel ms, Msamples/s")
    r.add_argument("--mpi", action="store_true", help="sort-last render over MPI ranks (run under mpiexec)")
    add_input_args(r)
    add_view_args(r)
    add_render_args(r)
    add_attenuation_arg(r, offline=True)
    r.set_defaults(func=cmd_render)

    b = sub.add_parser("build", help="build a kernel program and save its binary with a sidecar "
                                     "(or write the sidecar for an offline aoc/v++ build)")
    b.add_argument("-o", "--output", required=True, metavar="FILE",
                   help="binary to write (FILE.json: its sidecar)")
    b.add_argument("--mode", choices=_params.MODES, default="mip", help="compositing mode (default mip)")
    b.add_argument("--dtype", choices=tuple(_params.VOXEL_TYPES), default="uint16",
                   help="voxel type (default uint16)")
    b.add_argument("--variant", choices=("ndrange", "pipeline"), default=None,
                   help="kernel variant (default pipeline)")
    b.add_argument("--layout", choices=("auto",) + _params.LAYOUTS, default=None,
                   help="volume layout: linear, pair or cubic (default auto: linear on CPUs, "
                        "cubic elsewhere)")
    b.add_argument("--preset", choices=sorted(_params.PRESETS), default=None,
                   help="build-parameter preset (default: the device's)")
    b.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="override one build parameter (repeatable), e.g. NUM_CU=4")
    b.add_argument("--device", default=None, help="OpenCL device to build on (as for render)")
    b.add_argument("--sidecar-only", action="store_true",
                   help="write only FILE.json and print the vendor compiler command that makes FILE")
    b.add_argument("--target", choices=("intel", "xilinx", "none"), default="intel",
                   help="with --sidecar-only: the vendor the binary is for (default intel)")
    b.set_defaults(func=cmd_build)

    e = sub.add_parser("emit", help="write self-contained kernel sources, the build script and "
                                    "the sidecar for Intel's aoc or Vitis v++")
    e.add_argument("--target", choices=("intel", "xilinx"), required=True,
                   help="vendor flow: intel (aoc) or xilinx (v++)")
    e.add_argument("--preset", choices=sorted(_params.PRESETS), default=None,
                   help="build-parameter preset (default: stratix10 for intel, alveo-u280 for xilinx)")
    e.add_argument("--mode", choices=_params.MODES, default="mip", help="compositing mode (default mip)")
    e.add_argument("--dtype", choices=tuple(_params.VOXEL_TYPES), default="uint16",
                   help="voxel type (default uint16)")
    e.add_argument("--layout", choices=_params.LAYOUTS, default="cubic",
                   help="volume layout (default cubic: one wide read per sample; pair: two "
                        "reads of two entries at 2x the memory; linear: eight reads)")
    e.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="override one build parameter (repeatable), e.g. NUM_CU=2")
    e.add_argument("-o", "--output", required=True, metavar="DIR", help="folder to write")
    e.set_defaults(func=cmd_emit)
