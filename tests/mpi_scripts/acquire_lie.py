"""Run under mpiexec: ``lscem acquire --mpi`` with an emulated imager that starts lying.

Usage: ACQUIRE_LIE=FRAME:KEY:VALUE mpiexec -n P python acquire_lie.py acquire --mpi ...

From frame FRAME on, the emulated imager (rank 0 runs it) misreports KEY as VALUE
(:class:`lscem.devices.EmulatedBackend`'s ``misreport`` keys, e.g. ``header_channels``):
the frames before it are true. Everything else is ``lscem.cli.main``.
"""

import os
import sys

from lscem import cli
from lscem.devices import emulator


def plant():
    frame, key, value = os.environ["ACQUIRE_LIE"].split(":")
    begin = emulator.EmulatedImager._begin_transfer

    def lying(self):
        if self.fifo and self.fifo[0][0].seq >= int(frame):
            self.misreport[key] = int(value)
        return begin(self)

    emulator.EmulatedImager._begin_transfer = lying


if __name__ == "__main__":
    plant()
    sys.exit(cli.main(sys.argv[1:]))
