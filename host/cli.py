"""The ``lscem`` command line.

::

    lscem devices
    lscem render [STACK] -o out.png --mode mip --rotate 30,20,0 --size 512x512 [--json]
    lscem acquire [...]            (see `lscem acquire --help`)
    lscem bench [--full]           (see `lscem bench --help`)
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from . import __version__
from . import params as _params

DEFAULT_OUT = Path("lscem-out")


class CliError(Exception):
    """A user error: printed as one line, exit status 2."""


def _floats(text: str, n: int, what: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(t) for t in text.replace(" ", "").split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{what} must be {n} comma-separated numbers, got {text!r}") from None
    if len(vals) != n or not all(math.isfinite(v) for v in vals):
        raise argparse.ArgumentTypeError(f"{what} must be {n} comma-separated finite numbers, got {text!r}")
    return vals


def _rotate(text):
    return _floats(text, 3, "--rotate")


def _pan(text):
    return _floats(text, 2, "--pan")


def _spacing(text):
    from .io import parse_spacing

    return parse_spacing(text)


def _size(text):
    from .io import parse_size

    return parse_size(text)


def _shape3(text: str) -> tuple[int, int, int]:
    try:
        parts = tuple(int(t) for t in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"shape must be ZxYxX, e.g. 40x1024x1024, got {text!r}") from None
    if len(parts) != 3 or min(parts) < 2:
        raise argparse.ArgumentTypeError(f"shape must be ZxYxX with each at least 2, got {text!r}")
    return parts  # type: ignore[return-value]


def add_view_args(p: argparse.ArgumentParser, *, size_default=(512, 512)) -> None:
    g = p.add_argument_group("view")
    g.add_argument("--rotate", type=_rotate, default=(0.0, 0.0, 0.0), metavar="AX,AY,AZ",
                   help="rotation in degrees about the screen's x, then y, then z axis (default 0,0,0: look down +z)")
    g.add_argument("--size", type=_size, default=size_default, metavar="WxH",
                   help="image size in pixels (default %(default)s)")
    g.add_argument("--zoom", type=float, default=1.0, help="magnification; 1 fits the x-y extent (default 1)")
    g.add_argument("--pan", type=_pan, default=(0.0, 0.0), metavar="X,Y", help="image centre shift in µm")
    g.add_argument("--step", type=float, default=1.0, help="sample step in voxels (default 1)")


def add_render_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("rendering")
    g.add_argument("--mode", choices=_params.MODES, default="mip", help="compositing mode (default mip)")
    g.add_argument("--threshold", type=float, default=None,
                   help="nearest-point threshold in data units (default: Otsu's threshold)")
    g.add_argument("--variant", choices=("ndrange", "pipeline"), default=None,
                   help="kernel variant (default ndrange, or the --binary's); the pipeline runs "
                        "with emulated channels on PoCL and as concurrent tasks with real "
                        "channels on Intel's FPGA emulator")
    g.add_argument("--layout", choices=("auto",) + _params.LAYOUTS, default=None,
                   help="volume layout (default auto: linear on CPUs, cubic-bricked elsewhere)")
    g.add_argument("--skip", action="store_true", help="empty-space skipping (same image, less work on sparse data)")
    g.add_argument("--preset", choices=sorted(_params.PRESETS), default=None,
                   help="build-parameter preset (default: pocl, or intel-fpga-emu on Intel's FPGA "
                        "emulator)")
    g.add_argument("--binary", default=None, metavar="FILE",
                   help="load a prebuilt program (.aocx, .xclbin, or one `lscem build` saved) "
                        "instead of compiling; its sidecar FILE.json fixes the build parameters")
    g.add_argument("--watchdog", type=float, default=None, metavar="S",
                   help="device pipeline (FPGA targets): seconds a frame may take before it "
                        "counts as stalled (default: 60 s plus a margin per sample)")
    g.add_argument("--device", default=None,
                   help="OpenCL device: 'P:D' indices or a name substring, e.g. 'FPGA Emulation' "
                        "(default: PYOPENCL_CTX, else PoCL CPU)")


def add_input_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("input")
    g.add_argument("--spacing", type=_spacing, default=None, metavar="Z,Y,X",
                   help="voxel size in µm (overrides the file's; needed when it has none)")
    g.add_argument("--channel", type=int, default=None, help="channel of a multi-channel file (default 0)")
    g.add_argument("--phantom-shape", type=_shape3, default=(40, 1024, 1024), metavar="ZxYxX",
                   help="shape of the built-in phantom when no STACK is given (default 40x1024x1024)")
    g.add_argument("--dtype", choices=("uint16", "uint8", "float32"), default="uint16",
                   help="dtype of the built-in phantom (default uint16, 12-bit)")


def load_input(args):
    """(Volume, description dict) from STACK or the built-in phantom."""
    from .volume import Volume

    if args.stack is None:
        from .phantom import PHANTOM_SPACING, phantom

        data = phantom(tuple(args.phantom_shape), dtype=np.dtype(args.dtype))
        sp = args.spacing or PHANTOM_SPACING
        return Volume(data, sp), {"input": "phantom", "shape": list(data.shape),
                                  "dtype": str(data.dtype), "spacing": list(sp)}
    from .io import read_stack

    st = read_stack(args.stack, channel=args.channel, spacing=args.spacing)
    if st.spacing is None:
        raise CliError(f"{args.stack}: the file records no (complete) voxel size; give "
                       f"--spacing Z,Y,X in µm (known: {st.metadata.get('partial_spacing')})")
    return Volume(st.data, st.spacing), {"input": str(args.stack), "shape": list(st.data.shape),
                                         "dtype": str(st.data.dtype), "spacing": list(st.spacing)}


def view_from_args(args):
    from .view import View

    return View(rotate=args.rotate, size=tuple(args.size), zoom=args.zoom, pan=args.pan, step=args.step)


def cmd_devices(args) -> int:
    from .runtime import list_devices, select_device

    devs = list_devices()
    default, _ = select_device(args.device) if devs else (None, None)
    if not devs:
        print("no OpenCL devices")
        return 1
    for info, _ in devs:
        mark = "*" if default is not None and info.index == default.index else " "
        print(f"{mark} {info.index}  {info.platform} [{info.platform_version}] / {info.device} "
              f"({info.compute_units} CU, {info.global_mem >> 20} MiB)")
    print("* = the device lscem uses by default (PYOPENCL_CTX or --device choose another)")
    return 0


def write_render_outputs(args, image, depth) -> tuple[Path, dict]:
    """Write the rendered PNG (``-o``, default lscem-out/render-MODE.png) and, for
    nearest-point, the depth map beside it (0 = shallowest hit, white = deepest);
    returns the image path and the extra JSON fields."""
    from .io import write_png

    out = Path(args.output) if args.output else DEFAULT_OUT / f"render-{args.mode}.png"
    write_png(out, image)
    extra = {}
    if depth is not None:
        dpath = out.with_name(out.stem + "-depth.png")
        hit = np.isfinite(depth)
        hi = float(depth[hit].max()) if hit.any() else 0.0
        write_png(dpath, np.where(hit, depth, 0.0), window=(0.0, hi if hi > 0 else 1.0))
        extra["depth_png"] = str(dpath)
    return out, extra


def renderer_from_args(args, **kw):
    """The Renderer that --device, --variant, --layout, --preset, --skip, --binary ask for."""
    from .render import Renderer

    return Renderer(args.device, variant=args.variant, layout=args.layout, preset=args.preset,
                    skip=getattr(args, "skip", False), binary=getattr(args, "binary", None),
                    watchdog_s=getattr(args, "watchdog", None), **kw)


def cmd_render(args) -> int:
    from .render import Renderer

    if args.repeat < 1:
        raise CliError("--repeat must be at least 1")
    vol, desc = load_input(args)
    view = view_from_args(args)
    r = renderer_from_args(args)
    frames = []
    t0 = time.perf_counter()
    for _ in range(args.repeat):
        frames.append(r.render(vol, view, args.mode, threshold=args.threshold))
    wall = time.perf_counter() - t0
    f = frames[-1]
    out, extra = write_render_outputs(args, f.image, f.depth)
    ms = [x.kernel_ms for x in frames]
    if args.json:
        rec = {
            "device": r.device_info.device, "platform": r.device_info.platform_version,
            "mode": args.mode, **r.describe(),
            "image": list(view.size), "samples": f.samples,
            "kernel_ms": {"median": statistics.median(ms), "min": min(ms), "max": max(ms),
                          "all": ms},
            "msamples_per_s": f.samples / (statistics.median(ms) * 1e3),
            "repeat": args.repeat, "wall_s": wall, "output": str(out), **extra, **desc,
            "view": {"rotate": list(view.rotate), "zoom": view.zoom, "pan": list(view.pan),
                     "step": view.step},
            "params": {k: v for k, v in f.params.items()},
        }
        print(json.dumps(rec))
    else:
        print(f"{desc['input']} {tuple(desc['shape'])} {desc['dtype']} -> {out} "
              f"({args.mode}, {view.size[0]}x{view.size[1]}, {r.strategy.name}/{r.layout}) on "
              f"{r.device_info.device} [{r.device_info.platform_version}]: "
              f"{statistics.median(ms):.1f} ms/frame, {f.samples / (statistics.median(ms) * 1e3):.0f} Msamples/s")
    return 0


def cmd_build(args) -> int:
    """``lscem build``: a program binary and its sidecar, or the sidecar alone."""
    from . import binary as _binary

    variant = args.variant or "pipeline"
    overrides = _param_overrides(args.param)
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
    from .render import Renderer

    r = Renderer(args.device, variant=variant, layout=args.layout, preset=args.preset, **overrides)
    values = r.params_for(args.mode, args.dtype)
    path, sp = _binary.save(r.rt, args.output, variant=variant, values=values)
    print(f"wrote {path} ({path.stat().st_size} bytes, {r.strategy.kernel_file} for "
          f"{r.rt.target or 'emulation'} on {r.device_info.device}) and {sp}")
    return 0


def _param_overrides(items) -> dict:
    """--param NAME=VALUE pairs, typed by the parameter table."""
    overrides = {}
    for item in items:
        name, eq, val = item.partition("=")
        if not eq:
            raise CliError(f"--param takes NAME=VALUE, got {item!r}")
        p = _params.PARAMS.get(name)
        if p is None:
            raise CliError(f"unknown build parameter {name!r}; known: {', '.join(_params.PARAMS)}")
        if p.choices is None:
            try:
                val = int(val)
            except ValueError:
                raise CliError(f"--param {name} takes an integer, got {val!r}") from None
        overrides[name] = val
    return overrides


def cmd_emit(args) -> int:
    """``lscem emit``: self-contained sources and build lines for a vendor compiler."""
    from .emit import EmitError, emit

    try:
        files = emit(args.target, args.output, preset=args.preset, mode=args.mode,
                     dtype=args.dtype, layout=args.layout, **_param_overrides(args.param))
    except EmitError as e:
        raise CliError(str(e)) from None
    for f in files:
        print(f)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lscem", description="Online volume rendering of confocal slice stacks (OpenCL).")
    p.add_argument("--version", action="version", version=f"lscem {__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    d = sub.add_parser("devices", help="list OpenCL platforms and devices")
    d.add_argument("--device", default=None, help="show which device this choice selects")
    d.set_defaults(func=cmd_devices)

    pp = sub.add_parser("params", help="print the kernel build parameters and presets (markdown)")
    pp.set_defaults(func=lambda args: (print(_params.parameters_doc(), end=""), 0)[1])

    r = sub.add_parser("render", help="render a stack (or the built-in phantom) to PNG")
    r.add_argument("stack", nargs="?", default=None, help="TIFF/OME-TIFF/LSM or .npy stack (default: built-in phantom)")
    r.add_argument("-o", "--output", default=None, help=f"PNG to write (default {DEFAULT_OUT}/render-MODE.png)")
    r.add_argument("--repeat", type=int, default=1, help="render N times (timings over all)")
    r.add_argument("--json", action="store_true", help="print one JSON line: device, mode, size, samples, kernel ms, Msamples/s")
    r.add_argument("--mpi", action="store_true", help="sort-last render over MPI ranks (run under mpiexec)")
    add_input_args(r)
    add_view_args(r)
    add_render_args(r)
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
                   help="volume layout (default auto: linear on CPUs, cubic elsewhere)")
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
                   help="volume layout (default cubic: one wide read per sample)")
    e.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="override one build parameter (repeatable), e.g. NUM_CU=2")
    e.add_argument("-o", "--output", required=True, metavar="DIR", help="folder to write")
    e.set_defaults(func=cmd_emit)

    _optional_commands(sub)
    return p


def _optional_commands(sub) -> None:
    """Subcommands that live in their own modules."""
    try:
        from .session_cli import add_acquire_parser
    except ImportError:
        pass
    else:
        add_acquire_parser(sub)
    try:
        from .bench_cli import add_bench_parser
    except ImportError:
        pass
    else:
        add_bench_parser(sub)


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from .binary import BinaryError
    from .io import StackError
    from .launch import PipelineStall
    from .params import ParamError
    from .render import RenderError
    from .runtime import NoDeviceError, RuntimeBroken
    from .view import ViewError
    from .volume import VolumeError

    try:
        if getattr(args, "mpi", False):
            from .cluster.cli import run_mpi

            return run_mpi(args)
        return args.func(args)
    except (CliError, StackError, VolumeError, ViewError, RenderError, NoDeviceError, MemoryError,
            BinaryError, ParamError) as e:
        print(f"lscem: error: {e}", file=sys.stderr)
        return 2
    except (PipelineStall, RuntimeBroken) as e:
        # the stalled tasks hold the device and cannot be cancelled: a normal exit would
        # wait for them forever, so leave at once
        print(f"lscem: error: {e}", file=sys.stderr, flush=True)
        sys.stdout.flush()
        os._exit(3)


if __name__ == "__main__":
    sys.exit(main())
