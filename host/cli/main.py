"""``lscem``: the command line's entry point.

::

    lscem devices
    lscem render [STACK] -o out.png --mode mip --rotate 30,20,0 --size 512x512 [--json]
    lscem acquire [...]            (see `lscem acquire --help`; --serve PORT: the live page)
    lscem view STACK --serve PORT  (the live page of a finished stack; --json: its quality)
    lscem bench [--full]           (see `lscem bench --help`)
    lscem build / lscem emit       (prebuilt binaries, vendor sources)
    mpiexec -n 4 lscem render --mpi ... / mpiexec -n 4 lscem acquire --mpi ...
"""

from __future__ import annotations

import argparse
import os
import sys

from .._version import __version__
from . import acquire, bench, render, serve
from .common import CliError

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lscem", description="Online volume rendering of confocal slice stacks (OpenCL).")
    p.add_argument("--version", action="version", version=f"lscem {__version__}")
    sub = p.add_subparsers(dest="command", required=True)
    render.add_parsers(sub)
    acquire.add_acquire_parser(sub)
    serve.add_view_parser(sub)
    bench.add_bench_parser(sub)
    return p


def _value_options(parser: argparse.ArgumentParser) -> tuple[set, set]:
    """(options that take one value, every option string) of a parser and its commands."""
    takes, every = set(), set()
    stack = [parser]
    while stack:
        p = stack.pop()
        for act in p._actions:
            if isinstance(act, argparse._SubParsersAction):
                stack.extend(act.choices.values())
                continue
            every.update(act.option_strings)
            if act.option_strings and act.nargs is None and isinstance(
                    act, (argparse._StoreAction, argparse._AppendAction)):
                takes.update(act.option_strings)
    return takes, every


def join_negative_values(parser: argparse.ArgumentParser, argv: list[str]) -> list[str]:
    """``--size -5x5`` as ``--size=-5x5``: argparse takes a value that starts with '-' for
    an option and says "expected one argument"; joined, the option's own check names
    what is wrong with the value."""
    takes, every = _value_options(parser)
    out, i = [], 0
    while i < len(argv):
        tok = argv[i]
        if tok in takes and i + 1 < len(argv) and argv[i + 1].startswith("-") \
                and argv[i + 1] not in every and argv[i + 1] != "--":
            out.append(f"{tok}={argv[i + 1]}")
            i += 2
            continue
        out.append(tok)
        i += 1
    return out


def main(argv=None) -> int:
    parser = build_parser()
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parser.parse_args(join_negative_values(parser, argv))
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
    except KeyboardInterrupt:
        # a kernel may still be running, and a normal exit would wait for it
        print("lscem: interrupted", file=sys.stderr, flush=True)
        sys.stdout.flush()
        os._exit(130)
    except (PipelineStall, RuntimeBroken) as e:
        # the stalled tasks hold the device and cannot be cancelled: a normal exit would
        # wait for them forever, so leave at once
        print(f"lscem: error: {e}", file=sys.stderr, flush=True)
        sys.stdout.flush()
        os._exit(3)
