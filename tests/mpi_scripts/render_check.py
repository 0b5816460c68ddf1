"""Run under mpiexec: render every case with MPIRenderer, save the root's images to .npz.

Usage: mpiexec -n P python render_check.py DATA_DIR OUT.npz [--timeout 30]

DATA_DIR holds ``u16.npy`` (read by every rank from a memory map, its own slab only),
``f32.npy`` (loaded by rank 0 alone, which sends the slabs) and ``u8.npy`` (loaded by every
rank, each taking its slab: ``SlabSource.from_array``). For every source, mode
(mip, minip, average, nearest, alpha) and view of :data:`VIEWS`, rank 0 stores the
finished image (``img``), the composited partial (``par``), the depth (nearest, ``dep``)
and the total sample count under ``SOURCE/MODE/VIEW/ERT``; alpha is rendered without
early ray termination (``ert=2``: exactly the single-process image) and with the default.
The defaults of nearest's threshold and alpha's transfer function are left to
MPIRenderer (computed on the root from the whole volume). ``meta`` holds a JSON string:
the rank count, the slab bounds, the parameters used per case and the errors raised by
the error cases (more ranks than cells; an invalid array on the root). The test compares
with single-process renders.
"""

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from mpi4py import MPI

import lscem
from lscem.cluster import MPIRenderer, SlabSource, abort_on_error

SPACING = {"npy": (2.0, 0.7, 0.5), "scatter": (1.5, 0.6, 0.6), "array": (3.0, 0.5, 0.5)}
VIEWS = [
    {"rotate": (0, 0, 0)},
    {"rotate": (30, 20, 0)},
    {"rotate": (-50, 10, 70)},
    {"rotate": (180, 0, 0)},        # from below: visibility order reversed
    {"rotate": (90, 0, 0)},         # zero z component: rays parallel to the slabs
    {"rotate": (200, 30, 10)},      # oblique, from below
    {"rotate": (20, -35, 5), "step": 0.7, "zoom": 1.3, "pan": (1.5, -2.0)},
    # clipped: a box and two planes cut across the slab boundaries
    {"rotate": (25, 15, 0), "clip_box": (2.0, 40.0, 1.0, 20.0, 0.0, 22.0),
     "clip_planes": ((0.2, 0.1, 1.0, 9.0), (1.0, -1.0, 0.3, -5.0))},
    # perspective, the eye above slice 0 and below the last: one slab order per view
    {"rotate": (20, 10, 0), "perspective": 50.0},
    {"rotate": (170, 15, 0), "perspective": 40.0},
]
MODES = ["mip", "minip", "average", "nearest", "alpha"]
SIZE = (40, 32)
#: gradient-shaded renders (views by index): the slabs read one ghost slice either side
SHADED = [(1, "nearest"), (1, "alpha"), (3, "alpha"), (9, "nearest")]
SHADING = lscem.Shading(gradient_opacity=40.0)


def view(i):
    return lscem.View(size=SIZE, **VIEWS[i])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("data", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--timeout", type=float, default=30.0)
    args = ap.parse_args()
    comm = MPI.COMM_WORLD
    rank, p = comm.Get_rank(), comm.Get_size()
    mr = MPIRenderer(comm, timeout=args.timeout)
    sources = {
        "npy": SlabSource.from_npy(args.data / "u16.npy"),
        "scatter": np.load(args.data / "f32.npy") if rank == 0 else None,
        "array": SlabSource.from_array(np.load(args.data / "u8.npy")),
    }
    out, meta = {}, {"p": p, "bounds": {}, "params": {}, "errors": {}, "threads": mr.threads,
                     "order": {}}
    for name, src in sources.items():
        dv = mr.distribute(src, SPACING[name])
        meta["bounds"][name] = dv.bounds
        for vi in range(len(VIEWS)):
            for mode in MODES:
                for ert in ([2.0, None] if mode == "alpha" else [None]):
                    f = mr.render(dv, view(vi), mode, ert=ert)
                    if rank == 0:
                        key = f"{name}/{mode}/{vi}/{ert}"
                        out[key + "/img"] = f.image
                        out[key + "/par"] = f.partial
                        out[key + "/n"] = np.int64(f.samples)
                        if f.depth is not None:
                            out[key + "/dep"] = f.depth
                        meta["params"][key] = f.parameters
                        meta["order"][key] = f.order
                    else:
                        assert f.image is None and f.partial is None
        for vi, mode in SHADED:
            kw = {"ert": 2.0} if mode == "alpha" else {}
            f = mr.render(dv, view(vi), mode, shading=SHADING, **kw)
            if rank == 0:
                key = f"shaded:{name}/{mode}/{vi}"
                out[key + "/img"] = f.image
                out[key + "/n"] = np.int64(f.samples)
    # error cases, raised alike on every rank
    if p >= 2:
        try:
            mr.distribute(SlabSource.from_array(np.zeros((p, 8, 8), np.uint16)), (1, 1, 1))
        except lscem.RenderError as e:
            meta["errors"]["too_many_ranks"] = str(e)
    bad = np.zeros((6, 8, 8), np.float32)
    bad[3, 2, 1] = np.nan
    try:
        mr.distribute(bad if rank == 0 else None, (1, 1, 1))
    except lscem.VolumeError as e:
        meta["errors"]["nan_on_root"] = str(e)
    errors = comm.gather(meta["errors"], root=0)
    if rank == 0:
        meta["errors_all_ranks"] = errors
        np.savez(args.out, meta=json.dumps(meta), **out)
        print(json.dumps({"p": p, "cases": len(meta["params"])}), flush=True)
    return 0


if __name__ == "__main__":
    with abort_on_error(MPI.COMM_WORLD):
        code = main()
    sys.exit(code)
