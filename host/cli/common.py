"""What every command shares: the error type, argument types and groups, input loading,
the renderer and view from the arguments, MPI deadlines.

The command line is a layer of its own (host/cli/): it parses, validates and calls the
library; nothing in the library imports it.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
from pathlib import Path

import numpy as np

from .. import params as _params

__all__ = ["CliError", "DEFAULT_OUT", "add_view_args", "add_render_args", "add_input_args",
           "load_input", "view_from_args", "renderer_from_args", "param_overrides",
           "output_path", "mode_options", "parse_tf", "write_render_outputs", "mpi_timeout",
           "idle_timeout", "check_channel_args", "channel_settings_from_args", "load_channels",
           "json_record",
           "CHANNELS_NOT_WIRED", "check_channels_mode"]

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


def _finite(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
    return v


def _window(text):
    lo, hi = _floats(text, 2, "--window")
    if not hi > lo:
        raise argparse.ArgumentTypeError(f"--window needs LO < HI, got {text!r}")
    return lo, hi


class _Repeatable(argparse.Action):
    """An option that may be given once per channel: ``dest`` holds the last value (what a
    one-channel command reads, as before), ``dest_all`` every value in order."""

    def __call__(self, parser, namespace, values, option_string=None):
        setattr(namespace, self.dest, values)
        every = list(getattr(namespace, self.dest + "_all", None) or [])
        every.append(values)
        setattr(namespace, self.dest + "_all", every)


def _channels(text):
    from ..channels import ChannelError, parse_channels

    try:
        return parse_channels(text)
    except ChannelError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _colours(text):
    from ..channels import ChannelError, parse_colours

    try:
        return parse_colours(text)
    except ChannelError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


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


def _fov(text):
    v = _finite(text)
    if not 0 < v < 180:
        raise argparse.ArgumentTypeError(f"must be a field of view in (0, 180) degrees, got {text!r}")
    return v


def positive(text: str) -> float:
    """argparse type: a finite number > 0."""
    try:
        v = float(text)
    except ValueError:
        v = -1.0
    if not (v > 0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"must be a number > 0, got {text!r}")
    return v


def nonneg(text: str) -> float:
    """argparse type: a finite number >= 0."""
    try:
        v = float(text)
    except ValueError:
        v = -1.0
    if not (v >= 0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"must be a number >= 0, got {text!r}")
    return v


def bits_for(data: np.ndarray) -> int:
    """Detector bit depth of integer counts: 8 for uint8, 12 for uint16 within 0..4095,
    else 16."""
    if data.dtype == np.uint8:
        return 8
    return 12 if (data.dtype == np.uint16 and (data.size == 0 or int(data.max()) <= 4095)) \
        else 16


def _phong(text):
    v = _floats(text, 4, "--phong")
    if min(v[:3]) < 0 or v[3] <= 0:
        raise argparse.ArgumentTypeError(f"--phong {text!r}: weights must be >= 0 and the "
                                         f"shininess > 0")
    return v


def shading_from_args(args):
    """The lscem.Shading of --shade, --phong and --gradient-opacity (None without --shade),
    checked against --mode."""
    shade = getattr(args, "shade", False)
    phong, gop = getattr(args, "phong", None), getattr(args, "gradient_opacity", None)
    if not shade:
        if phong is not None or gop is not None:
            raise CliError("--phong and --gradient-opacity set the shading; add --shade")
        return None
    from ..shading import SHADED_MODES, Shading

    if args.mode not in SHADED_MODES:
        raise CliError(f"--shade applies to --mode {' and '.join(SHADED_MODES)}, not {args.mode}")
    if gop is not None and args.mode != "alpha":
        raise CliError("--gradient-opacity modulates alpha's opacity; it does not apply to "
                       f"--mode {args.mode}")
    kw = dict(zip(("ambient", "diffuse", "specular", "shininess"), phong)) if phong else {}
    return Shading(**kw, gradient_opacity=gop)


def _clip_box(text):
    return _floats(text, 6, "--clip-box")


def _clip_plane(text):
    v = _floats(text, 4, "--clip-plane")
    if not any(v[:3]):
        raise argparse.ArgumentTypeError(f"--clip-plane {text!r}: the normal NX,NY,NZ is zero")
    return v


def _shape3(text: str) -> tuple[int, int, int]:
    try:
        parts = tuple(int(t) for t in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"shape must be ZxYxX, e.g. 40x1024x1024, got {text!r}") from None
    if len(parts) != 3 or parts[0] < 1 or min(parts[1:]) < 2:
        raise argparse.ArgumentTypeError(f"shape must be ZxYxX with Z at least 1 (one slice "
                                         f"renders as a thin slab, as a one-page TIFF does) and "
                                         f"Y, X at least 2, got {text!r}")
    return parts  # type: ignore[return-value]


def add_view_args(p: argparse.ArgumentParser, *, size_default=(512, 512)) -> None:
    g = p.add_argument_group("view")
    g.add_argument("--rotate", type=_rotate, default=(0.0, 0.0, 0.0), metavar="AX,AY,AZ",
                   help="rotation in degrees about the screen's x, then y, then z axis (default 0,0,0: look down +z)")
    g.add_argument("--size", type=_size, default=size_default, metavar="WxH",
                   help=f"image size in pixels (default {size_default[0]}x{size_default[1]})")
    g.add_argument("--zoom", type=float, default=1.0, help="magnification; 1 fits the x-y extent (default 1)")
    g.add_argument("--pan", type=_pan, default=(0.0, 0.0), metavar="X,Y", help="image centre shift in µm")
    g.add_argument("--step", type=float, default=1.0, help="sample step in voxels (default 1)")
    g.add_argument("--clip-box", type=_clip_box, default=None, metavar="Z0,Z1,Y0,Y1,X0,X1",
                   help="take only samples inside this box, in µm from the centre of voxel "
                        "(0,0,0) along the stack's axes")
    g.add_argument("--clip-plane", type=_clip_plane, action="append", default=[],
                   metavar="NX,NY,NZ,D",
                   help="take only samples p (µm from voxel (0,0,0), x,y,z) with n.p >= D, the "
                        "side the normal points into (repeatable, up to 6)")
    g.add_argument("--perspective", type=_fov, default=None, metavar="FOV_DEG",
                   help="perspective projection with this full field of view across the "
                        "image height (default: parallel)")
    g.add_argument("--distance", type=positive, default=None, metavar="UM",
                   help="perspective: the eye's distance from the volume centre in µm "
                        "(default: the whole volume in view)")


def add_render_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("rendering")
    g.add_argument("--mode", choices=_params.MODES, default="mip", help="compositing mode (default mip)")
    g.add_argument("--threshold", type=_finite, default=None, action=_Repeatable,
                   help="nearest-point threshold in data units (--mode nearest only; default: "
                        "Otsu's threshold); with --channels once for all channels or once per "
                        "channel, in --channels order")
    g.add_argument("--tf", default=None, metavar="LO,HI[,OPACITY]|FILE.json", action=_Repeatable,
                   help="alpha's transfer function (--mode alpha only): a ramp from LO to HI in "
                        "data units, OPACITY per smallest voxel spacing (default 0.3), or a JSON "
                        'file {"unit_um": U, "points": [[value, r, g, b, a], ...]} (default: a '
                        "ramp over the 50th..99.9th percentile); with --channels once for all "
                        "channels or once per channel, in --channels order (a ramp is then "
                        "grey, shown in the channel's colour)")
    g.add_argument("--window", type=_window, default=None, metavar="LO,HI", action=_Repeatable,
                   help="display window of the 8-bit pictures in data units (grey modes; "
                        "default: 0..full scale of the bit depth for integer data, else "
                        "0..the 99.9th percentile of the volume); with --channels once for all "
                        "channels or once per channel, in --channels order")
    g.add_argument("--variant", choices=("ndrange", "pipeline"), default=None,
                   help="kernel variant (default ndrange, or the --binary's); the pipeline runs "
                        "with emulated channels on PoCL and as concurrent tasks with real "
                        "channels on Intel's FPGA emulator")
    g.add_argument("--layout", choices=("auto",) + _params.LAYOUTS, default=None,
                   help="volume layout: linear (1x the memory, eight reads per sample), pair "
                        "(slice pairs, 2x, two reads), cubic (cubic-bricked, about 8x, one read); "
                        "default auto: linear on CPUs, cubic elsewhere")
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
    s = p.add_argument_group("shading (alpha, nearest)")
    s.add_argument("--shade", action="store_true",
                   help="gradient shading: Blinn-Phong with a head light (six more samples per "
                        "sample; online, the shaded live image lags one slice)")
    s.add_argument("--phong", type=_phong, default=None, metavar="KA,KD,KS,N",
                   help="--shade: ambient, diffuse, specular weights and shininess "
                        "(default 0.25,0.7,0.25,24)")
    s.add_argument("--gradient-opacity", type=positive, default=None, metavar="G",
                   help="--shade, alpha: full opacity at gradients of G data units per µm and "
                        "above, less in flat regions (default: off)")


def add_input_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("input")
    g.add_argument("--spacing", type=_spacing, default=None, metavar="Z,Y,X",
                   help="voxel size in µm (overrides the file's; needed when it has none)")
    g.add_argument("--channel", type=int, default=None, help="channel of a multi-channel file (default 0)")
    g.add_argument("--channels", type=_channels, default=None, metavar="C0,C1[,C2,C3]",
                   help="render up to 4 channels together, each in its colour (e.g. 0,1; "
                        "docs/channels.md)")
    g.add_argument("--colors", "--colours", dest="colors", type=_colours, default=None,
                   metavar="COLOUR,...",
                   help="--channels: one colour per channel, in order: green, magenta, cyan, "
                        "yellow, red, blue, grey/gray, white or #rrggbb (default "
                        "green,magenta,cyan,yellow)")
    g.add_argument("--phantom-shape", type=_shape3, default=(40, 1024, 1024), metavar="ZxYxX",
                   help="shape of the built-in phantom when no STACK is given (default 40x1024x1024)")
    g.add_argument("--dtype", choices=("uint16", "uint8", "float32"), default="uint16",
                   help="dtype of the built-in phantom (default uint16, 12-bit)")


#: What a command says for --channels where its multi-channel rendering is not wired in
#: (a command that reads its input with :func:`load_input`): render, view and acquire,
#: and render --mpi and acquire --mpi, take --channels in the grey modes.
CHANNELS_NOT_WIRED = ("--channels: rendering several channels together is not available in this "
                      "command yet (issue 13); render one channel with --channel N, or run "
                      "it without --mpi")


#: What --shade with several channels in alpha says.
SHADE_ONE_CHANNEL = ("--shade with --mode alpha takes one channel: {n} channels merged per "
                     "sample would need a gradient per channel, which the kernels do not "
                     "build (docs/channels.md); render without --shade, in a grey mode, or "
                     "one channel with --channel N")


def check_channels_mode(args) -> None:
    """What --channels cannot take (CliError, before any work): --shade with several
    channels in alpha (the kernels build no per-channel gradients, and alpha merges the
    channels per sample; the grey modes render shaded channels one launch each;
    docs/channels.md)."""
    chans = getattr(args, "channels", None)
    if (chans is not None and len(chans) > 1 and getattr(args, "shade", False)
            and getattr(args, "mode", None) == "alpha"):
        raise CliError("--channels " + ",".join(map(str, chans)) + ": "
                       + SHADE_ONE_CHANNEL.format(n=len(chans)))


def check_channel_args(args) -> None:
    """The channel options checked together, before any work (CliError, exit 2):
    ``--channels`` not with ``--channel``; ``--colors`` only with ``--channels`` and one
    colour per channel; ``--window``, ``--tf`` and ``--threshold`` given once, or (with
    ``--channels``) once per channel."""
    chans = getattr(args, "channels", None)
    colours = getattr(args, "colors", None)
    if chans is not None and getattr(args, "channel", None) is not None:
        raise CliError("--channel picks one channel, --channels several: give one of them")
    if colours is not None and chans is None:
        raise CliError("--colors colours the channels of --channels; add --channels")
    if chans is not None and colours is not None and len(colours) != len(chans):
        raise CliError(f"--colors gives {len(colours)} colour(s) for {len(chans)} channel(s) "
                       f"({','.join(map(str, chans))}); give one colour per channel, in "
                       "--channels order")
    for opt in ("window", "tf", "threshold"):
        given = getattr(args, opt + "_all", None) or []
        if len(given) <= 1:
            continue
        if chans is None:
            raise CliError(f"--{opt} given {len(given)} times; one --{opt} per channel needs "
                           "--channels (else give it once)")
        if len(given) != len(chans):
            raise CliError(f"--{opt} given {len(given)} times for {len(chans)} channel(s) "
                           f"({','.join(map(str, chans))}): give it once for all channels or "
                           "once per channel, in --channels order")


def channel_settings_from_args(args, *, available: int | None = None, unit: float = 1.0,
                               data=None, source: str | None = None):
    """The :class:`lscem.channels.ChannelSettings` of ``--channels``, ``--colors``, and the
    per-channel ``--window`` / ``--tf`` / ``--threshold`` (None without ``--channels``),
    checked against ``--mode`` as :func:`mode_options` checks one channel.

    ``available``: channels in the file (an index beyond is an error naming
    ``source``); ``unit``: alpha's opacity unit (the smallest voxel spacing); ``data``:
    the ``(c, z, y, x)`` channels read, for the default windows of the grey modes (each
    channel's :func:`lscem.outputs.channel_window`)."""
    from ..channels import ChannelError, ChannelSettings

    check_channel_args(args)
    chans = getattr(args, "channels", None)
    if chans is None:
        return None
    mode = args.mode
    windows = getattr(args, "window_all", None) or ([args.window] if args.window else [])
    tfs = getattr(args, "tf_all", None) or ([args.tf] if args.tf else [])
    ths = getattr(args, "threshold_all", None) or (
        [args.threshold] if args.threshold is not None else [])
    if getattr(args, "tf_from", None) is not None:
        raise CliError("--tf-from takes one channel's settings from a session report; it does "
                       "not apply to --channels")
    if ths and mode != "nearest":
        raise CliError(f"--threshold is nearest's threshold; it does not apply to --mode {mode}")
    if tfs and mode != "alpha":
        raise CliError(f"--tf is alpha's transfer function; it does not apply to --mode {mode}")
    if windows and mode == "alpha":
        raise CliError("--window sets the grey modes' display windows; alpha's picture is "
                       "its channels' colours (set them with --tf and --colors)")
    parsed_tfs = [parse_tf(t, unit, colour="grey") for t in tfs]
    if not windows and mode != "alpha" and data is not None:
        from ..outputs import channel_window, default_window

        # a blend: each channel its own range; one channel: today's full scale
        windows = [channel_window(d) if len(data) > 1 else default_window(d) for d in data]
    try:
        return ChannelSettings.build(chans, colours=getattr(args, "colors", None),
                                     windows=windows or None, tfs=parsed_tfs or None,
                                     thresholds=ths or None, available=available,
                                     source=source)
    except ChannelError as e:
        raise CliError(str(e)) from None


def load_channels(args):
    """(ChannelStack, ChannelSettings) of ``--channels`` from STACK (every check: the
    options together, the file, its channel count): what a command renders in colour.
    The built-in phantom has one channel."""
    from ..io import read_channels

    check_channel_args(args)
    check_channels_mode(args)
    if args.stack is None:
        if tuple(args.channels) != (0,):
            raise CliError(f"--channels {','.join(map(str, args.channels))}: the built-in "
                           "phantom has one channel (0); give a multi-channel STACK")
        from ..io import ChannelStack
        from ..phantom import PHANTOM_SPACING, phantom

        data = phantom(tuple(args.phantom_shape), dtype=np.dtype(args.dtype))
        cs = ChannelStack(data[None], (0,), tuple(args.spacing or PHANTOM_SPACING), "phantom",
                          {"channels": 1})
    else:
        cs = read_channels(args.stack, args.channels, spacing=args.spacing)
    if cs.spacing is None:
        raise CliError(f"{args.stack}: the file records no (complete) voxel size; give "
                       f"--spacing Z,Y,X in µm (known: {cs.metadata.get('partial_spacing')})")
    settings = channel_settings_from_args(args, available=cs.metadata.get("channels"),
                                          unit=min(cs.spacing), data=cs.data,
                                          source=str(args.stack or "phantom"))
    return cs, settings


def load_input(args):
    """(Volume, description dict) from STACK or the built-in phantom."""
    from ..volume import Volume

    check_channel_args(args)
    if getattr(args, "channels", None) is not None:
        load_channels(args)          # every check of the channels, then:
        raise CliError(CHANNELS_NOT_WIRED)   # a command that renders them does not get here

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

    return View(rotate=args.rotate, size=tuple(args.size), zoom=args.zoom, pan=args.pan, step=args.step,
                clip_box=getattr(args, "clip_box", None),
                clip_planes=tuple(getattr(args, "clip_plane", ()) or ()),
                perspective=getattr(args, "perspective", None),
                distance=getattr(args, "distance", None))


def output_path(args) -> Path | None:
    """``-o`` (default lscem-out/render-MODE.png), checked before any work: a known
    extension in a writable place; None for /dev/null.  Raises CliError."""
    from ..outputs import OutputError, check_output

    out = Path(args.output) if args.output else DEFAULT_OUT / f"render-{args.mode}.png"
    try:
        return check_output(out)
    except OutputError as e:
        raise CliError(str(e)) from None


def mode_options(args, vol, *, default_window: bool = True) -> dict:
    """The mode's options from --threshold, --tf, --tf-from and --window, checked against
    the mode: ``threshold``, ``tf`` (render keywords) and ``window`` (display)."""
    mode = args.mode
    tf_from = getattr(args, "tf_from", None)
    threshold, tf, window = args.threshold, None, args.window
    if tf_from is not None:
        if args.tf is not None or args.threshold is not None or args.window is not None:
            raise CliError("--tf-from takes the transfer function, threshold and window from a "
                           "session report; give it alone, without --tf, --threshold or --window")
        rep = load_report_options(tf_from)
        threshold = rep.get("threshold") if mode == "nearest" else None
        window = rep.get("window") if mode != "alpha" else None
        tf = rep.get("tf") if mode == "alpha" else None
        if mode == "alpha" and tf is None:
            raise CliError(f"{tf_from}: the report records no transfer function (its session "
                           f"was not in alpha mode)")
    else:
        if threshold is not None and mode != "nearest":
            raise CliError(f"--threshold is nearest's threshold; it does not apply to --mode {mode}")
        if args.tf is not None:
            if mode != "alpha":
                raise CliError(f"--tf is alpha's transfer function; it does not apply to --mode {mode}")
            tf = parse_tf(args.tf, min(vol.spacing))
        if window is not None and mode == "alpha":
            raise CliError("--window sets the grey modes' display window; alpha's picture is "
                           "its own colours (set them with --tf)")
    if mode != "alpha" and window is None and default_window:
        from ..outputs import default_window as _default

        window = _default(vol.data)
    return {"threshold": threshold, "tf": tf, "window": tuple(window) if window else None,
            "shading": shading_from_args(args)}


def parse_tf(spec: str, unit: float, *, colour: str = "hot"):
    """``--tf LO,HI[,OPACITY]`` or ``--tf FILE.json`` as a TransferFunction (a ramp's
    colours: ``hot``, or ``grey`` for a channel shown in its own colour)."""
    import json as _json

    from ..render import DEFAULT_TF_OPACITY
    from ..transfer import TransferFunction

    path = Path(spec)
    if spec.lower().endswith(".json") or path.is_file():
        try:
            obj = _json.loads(path.read_text())
        except OSError as e:
            raise CliError(f"--tf {spec}: cannot read ({e.strerror or e})") from None
        except ValueError as e:
            raise CliError(f"--tf {spec}: not JSON ({e})") from None
        try:
            return TransferFunction.from_json(obj)
        except ValueError as e:
            raise CliError(f"--tf {spec}: {e}") from None
    try:
        vals = [float(t) for t in spec.replace(" ", "").split(",")]
    except ValueError:
        vals = []
    if len(vals) not in (2, 3) or not all(math.isfinite(v) for v in vals):
        raise CliError(f"--tf takes LO,HI[,OPACITY] (data units) or a FILE.json, got {spec!r}")
    lo, hi = vals[0], vals[1]
    opacity = vals[2] if len(vals) == 3 else DEFAULT_TF_OPACITY
    if not hi > lo:
        raise CliError(f"--tf needs LO < HI, got {spec!r}")
    if not 0 < opacity <= 1:
        raise CliError(f"--tf OPACITY must be in (0, 1], got {opacity:g}")
    return TransferFunction.ramp(lo, hi, opacity=opacity, unit=unit, colour=colour)


def load_report_options(path) -> dict:
    """threshold, tf (TransferFunction) and window recorded in a session report."""
    import json as _json

    from ..transfer import TransferFunction

    try:
        rep = _json.loads(Path(path).read_text())
    except OSError as e:
        raise CliError(f"--tf-from {path}: cannot read ({e.strerror or e})") from None
    except ValueError as e:
        raise CliError(f"--tf-from {path}: not a JSON session report ({e})") from None
    if not isinstance(rep, dict) or "lscem_session" not in rep:
        raise CliError(f"--tf-from {path}: not an lscem session report (session.json)")
    kw = rep.get("mode_kw") or {}
    out = {"threshold": kw.get("threshold"), "window": (rep.get("display") or {}).get("window")}
    if isinstance(kw.get("tf"), dict):
        try:
            out["tf"] = TransferFunction.from_json(kw["tf"])
        except ValueError as e:
            raise CliError(f"--tf-from {path}: {e}") from None
    return out


def tissue_depth(frame, spacing) -> tuple[np.ndarray, tuple[float, float]]:
    """(µm below slice 0 of each pixel's sample, the volume's depth range) of a frame
    with a depth map (a Frame, or an MPIFrame on the root)."""
    geom = getattr(frame, "geometry", None) or frame.local.geometry
    dz = float(spacing[0])
    return geom.sample_z(frame.depth) * dz, (0.0, max(dz, (geom.dims[2] - 1) * dz))


def write_render_outputs(out: Path | None, mode: str, frame, window, meta: dict,
                         spacing=None) -> dict:
    """Write the render (by extension, lscem.outputs); returns the JSON fields
    ``outputs`` (every file written) and, for a PNG with a depth picture (nearest; mip
    and minip given ``spacing``), ``depth_png``."""
    from ..outputs import write_image

    if out is None:
        return {"outputs": []}
    kw = {}
    if mode in ("mip", "minip") and spacing is not None and frame.depth is not None:
        kw["z_um"], kw["z_range_um"] = tissue_depth(frame, spacing)
    try:
        files = write_image(out, mode, frame.image, frame.depth, window=window, meta=meta, **kw)
    except OSError as e:
        raise CliError(f"-o {out}: cannot write ({e.strerror or e})") from None
    extra = {"outputs": [str(f) for f in files]}
    if len(files) > 1:
        extra["depth_png"] = str(files[1])
    return extra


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


def add_attenuation_arg(p, *, group=None, offline: bool = False) -> None:
    """``--attenuation auto|off|MU`` (depth-attenuation compensation, lscem.attenuation):
    parsed to "off", "auto" or a float mu in 1/µm; anything else is a usage error."""

    def _attenuation(text: str):
        from ..attenuation import parse_mode

        try:
            return parse_mode(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"must be auto, off or MU (a finite number >= 0, in 1/µm), got {text!r}") from None

    how = ("fit over the whole stack, gains applied before rendering" if offline else
           "a causal fit of the slices so far, each slice's gain fixed as it arrives; the "
           "recording keeps the raw slices")
    (group or p).add_argument(
        "--attenuation", type=_attenuation, default="off", metavar="auto|off|MU",
        help=f"depth-attenuation compensation: gain exp(mu*z) per slice, z from the first "
             f"slice; auto: mu fitted ({how}; mu >= 0, gain <= 8); MU: a fixed mu in 1/µm; "
             f"off (default: the data as measured, comparable between runs)")


def json_record(r, args, view, samples: int, ms: list, wall: float, shown: str, extra: dict,
                desc: dict) -> dict:
    """The fields every ``lscem render --json`` record starts with (one channel or a
    blend's): device, launch, image, samples, kernel times of the repeats, output, input
    and view."""
    med = statistics.median(ms)
    return {
        "device": r.device_info.device, "platform": r.device_info.platform_version,
        "mode": args.mode, **r.describe(),
        "image": list(view.size), "samples": samples,
        "kernel_ms": {"median": med, "min": min(ms), "max": max(ms), "all": ms},
        "msamples_per_s": samples / (med * 1e3),
        "repeat": args.repeat, "wall_s": wall, "output": shown, **extra, **desc,
        "view": {"rotate": list(view.rotate), "zoom": view.zoom, "pan": list(view.pan),
                 "step": view.step},
    }
