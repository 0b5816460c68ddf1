"""Run under mpiexec: composite random partial images with every operator, check on root.

Every rank builds every rank's image from the seed; rank 0 compares the composite with
``composite_reference`` and prints one JSON line (``{"ok": ..., "checks": [...]}``); the
exit status is 0 only if every check passed. Byte counts are checked on every rank
against what the schedule implies.

Usage: mpiexec -n P python composite_check.py [--seeds 3] [--timeout 30]
"""

import argparse
import json
import sys

import numpy as np
from mpi4py import MPI

from lscem.cluster import (
    OPERATORS,
    abort_on_error,
    composite,
    composite_reference,
    plan_binary_swap,
)
from lscem.cluster.testing import random_partials

RTOL, ATOL = 1e-6, 1e-7  # ATOL ~ one float32 ulp at 1 for channels in [0, 1]
SHAPES = [(37, 53, 4), (2, 3, 4), (1, 7, 4), (64, 16, 4)]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--timeout", type=float, default=30.0)
    args = ap.parse_args()
    comm = MPI.COMM_WORLD
    rank, p = comm.Get_rank(), comm.Get_size()
    checks, ok = [], True
    for seed in range(args.seeds):
        order = [int(r) for r in np.random.default_rng(1000 + seed).permutation(p)]
        if seed == 0:
            order = list(range(p))
        for si, shape in enumerate(SHAPES):
            if seed > 0 and si > 0:
                continue  # the small shapes once, 37x53 for every seed
            for name in OPERATORS:
                images = random_partials(p, shape, name, seed=100 * seed + si)
                root = (seed + si) % p
                mine = images[rank].copy()
                res, st = composite(comm, images[rank], name, order=order, root=root,
                                    timeout=args.timeout, return_stats=True)
                untouched = np.array_equal(images[rank], mine, equal_nan=True)
                row_bytes = shape[1] * shape[2] * 4
                gathered = comm.gather((st, untouched, res is None), root=root)
                if rank != root:
                    continue
                stats = [g[0] for g in gathered]
                untouched = all(g[1] for g in gathered)  # no rank's input was modified
                none_elsewhere = all(g[2] for r, g in enumerate(gathered) if r != root)
                ref = composite_reference(images, name, order)
                with np.errstate(invalid="ignore"):
                    err = np.abs(res.astype(np.float64) - ref)
                    err[np.isinf(ref) & (res == ref)] = 0.0
                    rel = float(np.max(err / np.maximum(np.abs(ref), ATOL / RTOL), initial=0.0))
                good = bool(np.allclose(res, ref, rtol=RTOL, atol=ATOL))
                good &= res.dtype == np.float32 and res.shape == shape and none_elsewhere
                # bytes: a folded rank sends its whole image; a swap rank sends all rows
                # but its final ones in the swap, and those to the root; every byte sent
                # is received.
                height = shape[0]
                byte_ok = sum(s.bytes_sent for s in stats) == sum(s.bytes_received for s in stats)
                for s in stats:
                    fin = plan_binary_swap(p, s.vrank, height).final
                    if fin is None:
                        byte_ok &= s.role == "folded" and s.bytes_sent == height * row_bytes
                        byte_ok &= s.gather_bytes_sent == 0
                    else:
                        kept = (fin[1] - fin[0]) * row_bytes
                        byte_ok &= s.bytes_sent == height * row_bytes - kept
                        byte_ok &= s.gather_bytes_sent == (0 if s.rank == root else kept)
                byte_ok &= sum(s.gather_bytes_sent for s in stats) == stats[root].gather_bytes_received
                if p & (p - 1) == 0 and height % p == 0:  # exactly (1 - 1/p) image per rank
                    byte_ok &= all(s.bytes_sent == height * row_bytes * (p - 1) // p for s in stats)
                good &= bool(byte_ok) and untouched
                ok &= good
                checks.append({"op": name, "seed": seed, "shape": list(shape), "order": order,
                               "root": root, "ok": good, "max_rel_err": rel,
                               "bytes_ok": bool(byte_ok), "input_untouched": untouched,
                               "bytes_sent": [s.bytes_sent for s in stats]})
    # roots vary: collect every check on rank 0
    allchecks = comm.gather(checks, root=0)
    oks = comm.gather(ok, root=0)
    if rank == 0:
        flat = [c for cs in allchecks for c in cs]
        print(json.dumps({"p": p, "ok": all(oks), "checks": flat}), flush=True)
        return 0 if all(oks) else 1
    return 0


if __name__ == "__main__":
    with abort_on_error(MPI.COMM_WORLD):
        code = main()
    sys.exit(code)
