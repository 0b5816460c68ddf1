"""Run under mpiexec: online accumulation of several channels over MPI, rank 0's images
after every update.

Usage: mpiexec -n P python acquire_channels_check.py STACK.npy OUT.npz [--timeout 30]

``STACK.npy`` is ``(c, z, y, x)``. For every case of :func:`cases` rank 0 grows one
volume per channel slice by slice (the batches of the case), calls
:meth:`lscem.cluster.online.MPIChannelAccumulator.update` after each batch (and
``set_view`` where the case says so) and stores every channel's finished image
(``CASE/STEP/img``, ``(C, H, W)``), composited partial (``CASE/STEP/par``,
``(C, H, W, 4)``), the 8-bit blend (``CASE/STEP/rgb8``) and the slice count; the other
ranks run :func:`lscem.cluster.online.serve`. ``meta`` (JSON): rank count, bounds,
orders, the resolved settings per case, per-rank channel kernel ms of the last update.
The test replays the same cases with a single-process
:class:`lscem.multichannel.ChannelAccumulator` and compares.
"""

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from mpi4py import MPI

import lscem
from lscem.channels import ChannelSettings
from lscem.cluster import MPIRenderer, abort_on_error
from lscem.cluster.online import OnlineRoot, serve

sys.path.insert(0, str(Path(__file__).parent))
from acquire_check import SPACING, view  # noqa: E402  (the same views and spacing)


def cases(nz):
    """(name, mode, view index, settings kw, mode kw, batches, {step: view to switch to})."""
    full = [(0.0, 4095.0)]                        # acquire's rule: full scale, fixed
    out = []
    for mode in ("mip", "minip", "average", "nearest"):
        for vi in (0, 1):
            out.append((f"{mode}/{vi}/each", mode, vi, {"windows": full}, {}, [1] * nz, {}))
    out.append(("mip/2/batch", "mip", 2, {"windows": full, "colours": ["cyan", "#ff8000"]},
                {}, [2, 3, 1, 3][:nz], {}))
    out.append(("average/0/view", "average", 0, {"windows": full}, {}, [1] * nz, {4: 1}))
    # nearest with one threshold given and one resolved (Otsu) on rank 0
    out.append(("nearest/1/given", "nearest", 1, {"windows": full, "thresholds": [None, 1500.0]},
                {}, [3, 1, 4, 1], {}))
    # windows left unset: each channel's own range from the first update's slices
    out.append(("mip/0/defaultwin", "mip", 0, {}, {}, [2] + [1] * (nz - 2), {}))
    out.append(("nearest/0/shaded", "nearest", 0, {"windows": full},
                {"shading": lscem.Shading()}, [1] * nz, {}))
    # alpha: one ChannelVolume and one accumulator per rank, merged per sample, one RGBA
    # partial through the alpha swap; each channel's default ramp resolved on rank 0
    out.append(("alpha/0/each", "alpha", 0, {}, {"ert": 2.0}, [1] * nz, {}))
    out.append(("alpha/1/batch", "alpha", 1, {"colours": ["cyan", "#ff8000"]}, {"ert": 2.0},
                [2, 3, 1, 3][:nz], {}))
    # the default early termination and a view change (from below to oblique)
    out.append(("alpha/2/view", "alpha", 2, {}, {}, [1] * nz, {5: 0}))
    return out


def settings_of(kw, n):
    return ChannelSettings.build(range(n), **kw)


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
    nc, nz = data.shape[:2]
    root = OnlineRoot(mr)
    out, meta = {}, {"p": p, "bounds": {}, "order": {}, "settings": {}, "ranks": {}}
    try:
        for name, mode, vi, skw, kw, batches, switch in cases(nz):
            vols = [lscem.Volume.growing(data.shape[2:], nz, data.dtype, SPACING)
                    for _ in range(nc)]
            acc = root.channel_accumulator(mr.renderer, vols, view(vi), mode,
                                           settings_of(skw, nc), **kw)
            step = 0

            def keep(up, step):
                out[f"{name}/{step}/img"] = up.images
                out[f"{name}/{step}/par"] = up.partial
                out[f"{name}/{step}/rgb8"] = up.rgb8
                out[f"{name}/{step}/nz"] = np.int64(up.nz)

            for b in batches:
                for _ in range(b):
                    k = vols[0].nz
                    for c in range(nc)[::-1]:          # the Session's order: the first last
                        vols[c].append(data[c, k])
                up = acc.update()
                assert up.slices == list(range(vols[0].nz - b, vols[0].nz)), (up.slices, b)
                keep(up, step)
                step += 1
                if step in switch:
                    keep(acc.set_view(view(switch[step])), step)
                    step += 1
            meta["bounds"][name] = root.bounds
            meta["order"][name] = root.log[-1]["order"]
            meta["settings"][name] = acc.settings.as_dict()
            meta["ranks"][name] = root.log[-1]["ranks"]
            meta.setdefault("paths", {})[name] = acc.path
            meta.setdefault("partial_shape", {})[name] = list(acc._partial.shape)
            meta["spec_channels"] = root.spec["n_channels"]
            acc.close()
        meta["report"] = {k: v for k, v in root.report()["mpi"].items()
                          if k in ("channels", "channel_path", "ranks", "operator")}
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
