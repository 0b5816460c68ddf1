"""Strong and weak scaling of sort-last MPI rendering, and a model of the cluster case.

Run (the driver starts ``mpiexec`` itself, once per rank count and kind)::

    python bench/bench_mpi.py [--ranks 1 2 4] [--shape 33x768x768] [--cells-per-rank 16]
                              [--size 512x512] [--mode mip] [--reps 5]

Strong scaling renders the built-in phantom of ``--shape`` on 1, 2, 4 ranks; weak scaling
gives every rank ``--cells-per-rank`` cells (a phantom of ``cells * p + 1`` slices). Each
worker (``--worker``) builds an :class:`lscem.cluster.MPIRenderer` (each rank generates
its own phantom slices), renders once untimed (kernel build), then ``--reps`` frames,
each after a ``Barrier``; rank 0 prints one JSON line per run with the medians over the
frames of: each rank's kernel time (``render_ms``, device profiling) and compositing wall
time, the frame time on rank 0, and the bytes each rank sent (swap + fold + gather).
``composite_ms`` is the compositing time of the rank that finished rendering last (the
others' include waiting for it: ``composite_ms_max``).

Model of a cluster (one rank per node, ``p`` a power of two), from the measured costs:

* render: strong scaling ``T1 / p`` (``T1``: the one-rank kernel time, all cores of the
  node); weak scaling ``T1`` of the weak run (the per-rank work is constant);
* binary swap: ``log2 p`` rounds, round k sends ``B / 2**(k+1)`` bytes (``B = W*H*16``)
  and composites as many: ``alpha + bytes / bw + bytes * c`` per round, ``c`` the
  compositing cost per byte measured on the 2-rank run (``seconds_compute`` / bytes
  received); in all ``(1 - 1/p) B`` sent per rank;
* gather: the root receives ``(1 - 1/p) B`` in ``p - 1`` messages:
  ``(p - 1) alpha + (1 - 1/p) B / bw``;
* ``alpha`` (latency per message): 25 µs at 10 Gb/s (TCP Ethernet), 2 µs at 100 Gb/s
  (RDMA); bandwidth at 90 % of the line rate.

Output: the JSON lines (measured runs, then model rows ``"kind": "model-..."``) and a
markdown table. Loopback measurements on a shared machine with fewer cores than ranks
(PoCL threads are split: ``POCL_MAX_PTHREAD_COUNT = cores // ranks``) time-share the
cores: their render times do not scale; the model uses the one-rank costs.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import statistics
import subprocess
import sys
from pathlib import Path

LINKS = [(10.0, 25e-6), (100.0, 2e-6)]  # Gb/s, latency per message (s)
MODEL_RANKS = [16, 64]


def _shape(text):
    z, y, x = (int(t) for t in text.lower().split("x"))
    return z, y, x


def _size(text):
    w, h = (int(t) for t in text.lower().split("x"))
    return w, h


# --------------------------------------------------------------------------- worker


def worker(args) -> int:
    import numpy as np
    from mpi4py import MPI

    import lscem
    from lscem.cluster import MPIRenderer, SlabSource, abort_on_error

    comm = MPI.COMM_WORLD
    with abort_on_error(comm):
        rank, p = comm.Get_rank(), comm.Get_size()
        shape = args.shape
        if args.kind == "weak":
            shape = (args.cells_per_rank * p + 1, shape[1], shape[2])
        mr = MPIRenderer(comm, timeout=120.0)
        dv = mr.distribute(SlabSource.phantom(shape), (3.0, 0.5, 0.5))
        view = lscem.View(rotate=(30, 20, 0), size=tuple(args.size))
        mr.render(dv, view, args.mode)  # kernel build, default parameters
        frames = []
        for _ in range(args.reps):
            comm.Barrier()
            frames.append(mr.render(dv, view, args.mode))
        if rank != 0:
            return 0
        med = statistics.median
        per = []
        for r in range(p):
            rows = [f.ranks[r] for f in frames]
            per.append({"rank": r, "slices": rows[0]["slices"],
                        "render_ms": med(x["kernel_ms"] for x in rows),
                        "composite_ms": med(x["composite_ms"] for x in rows),
                        "composite_compute_ms": med(x["composite_compute_ms"] for x in rows),
                        "swap_bytes_sent": rows[0]["bytes_sent"],
                        "gather_bytes_sent": rows[0]["gather_bytes_sent"],
                        "bytes_sent": rows[0]["bytes_sent"] + rows[0]["gather_bytes_sent"],
                        "bytes_received": rows[0]["bytes_received"]})

        def last_to_render(f):  # its compositing time has no wait for slower renders in it
            return max(f.ranks, key=lambda x: x["render_ms"])["composite_ms"]

        rec = {"kind": args.kind, "ranks": p, "shape": list(shape), "image": list(args.size),
               "mode": args.mode, "reps": args.reps, "threads_per_rank": mr.threads,
               "device": mr.device_info.device,
               "render_ms_max": med(max(x["kernel_ms"] for x in f.ranks) for f in frames),
               "composite_ms": med(last_to_render(f) for f in frames),
               "composite_ms_max": med(max(x["composite_ms"] for x in f.ranks) for f in frames),
               "frame_ms": med(f.frame_ms for f in frames),
               "bytes_per_rank_max": max(x["bytes_sent"] for x in per),
               "swap_bytes_per_rank": max(x["swap_bytes_sent"] for x in per),
               "image_bytes": int(np.prod(args.size)) * 16, "per_rank": per,
               "mpi": MPI.Get_library_version().splitlines()[0].strip()}
        print(json.dumps(rec), flush=True)
    return 0


# --------------------------------------------------------------------------- driver


def run_mpiexec(p, argv, timeout):
    mpiexec = Path(sys.executable).with_name("mpiexec")
    cmd = [str(mpiexec), "-n", str(p), sys.executable, str(Path(__file__).resolve()),
           "--worker", *argv]
    env = dict(os.environ)
    env.pop("POCL_MAX_PTHREAD_COUNT", None)
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=env, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
        raise SystemExit(f"{' '.join(cmd)}: killed after {timeout} s\n{err[-2000:]}")
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)}: exit {proc.returncode}\n{err[-3000:]}")
    return json.loads(out.strip().splitlines()[-1])


def model(kind, p, t_render1, image_bytes, c_per_byte, gbps, alpha):
    bw = 0.9 * gbps * 1e9 / 8  # bytes/s
    render = t_render1 / p if kind == "strong" else t_render1
    rounds = int(math.log2(p))
    swap = sum(alpha + (image_bytes / 2 ** (k + 1)) * (1 / bw + c_per_byte)
               for k in range(rounds))
    gather = (p - 1) * alpha + (1 - 1 / p) * image_bytes / bw
    return {"kind": f"model-{kind}", "ranks": p, "link_gbps": gbps, "latency_us": alpha * 1e6,
            "render_ms_max": render * 1e3, "swap_ms": swap * 1e3, "gather_ms": gather * 1e3,
            "composite_ms": (swap + gather) * 1e3,
            "frame_ms": (render + swap + gather) * 1e3,
            "bytes_per_rank_max": int((1 - 1 / p) * image_bytes + image_bytes / p),
            "swap_bytes_per_rank": int((1 - 1 / p) * image_bytes),
            "image_bytes": image_bytes}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--kind", choices=["strong", "weak"], default="strong")
    ap.add_argument("--ranks", type=int, nargs="+", default=[1, 2, 4])
    ap.add_argument("--shape", type=_shape, default=(33, 768, 768), help="strong: phantom ZxYxX")
    ap.add_argument("--cells-per-rank", type=int, default=16, help="weak: cells per rank")
    ap.add_argument("--size", type=_size, default=(512, 512), help="image WxH")
    ap.add_argument("--mode", default="mip")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--timeout", type=float, default=600.0, help="per mpiexec run (s)")
    args = ap.parse_args(argv)
    if args.worker:
        return worker(args)
    common = ["--shape", "x".join(map(str, args.shape)), "--cells-per-rank",
              str(args.cells_per_rank), "--size", "x".join(map(str, args.size)),
              "--mode", args.mode, "--reps", str(args.reps)]
    rows = []
    for kind in ("strong", "weak"):
        for p in args.ranks:
            rec = run_mpiexec(p, ["--kind", kind, *common], args.timeout)
            print(json.dumps(rec), flush=True)
            rows.append(rec)
    # model inputs: one-rank render times, compositing cost per byte from a 2-rank run
    one = {r["kind"]: r for r in rows if r["ranks"] == 1}
    two = [r for r in rows if r["ranks"] == 2 and r["kind"] == "strong"]
    c = 0.0
    if two:
        pr = two[0]["per_rank"]
        recv = sum(x["bytes_received"] for x in pr)
        c = sum(x["composite_compute_ms"] for x in pr) * 1e-3 / recv if recv else 0.0
    models = []
    for kind in ("strong", "weak"):
        if kind not in one:
            continue
        for p in MODEL_RANKS:
            for gbps, alpha in LINKS:
                m = model(kind, p, one[kind]["render_ms_max"] * 1e-3, one[kind]["image_bytes"],
                          c, gbps, alpha)
                m["composite_s_per_byte"] = c
                print(json.dumps(m), flush=True)
                models.append(m)
    print()
    print("| kind | ranks | link | render ms (slowest rank) | compositing ms | frame ms | "
          "swap bytes/rank | swap+gather bytes/rank (max) |")
    print("|---|---:|---|---:|---:|---:|---:|---:|")
    for r in rows + models:
        link = f"{r['link_gbps']:g} Gb/s" if "link_gbps" in r else "loopback"
        print(f"| {r['kind']} | {r['ranks']} | {link} | {r['render_ms_max']:.2f} | "
              f"{r['composite_ms']:.2f} | {r['frame_ms']:.2f} | {r['swap_bytes_per_rank']} | "
              f"{r['bytes_per_rank_max']} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
