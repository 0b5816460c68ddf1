"""What every command shares: the error type, argument types and groups, input loading,
the renderer and view from the arguments, MPI deadlines.

The command line is a layer of its own (host/cli/): it parses, validates and calls the
library; nothing in the library imports it.
"""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path

import numpy as np

from .. import params as _params

__all__ = ["CliError", "DEFAULT_OUT", "add_view_args", "add_render_args", "add_input_args",
           "load_input", "view_from_args", "renderer_from_args", "param_overrides",
           "write_render_outputs", "mpi_timeout", "idle_timeout"]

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
    from ..io import parse_spacing

    return parse_spacing(text)


def _size(text):
    from ..io import parse_size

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
    from ..volume import Volume

    if args.stack is None:
        from ..phantom import PHANTOM_SPACING, phantom

        data = phantom(tuple(args.phantom_shape), dtype=np.dtype(args.dtype))
        sp = args.spacing or PHANTOM_SPACING
        return Volume(data, sp), {"input": "phantom", "shape": list(data.shape),
                                  "dtype": str(data.dtype), "spacing": list(sp)}
    from ..io import read_stack

    st = read_stack(args.stack, channel=args.channel, spacing=args.spacing)
    if st.spacing is None:
        raise CliError(f"{args.stack}: the file records no (complete) voxel size; give "
                       f"--spacing Z,Y,X in µm (known: {st.metadata.get('partial_spacing')})")
    return Volume(st.data, st.spacing), {"input": str(args.stack), "shape": list(st.data.shape),
                                         "dtype": str(st.data.dtype), "spacing": list(st.spacing)}


def view_from_args(args):
    from ..view import View

    return View(rotate=args.rotate, size=tuple(args.size), zoom=args.zoom, pan=args.pan, step=args.step)


def write_render_outputs(args, image, depth) -> tuple[Path, dict]:
    """Write the rendered PNG (``-o``, default lscem-out/render-MODE.png) and, for
    nearest-point, the depth map beside it (0 = shallowest hit, white = deepest);
    returns the image path and the extra JSON fields."""
    from ..io import write_png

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
    from ..render import Renderer

    return Renderer(args.device, variant=args.variant, layout=args.layout, preset=args.preset,
                    skip=getattr(args, "skip", False), binary=getattr(args, "binary", None),
                    watchdog_s=getattr(args, "watchdog", None), **kw)


def param_overrides(items) -> dict:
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


def mpi_timeout(args=None) -> float | None:
    """The deadline per exchange in seconds (None: wait forever, from a value <= 0)."""
    val = getattr(args, "mpi_timeout", None)
    if val is None:
        val = os.environ.get("LSCEM_MPI_TIMEOUT")
    if val is None or val == "":
        return 60.0
    try:
        t = float(val)
    except ValueError:
        raise CliError(f"LSCEM_MPI_TIMEOUT must be a number of seconds, got {val!r}") from None
    return t if t > 0 else None


def idle_timeout(timeout) -> float | None:
    val = os.environ.get("LSCEM_MPI_IDLE_TIMEOUT")
    if val:
        try:
            t = float(val)
        except ValueError:
            raise CliError(f"LSCEM_MPI_IDLE_TIMEOUT must be a number of seconds, got {val!r}") from None
        return t if t > 0 else None
    if timeout is None:
        return None
    from ..cluster.online import DEFAULT_IDLE_TIMEOUT

    return max(DEFAULT_IDLE_TIMEOUT, 10.0 * timeout)
