"""Online (accumulative) rendering over MPI: ``mpiexec -n P lscem acquire --mpi [--channels]``.

Rank 0 runs the acquisition exactly as one process does (:class:`lscem.session.Session`:
devices, the crash-safe recording of every slice, the growing volume, the overview);
only its accumulator is replaced by an :class:`MPIAccumulator`, which spreads the
compositing over the ranks::

    rank 0: Session capture thread -> Recording (fsync) -> Volume.append  (whole volume)
            Session render thread  -> MPIAccumulator.update()
                 | new slices k0..k1-1: each rank is sent the ones inside its slab
                 v   (slab_bounds(nz_total, P): neighbours share a slice, which goes to both)
    every rank: Volume.growing(slab, z_offset=z0, global_nz=nz_total) += its slices
                SlabAccumulator.update()  -> this slab's partial accumulative image
                composite(op by mode, order = visibility_order)  -> rank 0
    rank 0: finish(mode, composited) -> the live image (AccumUpdate, as Accumulator's)

The protocol is lockstep: rank 0 sends every rank one command per update (``init`` at
the first, ``slices``, ``view``, ``failed``, ``end``), then every rank composites and
sends rank 0 its timings. Slab ``r`` takes the samples with z in ``(z0, z1]`` (the first
``[0, z1]``), exactly as :class:`lscem.cluster.MPIRenderer` does, and each rank
accumulates its slab as :class:`lscem.Accumulator` accumulates the whole volume (the
newest cell only, continuing the previous partial image), so the composited image after
slices ``0..k`` equals the single-process accumulative image after the same slices up
to float rounding. A rank whose slab holds no cell yet contributes the operator's empty
image. Shaded (``shading=``): each rank also holds one ghost slice either side of its
slab (sent to it like its own) and composites only ``(z0, z1]``, lagging one slice as
the single process does (lscem.accumulate, ``z_limits``). Data-dependent defaults (nearest's threshold, alpha's transfer function) are
resolved on rank 0 from the slices present at the first update, as the single process
does, and sent to every rank.

Several channels (``lscem acquire --mpi --channels``, :class:`MPIChannelAccumulator`,
a Session's ``channel_accumulator_factory``): each rank holds its slab of every channel
(one growing Volume and one accumulator per channel), rank 0 sends each rank its
slices of every channel ``(k, C, H, W)``, and each update's C partial images travel side
by side through one binary swap (:func:`lscem.cluster.stack_partials`); rank 0 splits
the composite, finishes every channel and blends them as
:class:`lscem.multichannel.ChannelAccumulator` does. Alpha with several channels: each
rank one growing ChannelVolume of its slab and one accumulator (the channels merged per
sample), one RGBA partial per update through the alpha swap.

Alpha with early ray termination: a slab behind an opaque one renders on, so the image
may differ from one process's by up to ``1 - ert`` (0.002 by default); ``ert > 1``
makes it exact (as for :mod:`lscem.cluster.render`).

Failures: every exchange has a deadline (``timeout`` s, the cluster's mechanism). On
rank 0 a peer that is silent raises :class:`lscem.cluster.ClusterError` inside the
update: the Session reports it as its ``render_error`` and *keeps capturing and
recording* every slice; rank 0 then tells the other ranks (``failed``), writes all its
outputs, and ends the job with ``MPI_Abort`` (a hung rank would block
``MPI_Finalize``), so ``mpiexec`` exits non-zero. A rank's own error while rendering
(e.g. an OpenCL failure) is sent to rank 0 with its timings and reported the same way,
without a hang. A rank that waits for rank 0 longer than ``idle_timeout`` s (rank 0
hung) aborts the job. A rank that dies makes ``mpiexec`` end the job at once (MPICH's
default); the recording on rank 0 holds every slice completed before that (crash-safe).
"""

from __future__ import annotations

import os
import sys
import threading
import time
import traceback

import numpy as np

from ..accumulate import Accumulator, AccumUpdate
from ..render import ERT_DEFAULT, RenderError, finish
from ..view import View, ray_geometry
from ..volume import ChannelVolume, Volume
from .compositing import ClusterError, abort_job, composite, empty_image
from .decompose import slab_bounds, visibility_order
from .render import (OPERATOR_FOR_MODE, _Messenger, channel_path, stack_partials,
                     unstack_partials)

__all__ = ["SlabAccumulator", "MPIAccumulator", "MPIChannelAccumulator", "OnlineRoot", "serve", "online_bounds",
           "DEFAULT_IDLE_TIMEOUT"]

#: MPI tags of this module (compositing uses 7300..7363, lscem.cluster.render 7400..).
_TAG_CMD, _TAG_STATS, _TAG_AGREE = 7500, 7501, 7502

#: Seconds a rank waits for rank 0's next command before it gives up (rank 0 hung).
DEFAULT_IDLE_TIMEOUT = 600.0


def shading_of(acc) -> bool:
    return acc._kw.get("shading") is not None


def online_bounds(nz_total: int, size: int) -> list[tuple[int, int]]:
    """Slabs of an acquisition of `nz_total` slices over `size` ranks:
    ``slab_bounds(nz_total, size)``, or, with fewer cells than ranks, one cell each for
    the first ``nz_total - 1`` ranks (the others hold nothing and composite empty)."""
    nz_total = max(2, int(nz_total))
    return slab_bounds(nz_total, min(int(size), nz_total - 1))


# --------------------------------------------------------------------------- one slab


#: An :class:`lscem.Accumulator` on one rank's slab: a growing :class:`Volume` with
#: ``z_offset = z0 > 0`` takes the samples with global z in ``(z0, z0 + nz - 1]`` (the
#: lower bound open, as a slab of :class:`lscem.cluster.MPIRenderer`) and renders nothing
#: until it holds a cell.  The Accumulator handles slabs itself; the name stays for
#: readers of this module.
SlabAccumulator = Accumulator


class _Slab:
    """One rank's share of an online accumulation (rank 0 and the workers alike).

    With C channels (``spec["n_channels"]``, default 1) the rank holds its slab of every
    channel -- one growing Volume and one accumulator per channel -- and its partial
    image is the C channels' partial images side by side
    (:func:`lscem.cluster.stack_partials`, ``(H, C*W, 4)``), so one binary swap carries
    all of them.  One channel: exactly the one-channel path (its partial alone)."""

    def __init__(self, renderer, spec: dict, rank: int, size: int):
        self.spec, self.rank, self.size = spec, rank, size
        self.mode = spec["mode"]
        self.op = OPERATOR_FOR_MODE[self.mode]
        self.bounds = [tuple(b) for b in spec["bounds"]]
        self.nz_total = int(spec["nz_total"])
        self.shape_yx = tuple(spec["shape_yx"])
        self.spacing = tuple(spec["spacing"])
        self.n_channels = int(spec.get("n_channels", 1))
        #: per-channel mode parameters (nearest's thresholds, alpha's transfer function)
        chan_kw = spec.get("channel_kw") or [{}] * self.n_channels
        self.z_range = self.bounds[rank] if rank < len(self.bounds) else None
        self.volume = self.acc = None
        self.volumes: list = []
        self.accs: list = []
        self.channel_ms = [0.0] * self.n_channels
        # shaded: each slab also holds one ghost slice either side (its gradients read
        # them) and composites only its own samples, (z0, z1]
        self.shaded = spec["kw"].get("shading") is not None
        #: alpha with several channels: one interleaved ChannelVolume and one
        #: accumulator for all channels (one launch, merged per sample, one RGBA partial)
        self.merged = self.mode == "alpha" and self.n_channels > 1
        if self.z_range is not None and self.merged:
            z0, z1 = self.z_range
            g0, g1 = self._held(rank)
            try:
                vol = ChannelVolume.growing(self.shape_yx, g1 - g0 + 1, np.dtype(spec["dtype"]),
                                            self.spacing, channels=self.n_channels,
                                            z_offset=g0, global_nz=self.nz_total)
                self.volumes.append(vol)
                self.accs.append(SlabAccumulator(
                    renderer, vol, spec["view"], self.mode,
                    z_limits=(z0, z1) if self.shaded else None,
                    tf=[c.get("tf") for c in chan_kw], colours=spec["colours"],
                    **{k: v for k, v in spec["kw"].items() if k != "tf"}))
            except BaseException:
                self.close()
                raise
            self.volume, self.acc = self.volumes[0], self.accs[0]
        elif self.z_range is not None:
            z0, z1 = self.z_range
            g0, g1 = self._held(rank)
            try:
                for c in range(self.n_channels):
                    vol = Volume.growing(self.shape_yx, g1 - g0 + 1, np.dtype(spec["dtype"]),
                                         self.spacing, z_offset=g0, global_nz=self.nz_total)
                    self.volumes.append(vol)
                    self.accs.append(SlabAccumulator(
                        renderer, vol, spec["view"], self.mode,
                        z_limits=(z0, z1) if self.shaded else None,
                        **{**spec["kw"], **chan_kw[c]}))
            except BaseException:
                self.close()
                raise
            self.volume, self.acc = self.volumes[0], self.accs[0]
        self._set_view_only(spec["view"])

    def _set_view_only(self, view: View) -> None:
        self.view = view
        g = ray_geometry(view, (self.nz_total,) + self.shape_yx, self.spacing)
        # ranks without a slab sort behind (their images are empty: any place is right)
        last = self.nz_total - 1
        allb = self.bounds + [(last, last)] * (self.size - len(self.bounds))
        if g.perspective and g.z_order == 0:
            raise RenderError("online MPI compositing of a perspective view needs the eye "
                              "above the first slice or below the last")
        self.order = visibility_order(allb, float(g.z_order))
        w, h = view.size
        self.empty = empty_image((h, (1 if self.merged else self.n_channels) * w, 4), self.op)
        self._partial = self.empty

    @property
    def partial(self) -> np.ndarray:
        return self._partial

    def _held(self, rank: int) -> tuple[int, int]:
        """Slices `rank` holds: its slab, and shaded one ghost slice either side."""
        z0, z1 = self.bounds[rank]
        if not self.shaded:
            return z0, z1
        return max(z0 - 1, 0), min(z1 + 1, self.nz_total - 1)

    def _keep(self, ups: list) -> None:
        if not self.acc.has_image:
            self._partial = self.empty
        elif len(ups) == 1:
            self._partial = ups[0].partial
        else:
            # every channel's partial side by side: one swap for all channels
            self._partial = stack_partials([u.partial for u in ups])

    def absorb(self, first: int | None, data) -> float:
        """Append this rank's slices ``first ..`` (``data``: ``(k, H, W)``, with several
        channels ``(k, C, H, W)``; or None) and update; returns the kernel milliseconds
        (all channels)."""
        self.channel_ms = [0.0] * self.n_channels
        if data is None or self.acc is None:
            return 0.0
        if first != self.volume.z_offset + self.volume.nz:
            raise RenderError(f"rank {self.rank}: got slice {first}, expected "
                              f"{self.volume.z_offset + self.volume.nz}")
        data = np.asarray(data)
        planes = data[:, None] if self.n_channels == 1 and data.ndim == 3 else data
        if planes.ndim != 4 or planes.shape[1] != self.n_channels:
            raise RenderError(f"rank {self.rank}: got slices of shape {data.shape} for "
                              f"{self.n_channels} channel(s)")
        for s in planes:
            if self.merged:
                self.volume.append(s)               # every channel of the slice at once
            else:
                for vol, plane in zip(self.volumes, s):
                    vol.append(plane)
        return self._did([a.update() for a in self.accs])

    def _did(self, ups: list) -> float:
        self._keep(ups)
        if self.merged:
            # one launch for all channels: each its share, as split_frame gives it
            self.channel_ms = [float(ups[0].kernel_ms) / self.n_channels] * self.n_channels
        else:
            self.channel_ms = [float(u.kernel_ms) for u in ups]
        return float(sum(self.channel_ms))

    def set_view(self, view: View) -> float:
        self._set_view_only(view)
        self.channel_ms = [0.0] * self.n_channels
        if self.acc is None:
            return 0.0
        return self._did([a.set_view(view) for a in self.accs])

    def owned(self, k0: int, k1: int, rank: int):
        """(first, last) of slices k0..k1-1 inside `rank`'s slab, or None."""
        if rank >= len(self.bounds):
            return None
        z0, z1 = self._held(rank)
        lo, hi = max(k0, z0), min(k1 - 1, z1)
        return (lo, hi) if lo <= hi else None

    def close(self) -> None:
        for a in self.accs:
            a.close()


def _step(comm, slab: _Slab, timeout, work) -> tuple:
    """Run `work` (this rank's part: returns kernel ms), composite, and return
    ``(composited or None, stats dict)``; an error in `work` is caught and reported in
    the stats (the rank composites its last image so nobody waits)."""
    t0 = time.perf_counter()
    err = None
    kernel_ms = 0.0
    try:
        kernel_ms = work()
    except Exception as exc:  # noqa: BLE001 - reported to rank 0
        err = f"rank {comm.Get_rank()}: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
        traceback.print_exc()
    t1 = time.perf_counter()
    result, cst = composite(comm, slab.partial, slab.op, order=slab.order, root=0,
                            timeout=timeout, abort=False, return_stats=True)
    t2 = time.perf_counter()
    stats = {"rank": comm.Get_rank(), "slab": list(slab.z_range) if slab.z_range else None,
             "slices_held": slab.volume.nz if slab.volume is not None else 0,
             "kernel_ms": kernel_ms, "channel_kernel_ms": list(slab.channel_ms),
             "work_ms": (t1 - t0) * 1e3,
             "composite_ms": (t2 - t1) * 1e3, "composite_wait_ms": cst.seconds_wait * 1e3,
             "composite_compute_ms": cst.seconds_compute * 1e3, "role": cst.role,
             "bytes_sent": cst.bytes_sent, "bytes_received": cst.bytes_received,
             "gather_bytes_sent": cst.gather_bytes_sent,
             "gather_bytes_received": cst.gather_bytes_received, "error": err}
    return result, stats


# --------------------------------------------------------------------------- rank 0


class OnlineRoot:
    """Rank 0's end of online rendering over MPI; the other ranks run :func:`serve`.

    Parameters
    ----------
    mr : lscem.cluster.MPIRenderer
        Gives the communicator, the deadline (``mr.timeout``) and rank 0's renderer.

    :meth:`accumulator` has the signature of :class:`lscem.Accumulator` (and of a
    :class:`lscem.session.Session` ``accumulator_factory``); :meth:`end` releases the
    other ranks (collective end of the job). :attr:`log` holds one record per update.
    """

    def __init__(self, mr):
        self.mr = mr
        self.comm = mr.comm
        self.size = mr.size
        if mr.rank != 0:
            raise ValueError("OnlineRoot runs on rank 0; the other ranks run serve()")
        self.msg = _Messenger(self.comm, mr.timeout, abort=False)
        self.log: list[dict] = []
        self.failed: str | None = None      # a ClusterError: the job must be aborted
        self.error: str | None = None       # any failure of the distributed rendering
        self.bounds: list | None = None
        self.spec: dict | None = None
        self._current = None
        self._ended = False
        self._lock = threading.Lock()

    @property
    def timeout(self):
        return self.mr.timeout

    def accumulator(self, renderer, volume: Volume, view: View, mode: str = "mip", *,
                    threshold: float | None = None, tf=None,
                    ert: float = ERT_DEFAULT, shading=None) -> "MPIAccumulator":
        """An accumulator over `volume` (rank 0's growing volume of the whole
        acquisition) whose compositing runs on every rank. A new one replaces the
        previous one on every rank at its first update."""
        acc = MPIAccumulator(self, renderer, volume, view, mode, threshold=threshold, tf=tf,
                             ert=ert, shading=shading)
        return acc

    def channel_accumulator(self, renderer, volumes, view: View, mode: str = "mip",
                            settings=None, *, ert: float = ERT_DEFAULT,
                            shading=None) -> "MPIChannelAccumulator":
        """An accumulator of C channels (`volumes`: rank 0's growing volume of each
        channel, in ``settings`` order) whose compositing runs on every rank: the
        signature of :class:`lscem.multichannel.ChannelAccumulator` (a
        :class:`lscem.session.Session` ``channel_accumulator_factory``)."""
        return MPIChannelAccumulator(self, renderer, volumes, view, mode, settings, ert=ert,
                                     shading=shading)

    # messages ----------------------------------------------------------------
    def _send_all(self, objs: dict, phase: str) -> int:
        """Send ``objs[rank]`` to each other rank; wait; return the bytes sent."""
        pend, bufs, nbytes = [], [], 0
        for r, obj in objs.items():
            item, buf = self.msg.isend_obj(obj, r, _TAG_CMD)
            pend.append(item)
            bufs.append(buf)
            nbytes += buf.nbytes
        self.msg.wait(pend, phase)
        return nbytes

    def _fail(self, exc: BaseException, cluster: bool) -> None:
        text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        self.error = self.error or text
        if cluster:
            self.failed = self.failed or text
        # tell the others to stand by for the end (no waiting: a hung rank never reads)
        self._fire({"cmd": "failed", "message": text})

    def _fire(self, obj) -> None:
        keep = getattr(self, "_fired", [])
        for r in range(1, self.size):
            try:
                keep.append(self.msg.isend_obj(obj, r, _TAG_CMD))
            except Exception:  # noqa: BLE001 - best effort
                pass
        self._fired = keep

    def end(self, status: int = 0) -> int:
        """Release the other ranks with exit status `status`. After a
        :class:`ClusterError` (a peer hung or died) there is no clean end: this prints
        the reason and calls ``MPI_Abort`` (``mpiexec`` exits non-zero)."""
        if self._ended:
            return status
        self._ended = True
        if self.failed is not None:
            self._fire({"cmd": "end", "status": status or 1, "abort": True})
            print(f"lscem: error: the MPI job is aborted after a compositing failure "
                  f"({self.failed}); the recording and outputs on rank 0 are complete",
                  file=sys.stderr, flush=True)
            time.sleep(0.2)  # let the healthy ranks read 'end'
            abort_job(self.comm, status or 1)
            os._exit(status or 1)
        try:
            self._send_all({r: {"cmd": "end", "status": int(status)}
                            for r in range(1, self.size)}, "the end of the session")
        except ClusterError as exc:
            print(f"lscem: error: {exc}; calling MPI_Abort", file=sys.stderr, flush=True)
            abort_job(self.comm, status or 1)
            os._exit(status or 1)
        return status

    def report(self) -> dict:
        """The ``mpi`` section of the session report."""
        per_slice = []
        for i, u in enumerate(self.log):
            for k in u["slices"]:
                per_slice.append({"index": k, "update": i, "kind": u["kind"],
                                  "kernel_ms": u["kernel_ms"],
                                  "composite_ms": u["composite_ms"],
                                  "composite_bytes": u["composite_bytes"],
                                  "slice_bytes": u["send_bytes"], "wall_ms": u["wall_ms"]})
        mr = self.mr
        return {"mpi": {
            "ranks": self.size, "bounds": self.bounds, "threads_per_rank": mr.threads,
            "timeout_s": self.timeout, "operator": self.spec and OPERATOR_FOR_MODE[self.spec["mode"]],
            "order": self.log[-1]["order"] if self.log else None,
            "updates": len(self.log), "per_slice": per_slice, "log": self.log,
            # several channels: every update's C partial images in one swap
            "channels": self.spec and int(self.spec.get("n_channels", 1)),
            "channel_path": self.spec and self.spec.get("path"),
            "error": self.error, "aborted": self.failed is not None,
        }}


class MPIAccumulator:
    """Rank 0's accumulator whose compositing runs on every rank (see the module
    docstring); the interface of :class:`lscem.Accumulator` (``update``,
    ``set_view``, ``display``, ``close``, ``exact``, ``nz_done``)."""

    def __init__(self, root: OnlineRoot, renderer, volume: Volume, view: View, mode: str, *,
                 threshold=None, tf=None, ert: float = ERT_DEFAULT, shading=None):
        if mode not in OPERATOR_FOR_MODE:
            raise RenderError(f"unknown mode {mode!r}; choose from {', '.join(OPERATOR_FOR_MODE)}")
        self.root, self.renderer, self.volume = root, renderer, volume
        self.view, self.mode = view, mode
        self._kw = {"threshold": threshold, "tf": tf, "ert": ert, "shading": shading}
        self.slab: _Slab | None = None
        self.nz_done = 0
        self.updates = 0
        self._lock = threading.Lock()
        self._blank_display()

    def _blank_display(self) -> None:
        """What :meth:`display` shows before the first update (in the current view)."""
        w, h = self.view.size
        empty = np.zeros((h, w), np.float32) if self.mode != "alpha" \
            else np.zeros((h, w, 4), np.float32)
        self._display = (empty, 0)
        self._partial = np.zeros((h, w, 4), np.float32)

    @property
    def exact(self) -> bool:
        g = ray_geometry(self.view, (max(self.volume.global_nz, 2),) + self.volume.shape[1:],
                         self.volume.spacing)
        return g.z_order != 0

    def _check(self) -> None:
        if self.slab is not None and self.root._current is not self:
            raise RenderError("this MPIAccumulator was replaced by a newer one")
        if self.root.error is not None:
            raise ClusterError(f"the MPI rendering failed earlier: {self.root.error}")
        if self.root._ended:
            raise ClusterError("the MPI session has ended")

    def _kw_resolved(self) -> dict:
        kw = dict(self._kw)
        if self.mode == "nearest" and kw["threshold"] is None:
            kw["threshold"] = float(self.renderer.default_threshold(self.volume))
        if self.mode == "alpha" and kw["tf"] is None:
            kw["tf"] = self.renderer.default_tf(self.volume)
        if self.mode != "nearest":
            kw.pop("threshold")
        if self.mode != "alpha":
            kw.pop("tf")
            kw.pop("ert")
        self._kw = {**self._kw, **kw}
        return kw

    def _init_spec(self) -> dict:
        vol = self.volume
        nz_total = max(2, int(vol.global_nz))
        bounds = online_bounds(nz_total, self.root.size)
        return {"nz_total": nz_total, "shape_yx": list(vol.shape[1:]), "dtype": vol.dtype.str,
                "spacing": list(vol.spacing), "view": self.view, "mode": self.mode,
                "kw": self._kw_resolved(), "bounds": bounds}

    def update(self) -> AccumUpdate:
        """Composite every slice appended since the last update, over all ranks."""
        with self._lock:
            nz = self.volume.nz
            if nz == self.nz_done or nz == 0:
                return self._unchanged()
            self._check()
            k0, k1 = self.nz_done, nz
            new = self._new_slices(k0, k1)
            return self._exchange("update", list(range(k0, k1)), k1,
                                  lambda s, r: self._slices_cmd(s, r, k0, k1, new),
                                  lambda s: s.absorb(*self._own(s, 0, k0, k1, new)))

    def set_view(self, view: View) -> AccumUpdate:
        """Change the view on every rank: each re-renders its slab so far once."""
        with self._lock:
            self.view = view
            if self.slab is None or self.volume.nz == 0:
                if self.slab is None:
                    self._blank_display()
                if self.volume.nz == 0:
                    return self._unchanged(full=True)
            self._check()
            nz = self.nz_done
            if nz == 0:
                return self._unchanged(full=True)
            return self._exchange("view", list(range(nz)), nz,
                                  lambda s, r: {"cmd": "view", "view": view},
                                  lambda s: s.set_view(view))

    def _new_slices(self, k0: int, k1: int) -> np.ndarray:
        """Slices ``k0 .. k1-1`` as they travel: ``(k, H, W)``."""
        return np.ascontiguousarray(self.volume.data[k0:k1])

    def _own(self, slab: _Slab, rank: int, k0: int, k1: int, new: np.ndarray):
        own = slab.owned(k0, k1, rank)
        if own is None:
            return None, None
        lo, hi = own
        return lo, np.ascontiguousarray(new[lo - k0:hi - k0 + 1])

    def _slices_cmd(self, slab, rank, k0, k1, new) -> dict:
        first, data = self._own(slab, rank, k0, k1, new)
        return {"cmd": "slices", "k0": k0, "k1": k1, "first": first, "data": data}

    def _unchanged(self, full: bool = False) -> AccumUpdate:
        return AccumUpdate(slices=[], kernel_ms=0.0, image=self._display[0],
                           partial=self._partial, nz=self.nz_done, full_render=full,
                           depth=finish(self.mode, self._partial, shaded=shading_of(self))[1])

    def _exchange(self, kind, slices, nz, command, local) -> AccumUpdate:
        root = self.root
        t0 = time.perf_counter()
        try:
            with root._lock:
                first_use = self.slab is None or root._current is not self
                if first_use:
                    spec = self._init_spec()
                    if self.slab is not None:
                        self.slab.close()
                    self.slab = _Slab(self.renderer, spec, 0, root.size)
                    root._current, root.spec, root.bounds = self, spec, spec["bounds"]
                slab = self.slab
                objs = {}
                for r in range(1, root.size):
                    cmd = command(slab, r)
                    objs[r] = [{"cmd": "init", "spec": slab.spec}, cmd] if first_use else [cmd]
                send_bytes = 0
                if root.size > 1:
                    # one message per rank: the init (first time) and the command
                    send_bytes = root._send_all({r: {"cmd": "batch", "items": v}
                                                 for r, v in objs.items()},
                                                f"sending the {kind} of slices "
                                                f"{slices[0]}..{slices[-1]}")
                t1 = time.perf_counter()
                composited, mine = _step(root.comm, slab, root.timeout, lambda: local(slab))
                ranks = root.msg.to_root(mine, 0, _TAG_STATS, f"the statistics of the {kind}")
        except ClusterError as exc:
            root._fail(exc, cluster=True)
            raise
        errors = [r["error"] for r in ranks if r["error"]]
        if errors:
            exc = RenderError("; ".join(errors))
            root._fail(exc, cluster=False)
            raise exc
        kernel_ms = max(r["kernel_ms"] for r in ranks)
        self.nz_done = nz
        self.updates += 1
        result = self._finish(kind, slices, nz, composited, ranks, kernel_ms)
        wall = (time.perf_counter() - t0) * 1e3
        root.log.append({
            "kind": kind, "slices": slices, "nz": nz, "wall_ms": wall,
            "send_ms": (t1 - t0) * 1e3, "send_bytes": send_bytes, "kernel_ms": kernel_ms,
            "composite_ms": max(r["composite_ms"] for r in ranks),
            "composite_bytes": sum(r["bytes_sent"] + r["gather_bytes_sent"] for r in ranks),
            "order": slab.order, "ranks": ranks})
        return result

    def _finish(self, kind, slices, nz, composited, ranks, kernel_ms) -> AccumUpdate:
        """The live image of the composited partial (rank 0)."""
        image, depth = finish(self.mode, composited, shaded=shading_of(self))
        self._partial = composited
        self._display = (image, nz)
        return AccumUpdate(slices=slices, kernel_ms=kernel_ms, image=image, partial=composited,
                           nz=nz, full_render=kind == "view" or not self.exact, depth=depth)

    def display(self) -> tuple[np.ndarray, int]:
        """The latest composited image and its slice count; never waits."""
        return self._display

    def close(self) -> None:
        if self.slab is not None:
            self.slab.close()


class MPIChannelAccumulator(MPIAccumulator):
    """Rank 0's accumulator of C channels whose compositing runs on every rank: the
    interface of :class:`lscem.multichannel.ChannelAccumulator` (``update`` and
    ``set_view`` return a :class:`lscem.multichannel.ChannelUpdate`; ``display``,
    ``settings``, ``close``, ``exact``, ``nz_done``), so a :class:`lscem.session.Session`
    with ``channels`` uses it in its place.

    Every rank holds its slab of every channel and accumulates each channel as one
    process does; the C partial images of an update travel side by side through one
    binary swap (:func:`lscem.cluster.stack_partials`); rank 0 splits the composite
    (:func:`lscem.cluster.unstack_partials`), finishes each channel and blends them with
    :func:`lscem.colour.composite` and the settings a single-process ChannelAccumulator
    resolves (the windows given -- ``lscem acquire`` fixes them at the full scale before
    the data arrive --, else each channel's default from the slices present at the first
    update; nearest's thresholds given, else each channel's Otsu threshold then).

    What travels per rank is :attr:`n_images` partial images: C in the grey modes (one
    accumulator, one launch per channel: :data:`lscem.cluster.render.CHANNEL_PATH`).
    Alpha with several channels: each rank holds its slab of every channel interleaved
    in one growing :class:`lscem.volume.ChannelVolume` with one accumulator (one launch,
    every channel through its own transfer function and colour, merged per sample), so
    its slab gives *one* premultiplied RGBA partial, ``n_images == 1``, composited by the
    ordinary ``over`` swap and finished as one image; every channel's update holds it
    (:data:`lscem.cluster.render.ALPHA_CHANNEL_PATH`), as one process's
    ChannelAccumulator gives it.
    """

    def __init__(self, root: OnlineRoot, renderer, volumes, view: View, mode: str,
                 settings=None, *, ert: float = ERT_DEFAULT, shading=None):
        from ..channels import ChannelSettings
        from ..multichannel import channel_volumes, check_mode

        vols = channel_volumes(volumes)
        check_mode(mode, len(vols))
        if settings is None:
            settings = ChannelSettings.build(range(len(vols)))
        if len(settings) != len(vols):
            raise RenderError(f"{len(settings)} channel setting(s) for {len(vols)} volume(s)")
        super().__init__(root, renderer, vols[0], view, mode, ert=ert, shading=shading)
        self.volumes = vols
        self._settings = settings
        self._resolved = None
        self._channel_kw: list[dict] | None = None
        self._blank_display()

    # ------------------------------------------------------------------ state
    @property
    def n_channels(self) -> int:
        return len(self.volumes)

    @property
    def n_images(self) -> int:
        """Partial images per rank and update: one per channel (grey modes), one merged
        RGBA image (alpha with several channels)."""
        return 1 if self.mode == "alpha" and self.n_channels > 1 else self.n_channels

    @property
    def path(self) -> str:
        return channel_path(self.mode, self.n_channels)

    @property
    def settings(self):
        """The settings in use: windows filled in, nearest's thresholds once resolved."""
        return self._resolved if self._resolved is not None else self._settings

    def _blank_display(self) -> None:
        w, h = self.view.size
        self._display = (np.zeros((h, w, 3), np.float32), 0)
        self._partial = np.zeros((h, self.n_images * w, 4), np.float32) \
            if hasattr(self, "volumes") else np.zeros((h, w, 4), np.float32)
        self._last = None

    # ------------------------------------------------------------------ the spec
    def _kw_resolved(self) -> dict:
        """The common mode parameters; each channel's own (nearest's threshold, alpha's
        transfer function) resolved on rank 0 from the slices present, as each channel's
        :class:`lscem.Accumulator` resolves them in one process."""
        from ..multichannel import resolve_settings

        kw = {k: v for k, v in self._kw.items() if k in ("ert", "shading")}
        if self.mode != "alpha":
            kw.pop("ert")
        chan = []
        for s, vol in zip(self._settings, self.volumes):
            c: dict = {}
            if self.mode == "nearest":
                c["threshold"] = (float(s.threshold) if s.threshold is not None
                                  else float(self.renderer.default_threshold(vol)))
            if self.mode == "alpha":
                c["tf"] = s.tf if s.tf is not None else self.renderer.default_tf(
                    vol, "grey" if len(self.volumes) > 1 else "hot")
            chan.append(c)
        self._channel_kw = chan
        ths = [c["threshold"] for c in chan] if self.mode == "nearest" else None
        self._resolved = resolve_settings(self._settings, self.volumes, self.mode, ths)
        return kw

    def _init_spec(self) -> dict:
        spec = super()._init_spec()
        spec.update(n_channels=self.n_channels, channel_kw=self._channel_kw,
                    path=self.path, colours=np.asarray(self.settings.colours).tolist())
        return spec

    def _new_slices(self, k0: int, k1: int) -> np.ndarray:
        """Slices ``k0 .. k1-1`` of every channel as they travel: ``(k, C, H, W)``."""
        return np.ascontiguousarray(np.stack([v.data[k0:k1] for v in self.volumes], axis=1))

    # ------------------------------------------------------------------ results
    def _finish(self, kind, slices, nz, composited, ranks, kernel_ms):
        from ..colour import composite as blend
        from ..multichannel import ChannelUpdate

        parts = unstack_partials(composited, self.n_images)
        full = kind == "view" or not self.exact
        ups = []
        for c in range(self.n_channels):
            # alpha with several channels: every channel's update holds the merged image
            part = parts[c if self.n_images > 1 else 0]
            image, depth = finish(self.mode, part, shaded=shading_of(self))
            ms = max(r["channel_kernel_ms"][c] for r in ranks)
            ups.append(AccumUpdate(slices=slices, kernel_ms=ms, image=image, partial=part,
                                   nz=nz, full_render=full, depth=depth))
        images = [u.image for u in ups]
        rgb, rgb8 = blend(self.mode, images[0] if self.mode == "alpha" else np.stack(images),
                          self.settings)
        self._partial = composited
        self._display = (rgb, nz)
        self._last = ups
        return ChannelUpdate(updates=ups, image=rgb, rgb8=rgb8, slices=slices,
                             kernel_ms=kernel_ms, nz=nz, full_render=full)

    def _unchanged(self, full: bool = False):
        from ..colour import to_rgb8
        from ..multichannel import ChannelUpdate

        rgb = self._display[0]
        ups = self._last or []
        return ChannelUpdate(updates=list(ups), image=rgb, rgb8=to_rgb8(rgb), slices=[],
                             kernel_ms=0.0, nz=self.nz_done, full_render=full)


# --------------------------------------------------------------------------- workers


def serve(mr, *, idle_timeout: float | None = DEFAULT_IDLE_TIMEOUT) -> int:
    """The loop of every rank but 0: follow rank 0's commands until ``end``; return the
    exit status rank 0 sends. Waits at most `idle_timeout` s for each command (then
    aborts the job: rank 0 is hung); after a failure it waits for the end unbounded
    (rank 0 aborts the job when it is done)."""
    comm, rank = mr.comm, mr.rank
    msg = _Messenger(comm, mr.timeout, abort=False)
    slab: _Slab | None = None
    failed: str | None = None
    local_failure = False
    try:
        while True:
            factor = 1.0
            if failed is not None or idle_timeout is None or mr.timeout is None:
                msg.timeout = None
            else:
                msg.timeout = mr.timeout
                factor = max(1.0, idle_timeout / mr.timeout)
            try:
                got = msg.recv_objs([0], _TAG_CMD, "waiting for rank 0's next command",
                                    factor=factor)[0]
            except ClusterError as exc:
                print(f"lscem.cluster.ClusterError: {exc} (rank 0 hung?); calling MPI_Abort",
                      file=sys.stderr, flush=True)
                abort_job(comm, 1)
                os._exit(1)
            items = got["items"] if got["cmd"] == "batch" else [got]
            for cmd in items:
                kind = cmd["cmd"]
                if kind == "end":
                    status = int(cmd.get("status", 0))
                    if cmd.get("abort") or local_failure:
                        # a peer is hung: MPI_Finalize would wait for it forever
                        abort_job(comm, status or 1)
                        os._exit(status or 1)
                    return status
                if failed is not None:
                    continue
                if kind == "failed":
                    failed = cmd.get("message", "failed")
                    continue
                try:
                    if kind == "init":
                        if slab is not None:
                            slab.close()
                        slab = _Slab(mr.renderer, cmd["spec"], rank, mr.size)
                    elif kind == "slices":
                        _, st = _step(comm, slab, mr.timeout,
                                      lambda: slab.absorb(cmd["first"], cmd["data"]))
                        msg.timeout = mr.timeout
                        msg.to_root(st, 0, _TAG_STATS, "the statistics")
                    elif kind == "view":
                        _, st = _step(comm, slab, mr.timeout,
                                      lambda: slab.set_view(cmd["view"]))
                        msg.timeout = mr.timeout
                        msg.to_root(st, 0, _TAG_STATS, "the statistics")
                except ClusterError as exc:
                    print(f"lscem.cluster.ClusterError: {exc}", file=sys.stderr, flush=True)
                    failed = str(exc)
                    local_failure = True
    finally:
        if slab is not None:
            slab.close()


def _warm_up(renderer, mode: str, dtype) -> None:
    """Build the kernels before the first slice (as the Session does on rank 0)."""
    try:
        renderer.render(Volume(np.zeros((2, 2, 2), dtype), (1.0, 1.0, 1.0)), View(size=(2, 2)),
                        mode)
    except Exception:  # noqa: BLE001 - real problems show on the real render
        pass
