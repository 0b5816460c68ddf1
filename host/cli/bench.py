"""``lscem bench``: run the benchmark suite, or tabulate, plot and compare records.

::

    lscem bench                      quick suite (under 2 minutes on 2 cores)
    lscem bench --full               the full suite (tens of minutes)
    lscem bench --only ndrange/cubic/mip native   only benchmarks whose name contains one
    lscem bench --table R.json ...   markdown table of one or more records
    lscem bench --plot [R.json ...]  PNG plots (of the given records, or of this run)
    lscem bench --compare A.json B.json    B/A time ratios with noise bounds
    lscem bench --model              the FPGA model's assumptions

A run writes its record to ``lscem-out/bench/`` under the current folder (or ``-o``) and the markdown table beside
it (same name, ``.md``), and prints the table.  Progress goes to stderr.  Also runnable as
``python -m lscem.bench``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

__all__ = ["add_bench_parser", "build_parser", "cmd_bench", "main"]


def _add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--full", action="store_true", help="run the full suite instead of the quick one")
    p.add_argument("--emulator", action="store_true",
                   help="run the emulator suite: the INTEL_FPGA device pipeline on Intel's FPGA "
                        "emulator (lscem[intel]), NUM_CU x CHANNEL_DEPTH")
    p.add_argument("--only", nargs="+", metavar="TEXT", default=None,
                   help="run only benchmarks whose name contains one of these (a trailing $ "
                        "anchors one at the end of the name)")
    p.add_argument("--reps", type=int, default=None, help="timed repetitions (default: suite's)")
    p.add_argument("--warmup", type=int, default=None, help="untimed runs after validation")
    p.add_argument("-o", "--output", default=None,
                   help="record file or folder (default lscem-out/bench/ under the current folder); with --plot: the plot folder")
    p.add_argument("--device", default=None, help="OpenCL device (as for lscem render)")
    p.add_argument("--no-native", action="store_true", help="skip the native C baseline")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    g = p.add_argument_group("records")
    g.add_argument("--table", nargs="+", metavar="RECORD", default=None,
                   help="print the markdown table of these records")
    g.add_argument("--plot", nargs="*", metavar="RECORD", default=None,
                   help="write PNG plots of these records (none given: of this run)")
    g.add_argument("--compare", nargs=2, metavar=("A", "B"), default=None,
                   help="print B/A time ratios of the benchmarks both records have")
    g.add_argument("--model", action="store_true", help="print the FPGA model's assumptions")


def add_bench_parser(subparsers) -> argparse.ArgumentParser:
    """Add ``bench`` to the ``lscem`` command line's subparsers."""
    p = subparsers.add_parser("bench", help="run benchmarks; tabulate, plot, compare records",
                              description=__doc__.split("\n\n")[0],
                              formatter_class=argparse.RawDescriptionHelpFormatter,
                              epilog=__doc__.split("::", 1)[1] if "::" in __doc__ else None)
    _add_args(p)
    p.set_defaults(func=cmd_bench)
    return p


def _say(quiet: bool):
    if quiet:
        return lambda s: None

    def say(s: str) -> None:
        print(s, file=sys.stderr, flush=True)

    return say


def cmd_bench(args) -> int:
    from lscem.bench import model, records

    if args.model:
        print(model.assumptions_table())
        return 0
    if args.compare:
        try:
            a, b = (records.load_record(p) for p in args.compare)
        except (OSError, ValueError) as e:
            print(f"lscem bench: error: {e}", file=sys.stderr)
            return 2
        rows = records.compare_records(a, b)
        print(records.format_compare(rows, Path(args.compare[0]).name, Path(args.compare[1]).name))
        return 0
    if args.table:
        try:
            recs = [records.load_record(p) for p in args.table]
        except (OSError, ValueError) as e:
            print(f"lscem bench: error: {e}", file=sys.stderr)
            return 2
        print(records.markdown_table(recs))
        return 0
    if args.plot:
        try:
            recs = [records.load_record(p) for p in args.plot]
        except (OSError, ValueError) as e:
            print(f"lscem bench: error: {e}", file=sys.stderr)
            return 2
        out = Path(args.output) if args.output else Path(args.plot[0]).with_suffix("")
        for f in records.plot_records(recs, out):
            print(f)
        return 0

    from lscem.bench.suites import run_suite

    say = _say(args.quiet)
    if args.full and args.emulator:
        print("lscem bench: error: --full and --emulator are two suites; choose one", file=sys.stderr)
        return 2
    suite = "emulator" if args.emulator else "full" if args.full else "quick"
    say(f"lscem bench: {suite} suite (PoCL and FPGA-emulator figures are CPU emulation, not "
        f"FPGA performance)")
    out_path = args.output if args.plot is None else None
    where: list = []

    def checkpoint(rec):      # the record as it grows: a killed run keeps its rows
        where[:] = [records.write_record(rec, where[0] if where else out_path)]

    rec = run_suite(suite, device=args.device, only=args.only, reps=args.reps,
                    warmup=args.warmup, progress=say, native=not args.no_native,
                    on_entry=checkpoint)
    path = records.write_record(rec, where[0] if where else out_path)
    table = records.markdown_table([rec])
    md = path.with_suffix(".md")
    md.write_text(table + "\n\n## FPGA model assumptions\n\n" + model.assumptions_table() + "\n")
    print(table)
    say(f"record: {path}\ntable: {md}")
    if args.plot is not None:
        out = Path(args.output) if args.output else path.with_suffix("")
        for f in records.plot_records([rec], out):
            say(f"plot: {f}")
    bad = [e["name"] for e in rec["results"] if e.get("status") in ("invalid", "error")]
    if bad:
        say(f"{len(bad)} benchmark(s) invalid or failed: " + ", ".join(bad[:10]))
        return 1
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m lscem.bench", description=__doc__.split("\n\n")[0])
    _add_args(p)
    p.set_defaults(func=cmd_bench)
    return p


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["_worker"]:
        from lscem.bench.suites import worker

        return worker(argv[1])
    args = build_parser().parse_args(argv)
    return args.func(args)
