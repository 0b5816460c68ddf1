"""Run under mpiexec: online accumulation over MPI, rank 0's image after every update.

Usage: mpiexec -n P python acquire_check.py STACK.npy OUT.npz [--timeout 30]

For every case of :func:`cases` rank 0 grows a volume of the stack slice by slice (the
batches of the case), calls :meth:`lscem.cluster.online.MPIAccumulator.update` after
each batch (and ``set_view`` where the case says so) and stores the finished image
(``CASE/STEP/img``), the composited partial (``CASE/STEP/par``) and the slice count
(``CASE/STEP/nz``); the other ranks run :func:`lscem.cluster.online.serve`. ``meta``
holds a JSON string: rank count, slab bounds and orders per case, and rank 0's log of
the last case. The test replays the same cases with a single-process
:class:`lscem.Accumulator` and compares.
"""

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from mpi4py import MPI

import lscem
from lscem.cluster import MPIRenderer, abort_on_error
from lscem.cluster.online import OnlineRoot, serve

SPACING = (2.0, 0.7, 0.5)
SIZE = (40, 32)
VIEWS = [{"rotate": (30, 20, 0)}, {"rotate": (180, 0, 0)}, {"rotate": (200, 30, 10)}]
MODES = ["mip", "minip", "average", "nearest", "alpha"]


def view(i):
    return lscem.View(size=SIZE, **VIEWS[i])


def cases(nz):
    """(name, mode, view index, mode kw, batches, {step: view index to switch to})."""
    out = []
    for mode in MODES:
        kw = {"ert": 2.0} if mode == "alpha" else {}
        for vi in (0, 1):
            out.append((f"{mode}/{vi}/each", mode, vi, kw, [1] * nz, {}))
    # coalesced updates (several slices per update) and a view change mid-way
    out.append(("mip/2/batch", "mip", 2, {}, [2, 3, 1, 3][: nz], {}))
    out.append(("alpha/0/batch", "alpha", 0, {"ert": 2.0}, [3, 1, 4, 1], {}))
    out.append(("average/0/view", "average", 0, {}, [1] * nz, {4: 1}))
    # gradient shading: each slab holds a ghost slice either side; the live image lags
    # one slice, as one process's does
    out.append(("nearest/0/shaded", "nearest", 0, {"shading": lscem.Shading()}, [1] * nz, {}))
    out.append(("alpha/1/shaded", "alpha", 1, {"ert": 2.0, "shading": lscem.Shading()},
                [2, 1, 3, 1][: nz], {}))
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("stack", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--timeout", type=float, default=30.0)
    args = ap.parse_args()
    comm = MPI.COMM_WORLD
    rank, p = comm.Get_rank(), comm.Get_size()
    mr = MPIRenderer(comm, timeout=args.timeout, abort=False)
    if rank != 0:
        return serve(mr, idle_timeout=120.0)
    data = np.load(args.stack)
    nz = data.shape[0]
    root = OnlineRoot(mr)
    out, meta = {}, {"p": p, "bounds": {}, "order": {}}
    try:
        for name, mode, vi, kw, batches, switch in cases(nz):
            vol = lscem.Volume.growing(data.shape[1:], nz, data.dtype, SPACING)
            acc = root.accumulator(mr.renderer, vol, view(vi), mode, **kw)
            step = 0
            for b in batches:
                for _ in range(b):
                    vol.append(data[vol.nz])
                up = acc.update()
                out[f"{name}/{step}/img"] = up.image
                out[f"{name}/{step}/par"] = up.partial
                out[f"{name}/{step}/nz"] = np.int64(up.nz)
                assert up.slices == list(range(vol.nz - b, vol.nz)), (up.slices, b)
                step += 1
                if step in switch:
                    up = acc.set_view(view(switch[step]))
                    out[f"{name}/{step}/img"] = up.image
                    out[f"{name}/{step}/par"] = up.partial
                    out[f"{name}/{step}/nz"] = np.int64(up.nz)
                    step += 1
            meta["bounds"][name] = root.bounds
            meta["order"][name] = root.log[-1]["order"]
            acc.close()
        meta["log"] = root.log[-3:]
        meta["updates"] = len(root.log)
    finally:
        root.end(0)
    np.savez(args.out, meta=json.dumps(meta), **out)
    print(json.dumps({"p": p, "updates": meta["updates"]}), flush=True)
    return 0


if __name__ == "__main__":
    with abort_on_error(MPI.COMM_WORLD):
        code = main()
    sys.exit(code)
