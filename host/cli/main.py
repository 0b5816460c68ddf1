"""``lscem``: the command line's entry point.

::

    lscem devices
    lscem render [STACK] -o out.png --mode mip --rotate 30,20,0 --size 512x512 [--json]
    lscem acquire [...]            (see `lscem acquire --help`)
    lscem bench [--full]           (see `lscem bench --help`)
    lscem build / lscem emit       (prebuilt binaries, vendor sources)
    mpiexec -n 4 lscem render --mpi ... / mpiexec -n 4 lscem acquire --mpi ...
"""

from __future__ import annotations

import argparse
import os
import sys

from .._version import __version__
from . import acquire, bench, render
from .common import CliError

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lscem", description="Online volume rendering of confocal slice stacks (OpenCL).")
    p.add_argument("--version", action="version", version=f"lscem {__version__}")
    sub = p.add_subparsers(dest="command", required=True)
    render.add_parsers(sub)
    acquire.add_acquire_parser(sub)
    bench.add_bench_parser(sub)
    return p


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from ..binary import BinaryError
    from ..io import StackError
    from ..launch import PipelineStall
    from ..params import ParamError
    from ..render import RenderError
    from ..runtime import NoDeviceError, RuntimeBroken
    from ..view import ViewError
    from ..volume import VolumeError

    try:
        if getattr(args, "mpi", False):
            from . import mpi

            return mpi.acquire_mpi(args) if args.command == "acquire" else mpi.render_mpi(args)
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
