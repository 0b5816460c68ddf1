"""Run under mpiexec: one rank misbehaves during an MPI render; the job must end non-zero.

Usage: mpiexec -n P python render_fail.py MODE [--victim R] [--stage S] [--timeout T]
       [--render-mode mip]

MODE is what the victim rank does at stage S instead of taking part:

- ``sleep``: sleeps (practically) forever, as a hung reader or renderer would;
- ``exit0``: returns early with status 0 (mpi4py then waits in MPI_Finalize);
- ``raise``: raises inside :func:`abort_on_error`, which aborts the job;
- ``none``: takes part normally (control: everything succeeds).

Stage ``distribute``: before the slabs are sent (rank 0 holds the volume and sends the
slabs); stage ``render``: after the slabs arrived, instead of rendering (in mode
``--render-mode``: mip fails in compositing, nearest and alpha already in the gather of
the whole-volume subsample). Start-up runs with
a generous deadline, the rest with ``--timeout`` (default 2 s). Every healthy rank prints
``rank R: done`` after its render returns.
"""

import argparse
import sys
import time

import numpy as np
from mpi4py import MPI

import lscem
from lscem.cluster import MPIRenderer, abort_on_error


def misbehave(mode, rank):
    if mode == "sleep":
        time.sleep(3600)
    elif mode == "exit0":
        return True
    elif mode == "raise":
        raise RuntimeError(f"rank {rank}: planted failure")
    return False


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("mode", choices=["sleep", "exit0", "raise", "none"])
    ap.add_argument("--victim", type=int, default=1)
    ap.add_argument("--stage", choices=["distribute", "render"], default="render")
    ap.add_argument("--timeout", type=float, default=2.0)
    ap.add_argument("--render-mode", default="mip")
    args = ap.parse_args()
    comm = MPI.COMM_WORLD
    rank = comm.Get_rank()
    mr = MPIRenderer(comm, timeout=60.0)
    mr.timeout = args.timeout
    victim = rank == args.victim and args.mode != "none"
    data = np.random.default_rng(0).random((13, 20, 24)).astype(np.float32) if rank == 0 else None
    if victim and args.stage == "distribute" and misbehave(args.mode, rank):
        return 0
    dv = mr.distribute(data, (1.0, 1.0, 1.0))
    if victim and args.stage == "render" and misbehave(args.mode, rank):
        return 0
    mr.render(dv, lscem.View(rotate=(30, 20, 0), size=(24, 20)), args.render_mode)
    print(f"rank {rank}: done", flush=True)
    return 0


if __name__ == "__main__":
    with abort_on_error(MPI.COMM_WORLD):
        code = main()
    sys.exit(code)
