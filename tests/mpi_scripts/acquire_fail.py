"""Run under mpiexec: ``lscem acquire --mpi`` with one rank misbehaving.

Usage: ACQUIRE_FAIL=HOW:RANK:SLICE mpiexec -n P python acquire_fail.py acquire --mpi ...

The rank RANK, when it is sent slice SLICE (of its slab) to composite, instead

- ``sleep``: sleeps (practically) forever, as a hung renderer would;
- ``raise``: raises RuntimeError("planted failure") (reported to rank 0, no hang).

Everything else is ``lscem.cli.main`` with the given arguments.
"""

import os
import sys
import time

from mpi4py import MPI

from lscem import cli
from lscem.cluster import online


def plant():
    how, victim, k = os.environ["ACQUIRE_FAIL"].split(":")
    if MPI.COMM_WORLD.Get_rank() != int(victim):
        return
    absorb = online._Slab.absorb

    def bad(self, first, data):
        if data is not None and first <= int(k) < first + len(data):
            if how == "sleep":
                time.sleep(3600)
            raise RuntimeError("planted failure")
        return absorb(self, first, data)

    online._Slab.absorb = bad


if __name__ == "__main__":
    plant()
    sys.exit(cli.main(sys.argv[1:]))
