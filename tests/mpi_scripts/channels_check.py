"""Run under mpiexec: multi-channel renders with MPIRenderer.render_channels; save the
root's results to .npz.

Usage: mpiexec -n P python channels_check.py DATA_DIR OUT.npz [--timeout 30]

DATA_DIR holds ``c2.npy`` (z, c, y, x), 2 channels, read by every rank from a memory map
(its own slices of each channel: ``SlabSource.from_npy(path, channel=c)``), and
``c3.npy``, 3 channels, loaded by rank 0 alone, which sends every channel's slabs
(``distribute_channels(array, n_channels=3)``). For every source, mode and view of
:data:`CASES`, rank 0 stores per channel the finished image (``img``), the composited
partial (``par``), the depth (``dep``, where the mode has one) and the sample count
(``n``), the blend (``rgb``, ``rgb8``) and the settings used (``meta``); and, to check
that one swap of all channels is C swaps of one channel, the composited partial of each
channel rendered alone over MPI with the same parameters (``one``). The error cases
(shaded alpha with several channels, settings for the wrong number of channels) are raised alike on
every rank; every rank's message is gathered. Alpha with several channels (every default
for c2; colours and one transfer function given for c3; ``ert`` 2 and the default) stores
the merged image (``img``), its composited partial (``par``), the samples of all channels
(``n``), the blend, the settings and the swap's path, operator and bytes, and each
channel rendered alone over MPI with its transfer function (``C/one``).
"""

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from mpi4py import MPI

import lscem
from lscem.channels import ChannelSettings
from lscem.cluster import MPIRenderer, SlabSource, abort_on_error

SPACING = {"c2": (2.0, 0.7, 0.5), "c3": (1.5, 0.6, 0.6)}
VIEWS = [
    {"rotate": (0, 0, 0)},
    {"rotate": (30, 20, 0)},
    {"rotate": (180, 0, 0)},        # from below: visibility order reversed
    {"rotate": (200, 30, 10), "step": 0.7},
]
MODES = ["mip", "minip", "average", "nearest"]
SIZE = (40, 32)


def settings_for(name):
    """c2: every default (windows, Otsu thresholds); c3: colours, one window and one
    threshold given, the rest default."""
    if name == "c2":
        return None
    return ChannelSettings.build([0, 1, 2], colours=["cyan", "#ff8000", "grey"],
                                 windows=[None, (0.2, 0.7), None],
                                 thresholds=[None, 0.45, None])


#: alpha's early termination: off (the composite equals one process's to rounding) and
#: the default (a slab behind an opaque one renders on: up to 1 - ert)
ALPHA_ERTS = (2.0, None)


def alpha_settings_for(name):
    """c2: every default (each channel's default ramp, the default colours); c3: colours
    and one transfer function given, the others default."""
    if name == "c2":
        return None
    return ChannelSettings.build([0, 1, 2], colours=["cyan", "#ff8000", "grey"],
                                 tfs=[None, lscem.TransferFunction.ramp(0.3, 0.8, opacity=0.2,
                                                                        colour="grey"), None])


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
    c3 = np.load(args.data / "c3.npy").transpose(1, 0, 2, 3) if rank == 0 else None
    out, meta = {}, {"p": p, "bounds": {}, "settings": {}, "errors": {}, "order": {}}
    for name in ("c2", "c3"):
        if name == "c2":
            dvs = mr.distribute_channels([SlabSource.from_npy(args.data / "c2.npy", channel=c)
                                          for c in range(2)], SPACING[name])
        else:
            dvs = mr.distribute_channels(c3, SPACING[name], n_channels=3)
        meta["bounds"][name] = dvs[0].bounds
        for vi in range(len(VIEWS)):
            for mode in MODES:
                cf = mr.render_channels(dvs, view(vi), mode, settings_for(name))
                # each channel alone over MPI, with the parameters the blend used
                ones = []
                for s, dv in zip(cf.settings, dvs):
                    kw = {"threshold": s.threshold} if mode == "nearest" else {}
                    ones.append(mr.render(dv, view(vi), mode, stats=False, **kw))
                key = f"{name}/{mode}/{vi}"
                if rank != 0:
                    assert cf.rgb is None and cf.images is None
                    continue
                for c, (f, one) in enumerate(zip(cf.frames, ones)):
                    out[f"{key}/{c}/img"] = f.image
                    out[f"{key}/{c}/par"] = f.partial
                    out[f"{key}/{c}/one"] = one.partial
                    out[f"{key}/{c}/n"] = np.int64(f.samples)
                    if f.depth is not None:
                        out[f"{key}/{c}/dep"] = f.depth
                out[key + "/rgb"] = cf.rgb
                out[key + "/rgb8"] = cf.rgb8
                meta["settings"][key] = cf.settings.as_dict()
                meta["order"][key] = cf.order
                meta.setdefault("swap", {})[key] = {
                    "bytes_sent": [r["bytes_sent"] for r in cf.ranks],
                    "path": cf.path, "samples": cf.samples,
                    "channel_samples": cf.channel_samples}
            # alpha: every rank one launch of its slab's channels merged per sample, one
            # RGBA partial through the alpha swap; without and with early termination
            for ert in ALPHA_ERTS:
                cf = mr.render_channels(dvs, view(vi), "alpha", alpha_settings_for(name),
                                        ert=ert)
                # each channel alone over MPI (one-channel alpha, its transfer function):
                # the one-channel standard's own error on this case
                ones = [mr.render(dv, view(vi), "alpha", stats=False, tf=s.tf, ert=ert)
                        for s, dv in zip(cf.settings, dvs)]
                key = f"{name}/alpha/{vi}/{ert}"
                if rank != 0:
                    assert cf.rgb is None and cf.images is None
                    continue
                f = cf.frames[0]
                assert all(np.array_equal(g.partial, f.partial) for g in cf.frames)  # one merged
                out[key + "/img"] = f.image
                out[key + "/par"] = f.partial
                out[key + "/n"] = np.int64(cf.samples)
                for c, one in enumerate(ones):
                    out[f"{key}/{c}/one"] = one.image
                out[key + "/rgb"] = cf.rgb
                out[key + "/rgb8"] = cf.rgb8
                meta["settings"][key] = cf.settings.as_dict()
                meta["order"][key] = cf.order
                meta.setdefault("swap", {})[key] = {
                    "bytes_sent": [r["bytes_sent"] for r in cf.ranks],
                    "path": cf.path, "samples": cf.samples, "operator": cf.operator,
                    "channel_samples": cf.channel_samples,
                    "channel_kernel_ms": [r["channel_kernel_ms"] for r in cf.ranks]}
    # error cases, raised alike on every rank
    try:
        mr.render_channels(dvs, view(0), "alpha", shading=lscem.Shading())
    except lscem.RenderError as e:
        meta["errors"]["alpha_shade"] = str(e)
    try:
        mr.render_channels(dvs, view(0), "mip", ChannelSettings.build([0, 1]))
    except lscem.RenderError as e:
        meta["errors"]["count"] = str(e)
    errors = comm.gather(meta["errors"], root=0)
    if rank == 0:
        meta["errors_all_ranks"] = errors
        np.savez(args.out, meta=json.dumps(meta), **out)
        print(json.dumps({"p": p, "cases": len(meta["settings"])}), flush=True)
    return 0


if __name__ == "__main__":
    with abort_on_error(MPI.COMM_WORLD):
        code = main()
    sys.exit(code)
