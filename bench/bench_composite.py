"""Time sort-last compositing (binary swap) of a square float32 RGBA image per operator.

Run under MPI::

    mpiexec -n 4 python bench/bench_composite.py --size 1024

For each operator: build the ranks' partial images (:func:`lscem.cluster.testing.
random_partials`), composite once and validate the result on rank 0 against
:func:`lscem.cluster.composite_reference` (nothing is timed before it is validated), then
``--warmup`` untimed and ``--reps`` timed repetitions. A repetition is timed on every rank
between a ``Barrier`` and the return of :func:`lscem.cluster.composite` with
``MPI.Wtime``; the time of a repetition is the maximum over ranks (the root returns last,
after the gather). Rank 0 prints one JSON line per operator with every repetition in ms,
the median and minimum, bytes sent per rank (swap + fold, and gather), the validation
error and the run's context (commit, MPI library, host). Loopback timings on a shared,
oversubscribed machine are noisy: compare medians, not single runs.
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
from pathlib import Path

import numpy as np
from mpi4py import MPI

from lscem.cluster import compositing
from lscem.cluster import OPERATORS, abort_on_error, composite, composite_reference
from lscem.cluster.testing import random_partials


def _git(*args: str) -> str | None:
    try:
        return subprocess.run(["git", *args], cwd=Path(__file__).resolve().parent,
                              capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", type=int, default=1024, help="image is SIZE x SIZE x 4 float32")
    ap.add_argument("--ops", nargs="+", default=list(OPERATORS), choices=list(OPERATORS))
    ap.add_argument("--reps", type=int, default=15)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--timeout", type=float, default=60.0,
                    help="composite() deadline per phase in s; <= 0: None (blocking Waitall)")
    ap.add_argument("--overwrite", action="store_true",
                    help="composite in the input buffer (overwrite_input=True), no copy")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--spin-s", type=float, default=None,
                    help="override the polling loop's spin phase (s) before it sleeps")
    args = ap.parse_args(argv)
    comm = MPI.COMM_WORLD
    rank, p = comm.Get_rank(), comm.Get_size()
    timeout = args.timeout if args.timeout > 0 else None
    if args.spin_s is not None:
        compositing._Exchange.SPIN_S = args.spin_s
    shape = (args.size, args.size, 4)
    context = None
    if rank == 0:
        status = _git("status", "--porcelain")
        context = {
            "commit": _git("rev-parse", "HEAD"), "dirty": bool(status) if status is not None else None,
            "mpi": MPI.Get_library_version().strip().splitlines()[0],
            "mpi4py": sys.modules["mpi4py"].__version__, "numpy": np.__version__,
            "host": platform.node(), "python": platform.python_version(),
        }
    for name in args.ops:
        images = random_partials(p, shape, name, seed=args.seed)  # every rank: check on root
        mine = images[rank]
        order = list(range(p))[::-1] if name == "over" else None  # non-trivial order for over
        res, st = composite(comm, mine, name, order=order, timeout=timeout, return_stats=True)
        err = None
        if rank == 0:
            ref = composite_reference(images, name, order)
            with np.errstate(invalid="ignore"):
                d = np.abs(res - ref)
                d[np.isinf(ref) & (res == ref)] = 0.0
                err = float(np.max(d, initial=0.0))
            valid = bool(np.allclose(res, ref, rtol=1e-6, atol=1e-7))
        else:
            valid = None
        valid = comm.bcast(valid, root=0)
        del images, res
        times = []
        for i in range(args.warmup + args.reps):
            buf = mine.copy() if args.overwrite else mine
            comm.Barrier()
            t0 = MPI.Wtime()
            _, st = composite(comm, buf, name, order=order, timeout=timeout,
                              overwrite_input=args.overwrite, return_stats=True)
            dt = comm.allreduce(MPI.Wtime() - t0, op=MPI.MAX)
            if i >= args.warmup:
                times.append(dt * 1e3)
        stats = comm.gather(st, root=0)
        if rank == 0:
            image_bytes = int(np.prod(shape)) * 4
            rec = {
                "bench": "composite", "op": name, "ranks": p, "size": args.size,
                "image_bytes": image_bytes, "timeout_s": timeout,
                "wait": "poll" if timeout else "waitall", "overwrite_input": args.overwrite,
                "spin_s": compositing._Exchange.SPIN_S,
                "reps": args.reps, "warmup": args.warmup, "unit": "ms",
                "median_ms": float(np.median(times)), "min_ms": float(np.min(times)),
                "times_ms": [round(t, 3) for t in times],
                "bytes_sent_per_rank": [s.bytes_sent for s in stats],
                "gather_bytes_sent_per_rank": [s.gather_bytes_sent for s in stats],
                "max_bytes_sent_fraction": max(s.bytes_sent for s in stats) / image_bytes,
                "last_rep_wait_ms_per_rank": [round(s.seconds_wait * 1e3, 3) for s in stats],
                "last_rep_compute_ms_per_rank": [round(s.seconds_compute * 1e3, 3) for s in stats],
                "valid": valid, "max_abs_err": err, **context,
            }
            print(json.dumps(rec), flush=True)
        if not valid:
            return 1
    return 0


if __name__ == "__main__":
    with abort_on_error(MPI.COMM_WORLD):
        code = main()
    sys.exit(code)
