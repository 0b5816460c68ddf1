"""Run under mpiexec: one rank misbehaves, the others must fail cleanly and quickly.

Usage: mpiexec -n P python composite_fail.py MODE [--victim R] [--timeout T]

MODE is what the victim rank does instead of compositing:

- ``sleep``: sleeps (practically) forever, as a hung renderer would;
- ``exit0``: returns early with status 0 (mpi4py then waits in MPI_Finalize);
- ``crash``: ends at once with ``os._exit(5)``, as a segfault would;
- ``raise``: raises inside :func:`abort_on_error`, which aborts the job;
- ``none``: takes part normally (control: everything succeeds).

The healthy ranks composite with ``timeout=T`` and the default ``abort=True``; each prints
``done`` after its composite returns.
"""

import argparse
import os
import sys
import time

from mpi4py import MPI

from lscem.cluster import abort_on_error, composite
from lscem.cluster.testing import random_partials


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("mode", choices=["sleep", "exit0", "crash", "raise", "none"])
    ap.add_argument("--victim", type=int, default=1)
    ap.add_argument("--timeout", type=float, default=2.0)
    args = ap.parse_args()
    comm = MPI.COMM_WORLD
    rank = comm.Get_rank()
    image = random_partials(comm.Get_size(), (37, 53), "over", seed=1)[rank]
    if rank == args.victim and args.mode != "none":
        if args.mode == "sleep":
            time.sleep(3600)
        elif args.mode == "exit0":
            return 0
        elif args.mode == "crash":
            os._exit(5)
        elif args.mode == "raise":
            raise RuntimeError(f"rank {rank}: planted failure")
    composite(comm, image, "over", timeout=args.timeout)
    print(f"rank {rank}: done", flush=True)
    return 0


if __name__ == "__main__":
    with abort_on_error(MPI.COMM_WORLD):
        code = main()
    sys.exit(code)
