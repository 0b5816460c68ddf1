"""Sort-last parallel rendering over MPI: one z slab per rank, binary-swap compositing.

>>> from mpi4py import MPI                                   # under mpiexec -n P
>>> import lscem
>>> from lscem.cluster.render import MPIRenderer, SlabSource
>>> mr = MPIRenderer(MPI.COMM_WORLD)                         # one OpenCL device per rank
>>> dv = mr.distribute(SlabSource.phantom((40, 512, 512)), spacing=(3.0, 0.5, 0.5))
>>> f = mr.render(dv, lscem.View(rotate=(30, 20, 0), size=(512, 512)), "mip")
>>> f.image          # on the root (rank 0): the image a single-process render gives
>>> f.image is None  # on every other rank
True

Data flow of one frame on ``p`` ranks::

    stack (nz slices) --slab_bounds--> rank r holds slices z0..z1 (neighbours share z1)
      |   each rank reads its own slab (SlabSource: .npy memory map, phantom slices,
      |   an array every rank has, a callback) or the root reads all and sends the slabs
      v
    Volume(part, spacing, z_offset=z0, global_nz=nz)   (samples z in (z0, z1]; z0 = 0: [0, z1])
      |   Renderer.render on this rank's device -> Frame.partial (H, W, 4), composite.h form
      v
    composite(comm, partial, op, order=visibility_order(bounds, dstep_z), timeout=...)
      |   mip->max, minip->min, average->sum, nearest->nearest, alpha->over
      v
    root: lscem.render.finish(mode, composited) -> image (+ depth: nearest, mip, minip)

Why there is no seam: the sample grid is global (:mod:`lscem.view`: sample ``n`` of a
ray lies at ``n * dt`` from a plane fixed by the whole volume), and a slab with
``z_offset > 0`` takes the samples with ``z`` in ``(z0, z1]`` (the lower bound open,
:file:`kernels/include/ray.h`), the first slab ``[0, z1]``. The slabs' z ranges
therefore partition ``[0, nz-1]``: every sample of the single-process render is taken
by exactly one rank, at the same position, interpolated from the same two slices (the
shared boundary slice is held by both neighbours). Each operator is associative, so
compositing the per-slab partial results in visibility order gives the single-process
partial up to float rounding (``over``, ``sum``) or exactly (the selections).
Parameters that depend on the whole volume (nearest's default Otsu threshold, alpha's
default percentile transfer function) are computed once on the root from the same
subsample :class:`lscem.Renderer` uses and sent to every rank.

Alpha with early ray termination: one process stops a ray at opacity ``ert``; a slab
behind cannot know that the slabs in front are already opaque and renders on, so the
composite differs from the single-process image by at most ``1 - ert`` (about 0.002
for the default; less than one 8-bit step). ``ert > 1`` gives the exact image.

Failure behaviour: every message this module exchanges is nonblocking and completed by
a polling loop against a deadline (``timeout`` seconds per exchange), as
:func:`lscem.cluster.composite` does; a rank that died or hangs makes the rank waiting
on it raise :class:`lscem.cluster.ClusterError` naming it and, by default, call
``comm.Abort(1)`` so that ``mpiexec`` ends the job with a non-zero status. The one
blocking collective (``Split_type``, at construction) is preceded by a deadline-bound
barrier. ``timeout`` must cover the imbalance of the ranks' reading and rendering times.
"""

from __future__ import annotations

import dataclasses
import os
import pickle
import socket
import sys
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from .compositing import DEFAULT_TIMEOUT, ClusterError, CompositeStats, abort_job, composite
from .decompose import slab_bounds, visibility_order

__all__ = [
    "OPERATOR_FOR_MODE",
    "DistributedVolume",
    "MPIChannelFrame",
    "MPIFrame",
    "MPIRenderer",
    "CHANNEL_PATH",
    "ALPHA_CHANNEL_PATH",
    "channel_path",
    "stack_partials",
    "unstack_partials",
    "SlabSource",
    "global_parameters",
    "render_mpi",
    "sample_step",
    "split_threads",
]

#: Compositing operator of each rendering mode.
OPERATOR_FOR_MODE = {"mip": "max", "minip": "min", "average": "sum", "nearest": "nearest",
                     "alpha": "over"}

#: MPI tags of this module's messages (composite() uses 7300..7363).
_TAG = 7400
_TAG_HEADER, _TAG_SLAB, _TAG_SUB, _TAG_PARAMS, _TAG_STATS, _TAG_INPUT = (
    _TAG + k for k in range(6))


def _collective(exc: BaseException) -> BaseException:
    """Mark an error that every rank raises alike (before any rank goes its own way), so
    that a caller may exit cleanly instead of aborting the job."""
    exc.lscem_collective = True
    return exc


# --------------------------------------------------------------------------- sources


class SlabSource:
    """Where each rank reads its own slab from.

    Parameters
    ----------
    shape : (int, int, int)
        Shape ``(nz, ny, nx)`` of the whole stack; the same on every rank.
    dtype : dtype
        uint8, uint16 or float32.
    read : callable
        ``read(z0, z1)`` returns slices ``z0 .. z1`` inclusive, ``(z1 - z0 + 1, ny, nx)``.
    description : dict, optional
        What the stack is (for records), e.g. ``{"input": "phantom"}``.
    """

    def __init__(self, shape, dtype, read: Callable[[int, int], np.ndarray],
                 description: dict | None = None):
        self.shape = tuple(int(n) for n in shape)
        if len(self.shape) != 3:
            raise ValueError(f"shape must be (nz, ny, nx), got {shape!r}")
        self.dtype = np.dtype(dtype)
        self._read = read
        self.description = dict(description or {})

    def read(self, z0: int, z1: int) -> np.ndarray:
        part = np.ascontiguousarray(self._read(z0, z1))
        want = (z1 - z0 + 1,) + self.shape[1:]
        if part.shape != want or part.dtype != self.dtype:
            raise ValueError(f"slab reader returned {part.shape} {part.dtype} for slices "
                             f"{z0}..{z1}; expected {want} {self.dtype}")
        return part

    @classmethod
    def from_array(cls, array, description: dict | None = None) -> "SlabSource":
        """An array (or memory map) that every rank holds; each rank copies its slab."""
        a = array
        if a.ndim == 2:
            a = a[None]
        if a.ndim == 3 and a.shape[0] == 1:  # a single plane: a slab one spacing thick
            a = np.concatenate([a, a])
        return cls(a.shape, a.dtype, lambda z0, z1: a[z0:z1 + 1], description)

    @classmethod
    def from_npy(cls, path, channel: int | None = None) -> "SlabSource":
        """A 3-D ``.npy`` file of a supported native dtype, memory-mapped: each rank
        reads only its own slices.  ``channel``: one channel of a 4-D ``(z, c, y, x)``
        file (the ``.npy`` convention of :func:`lscem.io.read_channels`); a 3-D file
        is channel 0.

        Raises
        ------
        ValueError
            If the file is not such an array (use the root-scatter path instead).
        """
        from ..volume import SUPPORTED_DTYPES

        mm = np.load(path, mmap_mode="r", allow_pickle=False)
        if channel is not None and isinstance(mm, np.ndarray) and mm.ndim == 4:
            nc = mm.shape[1]
            if not 0 <= int(channel) < nc:
                raise ValueError(f"{path}: channel {channel} out of range: the file has "
                                 f"{nc} channel(s) (0..{nc - 1})")
            full, c = mm, int(channel)
            shape = (mm.shape[0],) + mm.shape[2:]
            if shape[0] < 2 or full.dtype not in SUPPORTED_DTYPES or full.dtype.byteorder == ">":
                raise ValueError(f"{path}: not a (z, c, y, x) .npy array of a supported dtype "
                                 f"with 2 or more slices")
            return cls(shape, full.dtype, lambda z0, z1: full[z0:z1 + 1, c],
                       {"input": str(path), "reader": "npy-mmap"})
        if channel not in (None, 0):
            raise ValueError(f"{path}: channel {channel} out of range: the file has 1 "
                             f"channel(s) (0..0)")
        if not isinstance(mm, np.ndarray) or mm.ndim != 3 or mm.shape[0] < 2:
            raise ValueError(f"{path}: not a 3-D .npy array of 2 or more slices")
        if mm.dtype not in SUPPORTED_DTYPES or mm.dtype.byteorder == ">":
            raise ValueError(f"{path}: dtype {mm.dtype} needs conversion")
        return cls(mm.shape, mm.dtype, lambda z0, z1: mm[z0:z1 + 1],
                   {"input": str(path), "reader": "npy-mmap"})

    @classmethod
    def phantom(cls, shape, *, dtype=np.uint16, seed: int = 0) -> "SlabSource":
        """The built-in phantom; each rank generates only its own slices
        (:func:`lscem.phantom.phantom_slice`, bit-identical to the whole volume's)."""
        from ..phantom import phantom_slice

        shape = tuple(int(n) for n in shape)
        dt = np.dtype(dtype)

        def read(z0, z1):
            return np.stack([phantom_slice(k, shape, seed=seed, dtype=dt)
                             for k in range(z0, z1 + 1)])

        return cls(shape, dt, read, {"input": "phantom", "shape": list(shape), "dtype": str(dt)})


# --------------------------------------------------------------------------- messaging


class _Messenger:
    """Point-to-point messages with deadlines (MPI's blocking calls cannot time out)."""

    SPIN_S, SLEEP_MIN_S, SLEEP_MAX_S = 0.02, 5e-5, 2e-3

    def __init__(self, comm, timeout: float | None, abort: bool):
        self.comm, self.timeout, self.abort = comm, timeout, abort
        self.rank, self.size = comm.Get_rank(), comm.Get_size()

    def fail(self, msg: str):
        if not self.abort:
            raise ClusterError(msg)
        print(f"lscem.cluster.ClusterError: {msg}; calling MPI_Abort", file=sys.stderr, flush=True)
        abort_job(self.comm, 1)
        os._exit(1)  # Abort may return before the process manager ends this process

    def _deadline(self, factor: float = 1.0):
        return None if self.timeout is None else time.monotonic() + factor * self.timeout

    def _nap(self, start, nap):
        if time.monotonic() - start < self.SPIN_S:
            os.sched_yield()
            return nap
        time.sleep(nap)
        return min(2 * nap, self.SLEEP_MAX_S)

    def _expired(self, deadline, start, what):
        if deadline is not None and time.monotonic() > deadline:
            self.fail(f"rank {self.rank}: {what} within {time.monotonic() - start:.3g} s "
                      f"(timeout {self.timeout:g} s)")

    def wait(self, pending: list, phase: str, factor: float = 1.0) -> None:
        """Complete ``[(request, "send"|"recv", peer), ...]`` or fail naming the peer.

        `factor` scales the deadline: a wait that follows another exchange with the
        same peers (a broadcast after a gather) gets a later deadline, so the rank that
        waits directly on a dead peer gives up first and names it."""
        start, deadline, nap = time.monotonic(), self._deadline(factor), self.SLEEP_MIN_S
        while True:
            pending = [it for it in pending if not it[0].Test()]
            if not pending:
                return
            _, kind, peer = pending[0]
            what = (f"no message from rank {peer} during {phase}" if kind == "recv"
                    else f"rank {peer} did not take its message during {phase}")
            self._expired(deadline, start, what)
            nap = self._nap(start, nap)

    def barrier(self, phase: str) -> None:
        """A barrier that gives up after the timeout."""
        req = self.comm.Ibarrier()
        start, deadline, nap = time.monotonic(), self._deadline(), self.SLEEP_MIN_S
        while not req.Test():
            self._expired(deadline, start, f"not every rank reached {phase}")
            nap = self._nap(start, nap)

    # objects: pickled bytes; the receiver probes for the size
    def isend_obj(self, obj, dest: int, tag: int):
        buf = np.frombuffer(pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL), np.uint8)
        return (self.comm.Isend(buf, dest=dest, tag=tag), "send", dest), buf

    def recv_objs(self, sources: Sequence[int], tag: int, phase: str,
                  factor: float = 1.0) -> dict:
        from mpi4py import MPI

        out, reqs = {}, {}
        todo = list(sources)
        start, deadline, nap = time.monotonic(), self._deadline(factor), self.SLEEP_MIN_S
        st = MPI.Status()
        while todo or reqs:
            for src in list(todo):
                if self.comm.Iprobe(source=src, tag=tag, status=st):
                    buf = np.empty(st.Get_count(MPI.BYTE), np.uint8)
                    reqs[src] = (self.comm.Irecv(buf, source=src, tag=tag), buf)
                    todo.remove(src)
            for src in list(reqs):
                req, buf = reqs[src]
                if req.Test():
                    out[src] = pickle.loads(buf.tobytes())
                    del reqs[src]
            if not todo and not reqs:
                break
            missing = todo[0] if todo else next(iter(reqs))
            self._expired(deadline, start, f"no message from rank {missing} during {phase}")
            nap = self._nap(start, nap)
        return out

    def to_all(self, obj, root: int, tag: int, phase: str, factor: float = 1.0):
        """Root's `obj` on every rank."""
        if self.size == 1:
            return obj
        if self.rank == root:
            sends = [self.isend_obj(obj, r, tag) for r in range(self.size) if r != root]
            self.wait([s[0] for s in sends], phase, factor)
            return obj
        return self.recv_objs([root], tag, phase, factor)[root]

    def to_root(self, obj, root: int, tag: int, phase: str):
        """Every rank's `obj` as a list on the root (None elsewhere)."""
        if self.rank != root:
            item, _buf = self.isend_obj(obj, root, tag)
            self.wait([item], phase)
            return None
        got = self.recv_objs([r for r in range(self.size) if r != root], tag, phase)
        got[root] = obj
        return [got[r] for r in range(self.size)]


# --------------------------------------------------------------------------- helpers


def split_threads(local_size: int, cores: int | None = None, *, env=None) -> int | None:
    """Set ``POCL_MAX_PTHREAD_COUNT = max(1, cores // local_size)`` unless already set.

    Must run before pyopencl creates a context (PoCL reads it when it initialises its
    CPU device). Returns the thread count set, or None where the variable was set
    already (the user's choice wins).
    """
    env = os.environ if env is None else env
    if env.get("POCL_MAX_PTHREAD_COUNT"):
        return None
    if cores is None:
        try:
            cores = len(os.sched_getaffinity(0))
        except AttributeError:  # not Linux
            cores = os.cpu_count() or 1
    n = max(1, int(cores) // max(1, int(local_size)))
    env["POCL_MAX_PTHREAD_COUNT"] = str(n)
    return n


def sample_step(size: int) -> int:
    """Stride of the subsample the mode defaults come from (as the single renderer's)."""
    from ..render import subsample_step

    return subsample_step(size)


def global_parameters(sub: np.ndarray, spacing) -> dict:
    """Nearest's default threshold and alpha's default transfer-function window from the
    volume's subsample ``d[::s, ::s, ::s]`` (``s = sample_step(d.size)``): the single
    renderer's :func:`lscem.render.mode_defaults`, computed once and broadcast."""
    from ..render import mode_defaults

    return mode_defaults(sub, spacing)


def _window_of(dtype, vmax, sub) -> list:
    """The display window (lscem.outputs.default_window's rule) from the whole volume's
    largest value and subsample."""
    from ..outputs import bits_of, float_window

    bits = bits_of(dtype, vmax)
    if bits is not None:
        return [0.0, float((1 << bits) - 1)]
    return list(float_window(np.asarray(sub, np.float64)))


def _channel_window_of(sub) -> tuple[float, float]:
    """A blend's default window of one channel from its subsample ``d[::s, ::s, ::s]``:
    :func:`lscem.outputs.channel_window` of the whole channel takes the same subsample
    (its own :func:`lscem.render.subsample` of ``sub`` is ``sub`` itself, the stride of
    a ~2-million-voxel array being 1)."""
    from ..outputs import channel_window

    return channel_window(np.asarray(sub))


def _tf_from(params: dict, colour: str = "hot"):
    from ..render import default_tf_from

    return default_tf_from(params, colour)


# --------------------------------------------------------------------------- results


@dataclasses.dataclass
class DistributedVolume:
    """This rank's slab of a stack split over the ranks of an :class:`MPIRenderer`."""

    volume: Any                  #: lscem.Volume of this rank's slices (z_offset = z0)
    bounds: list                 #: (z0, z1) of every rank, slices inclusive
    global_shape: tuple          #: (nz, ny, nx) of the whole stack
    dtype: np.dtype
    spacing: tuple
    description: dict
    read_ms: float = 0.0         #: time this rank spent getting its slab
    #: the slab with one ghost slice either side where the stack has one (z_offset =
    #: max(z0 - 1, 0)): what a shaded render reads, its gradients needing the neighbours
    ghosted: Any = None
    _params: dict | None = dataclasses.field(default=None, repr=False)

    @property
    def z_range(self) -> tuple[int, int]:
        return self.volume.z_offset, self.volume.z_offset + self.volume.nz - 1


@dataclasses.dataclass
class MPIFrame:
    """One frame rendered over MPI. Image fields are None except on the root."""

    mode: str
    image: np.ndarray | None     #: as Frame.image of a single-process render
    depth: np.ndarray | None     #: as Frame.depth (nearest, mip, minip)
    partial: np.ndarray | None   #: the composited partial image (composite.h form)
    local: Any                   #: this rank's lscem.Frame (its slab's partial image)
    order: list                  #: ranks front to back
    operator: str
    samples: int | None          #: samples of all ranks (root), this rank's elsewhere
    render_ms: float             #: this rank's Renderer.render wall time
    kernel_ms: float             #: this rank's device time
    composite_ms: float          #: this rank's composite() wall time
    composite: CompositeStats
    frame_ms: float              #: this rank: entry to return
    ranks: list | None = None    #: root: a dict per rank (see MPIRenderer.render)
    parameters: dict | None = None  #: threshold / transfer function used


#: How a multi-channel frame is rendered on each rank (the JSON records and bench rows
#: name it), grey modes: each channel with its own launch, all C partial images through
#: one binary swap side by side (:func:`stack_partials`).
CHANNEL_PATH = "per-channel launches"

#: Alpha with several channels: each rank interleaves its slab of every channel into one
#: :class:`lscem.volume.ChannelVolume` and renders it in one launch (the kernels' build
#: with ``CHANNELS = C``: every channel through its own transfer function and colour,
#: merged per sample), so the rank's partial is *one* premultiplied RGBA image, which
#: the ordinary alpha swap (``over``, front to back) composites.
ALPHA_CHANNEL_PATH = "one launch (CHANNELS=C), merged RGBA"


def channel_path(mode: str, n_channels: int) -> str:
    """The path C channels of ``mode`` take over MPI (:data:`CHANNEL_PATH` or
    :data:`ALPHA_CHANNEL_PATH`)."""
    return ALPHA_CHANNEL_PATH if mode == "alpha" and n_channels > 1 else CHANNEL_PATH


def stack_partials(partials) -> np.ndarray:
    """C partial images ``(H, W, K)`` side by side as one ``(H, C*W, K)`` image (row y
    holds row y of channel 0, then of channel 1, ...), contiguous.

    Every compositing operator works per pixel and the binary swap splits images by
    rows, so compositing this one image is compositing the C images -- each pixel sees
    the same operands in the same order as in a swap of its channel alone, bit for bit
    -- with one exchange per step carrying all C channels' rows."""
    ps = [np.asarray(q) for q in partials]
    if not ps or len({q.shape for q in ps}) != 1 or ps[0].ndim != 3:
        raise ValueError(f"need one or more partial images of one (H, W, K) shape, got "
                         f"{[q.shape for q in ps]}")
    st = np.stack(ps, axis=1)                    # (H, C, W, K)
    return np.ascontiguousarray(st.reshape(st.shape[0], -1, st.shape[-1]))


def unstack_partials(image: np.ndarray, n: int) -> np.ndarray:
    """The inverse of :func:`stack_partials`: ``(H, C*W, K)`` -> ``(C, H, W, K)``."""
    h, cw, k = image.shape
    if n < 1 or cw % n:
        raise ValueError(f"an image of width {cw} does not hold {n} channel(s)")
    return np.ascontiguousarray(image.reshape(h, n, cw // n, k).transpose(1, 0, 2, 3))


@dataclasses.dataclass
class MPIChannelFrame:
    """One multi-channel frame rendered over MPI (:meth:`MPIRenderer.render_channels`).
    Images are None except on the root.

    ``frames`` holds one :class:`MPIFrame` per channel (its image, depth and composited
    partial on the root; its ``local`` Frame on every rank); ``rgb`` / ``rgb8`` are the
    blend (:func:`lscem.colour.composite`), as :class:`lscem.multichannel.ChannelFrame`'s.
    """

    mode: str
    frames: list                 #: one MPIFrame per channel, in settings order
    settings: Any                #: ChannelSettings used (windows, thresholds resolved)
    rgb: np.ndarray | None       #: (H, W, 3) float32 blend (root)
    rgb8: np.ndarray | None      #: its 8-bit picture (root)
    order: list
    operator: str
    composite: CompositeStats    #: the one swap of all channels
    render_ms: float             #: this rank: all channels' Renderer.render wall time
    kernel_ms: float             #: this rank: all channels' device time
    composite_ms: float
    frame_ms: float
    ranks: list | None = None    #: root: a dict per rank (channels' samples and kernel ms)
    path: str = CHANNEL_PATH

    @property
    def n_channels(self) -> int:
        return len(self.frames)

    @property
    def images(self) -> np.ndarray | None:
        if any(f.image is None for f in self.frames):
            return None
        return np.stack([f.image for f in self.frames])

    @property
    def depths(self) -> list:
        return [f.depth for f in self.frames]

    @property
    def partials(self) -> np.ndarray | None:
        if any(f.partial is None for f in self.frames):
            return None
        return np.stack([f.partial for f in self.frames])

    @property
    def image(self):
        return self.rgb

    @property
    def samples(self) -> int | None:
        """Samples of every channel on every rank (root); this rank's elsewhere."""
        return int(sum(f.samples for f in self.frames))

    @property
    def channel_samples(self) -> list:
        return [int(f.samples) for f in self.frames]

    @property
    def parameters(self) -> list:
        return [f.parameters for f in self.frames]


# --------------------------------------------------------------------------- renderer


class MPIRenderer:
    """Sort-last rendering: one z slab and one OpenCL device per rank.

    Collective: every rank of `comm` constructs it and calls :meth:`distribute` and
    :meth:`render` with the same arguments (the data argument apart).

    Parameters
    ----------
    comm : mpi4py.MPI.Intracomm, optional
        Default ``MPI.COMM_WORLD``.
    device : str or sequence of str, optional
        As for :class:`lscem.Renderer`; a sequence gives the ranks of one node different
        devices (local rank i takes ``device[i % len(device)]``).
    timeout : float or None
        Deadline in seconds of each exchange and each compositing phase (see
        :func:`lscem.cluster.composite`); must cover the imbalance between ranks.
    abort : bool
        On a timeout call ``comm.Abort(1)`` (default) rather than raise ClusterError.
    root : int
        Rank that gets the image.
    threads : bool
        Split the node's cores among its ranks (``POCL_MAX_PTHREAD_COUNT``, see
        :func:`split_threads`); only effective if no OpenCL context was created in this
        process before.
    **renderer_kwargs
        variant, layout, preset, runtime and build overrides for :class:`lscem.Renderer`.
    """

    def __init__(self, comm=None, device: str | Sequence[str] | None = None, *,
                 timeout: float | None = DEFAULT_TIMEOUT, abort: bool = True, root: int = 0,
                 threads: bool = True, **renderer_kwargs):
        if comm is None:
            from mpi4py import MPI

            comm = MPI.COMM_WORLD
        from mpi4py import MPI

        self.comm, self.abort, self.root = comm, abort, int(root)
        self.rank, self.size = comm.Get_rank(), comm.Get_size()
        if not 0 <= self.root < self.size:
            raise ValueError(f"root {root} outside 0..{self.size - 1}")
        self.msg = _Messenger(comm, timeout, abort)
        self.timeout = timeout
        self.msg.barrier("start-up")  # every rank alive before the blocking Split_type
        node = comm.Split_type(MPI.COMM_TYPE_SHARED, key=self.rank)
        self.local_rank, self.local_size = node.Get_rank(), node.Get_size()
        node.Free()
        self.threads = split_threads(self.local_size) if threads else None
        if device is not None and not isinstance(device, str):
            device = list(device)[self.local_rank % len(device)]
        from ..render import Renderer

        self.renderer = Renderer(device, **renderer_kwargs)
        self.host = socket.gethostname()
        self._channel_volumes: dict = {}

    @property
    def timeout(self) -> float | None:
        """Deadline (s) of each exchange and compositing phase; may be changed between
        frames (the same on every rank)."""
        return self._timeout

    @timeout.setter
    def timeout(self, value: float | None) -> None:
        self._timeout = None if value is None else float(value)
        self.msg.timeout = self._timeout

    @property
    def device_info(self):
        return self.renderer.device_info

    # ------------------------------------------------------------------ data
    def _bounds(self, nz: int) -> list:
        from ..render import RenderError

        if nz - 1 < self.size:
            raise _collective(RenderError(
                f"cannot split a stack of {nz} slices ({nz - 1} cells between slices) over "
                f"{self.size} MPI ranks: every rank needs at least one cell (two slices); "
                f"run at most {max(nz - 1, 1)} ranks"))
        return slab_bounds(nz, self.size)

    def distribute(self, data, spacing, description: dict | None = None) -> DistributedVolume:
        """Give every rank its slab.

        Parameters
        ----------
        data : SlabSource or array_like
            A :class:`SlabSource` (every rank passes one; each reads only its slices),
            or the whole ``(nz, ny, nx)`` array on the root (ignored elsewhere, pass
            None): the root sends each rank its slab. Errors on the root's data
            (checked by :class:`lscem.Volume`) are raised on every rank.
        spacing : (float, float, float)
            Voxel size (z, y, x) in µm.

        Raises
        ------
        lscem.RenderError
            If there are more ranks than cells (``nz - 1``).
        """
        from ..volume import Volume, VolumeError, check_spacing

        spacing = check_spacing(spacing)
        t0 = time.perf_counter()
        if isinstance(data, SlabSource):
            shape, dtype = data.shape, data.dtype
            desc = {**data.description, **(description or {})}
            bounds = self._bounds(shape[0])
            z0, z1 = bounds[self.rank]
            g0, g1 = max(z0 - 1, 0), min(z1 + 1, shape[0] - 1)
            ghost = data.read(g0, g1)
        else:
            header = None
            if self.rank == self.root:
                try:
                    a = Volume(data, spacing).data  # checks; a single plane made 2 thick
                    header = {"shape": a.shape, "dtype": a.dtype.str}
                except VolumeError as e:
                    header = {"error": str(e)}
            header = self.msg.to_all(header, self.root, _TAG_HEADER, "the stack header")
            if "error" in header:
                raise _collective(VolumeError(header["error"]))
            shape, dtype = tuple(header["shape"]), np.dtype(header["dtype"])
            desc = dict(description or {})
            bounds = self._bounds(shape[0])
            z0, z1 = bounds[self.rank]
            g0, g1 = max(z0 - 1, 0), min(z1 + 1, shape[0] - 1)
            if self.rank == self.root:
                a = np.ascontiguousarray(a)
                sends = [(self.comm.Isend(a[max(b0 - 1, 0):min(b1 + 1, shape[0] - 1) + 1],
                                          dest=r, tag=_TAG_SLAB), "send", r)
                         for r, (b0, b1) in enumerate(bounds) if r != self.root]
                ghost = a[g0:g1 + 1]
                self.msg.wait(sends, "the slab scatter")
            else:
                ghost = np.empty((g1 - g0 + 1,) + shape[1:], dtype)
                req = self.comm.Irecv(ghost, source=self.root, tag=_TAG_SLAB)
                self.msg.wait([(req, "recv", self.root)], "the slab scatter")
        # the slab is a view of its ghosted block: one more slice either side travels
        part = ghost[z0 - g0:z1 - g0 + 1]
        vol = Volume(part, spacing, z_offset=z0, global_nz=shape[0])
        ghosted = Volume(ghost, spacing, z_offset=g0, global_nz=shape[0])
        desc.setdefault("shape", list(shape))
        desc.setdefault("dtype", str(np.dtype(dtype)))
        desc.setdefault("spacing", list(spacing))
        return DistributedVolume(volume=vol, bounds=bounds, global_shape=tuple(shape),
                                 dtype=np.dtype(dtype), spacing=spacing, description=desc,
                                 read_ms=(time.perf_counter() - t0) * 1e3, ghosted=ghosted)

    def parameters(self, dvol: DistributedVolume) -> dict:
        """Whole-volume defaults (threshold, transfer-function window), the same on every
        rank: the root gathers the subsample ``d[::s, ::s, ::s]`` piece by piece (each
        slice from the one rank that owns it) and sends the result. Collective; cached."""
        if dvol._params is None:
            nz, ny, nx = dvol.global_shape
            s = sample_step(nz * ny * nx)
            z0, z1 = dvol.z_range
            last = self.rank == max(range(self.size), key=lambda r: dvol.bounds[r][1])
            zs = [z for z in range(z0, z1 + (1 if last else 0)) if z % s == 0]
            piece = np.ascontiguousarray(dvol.volume.data[[z - z0 for z in zs]][:, ::s, ::s])
            local = dvol.volume.data
            vmax = float(local.max()) if local.size else 0.0
            got = self.msg.to_root((z0, piece, vmax), self.root, _TAG_SUB, "the subsample gather")
            params = None
            if self.rank == self.root:
                sub = np.concatenate([pc for _, pc, _ in sorted(got, key=lambda t: t[0])])
                params = global_parameters(sub, dvol.spacing)
                params["window"] = _window_of(dvol.dtype, max(m for _, _, m in got), sub)
                # a blend's default window of this channel (lscem.outputs.channel_window
                # of the same subsample one process takes)
                params["channel_window"] = list(_channel_window_of(sub))
            # receivers wait longer than the gather does: the root, waiting on the rank
            # that failed, gives up first and names it
            dvol._params = self.msg.to_all(params, self.root, _TAG_PARAMS, "the parameters",
                                           factor=2.0)
        return dvol._params

    # ------------------------------------------------------------------ render
    def render(self, dvol: DistributedVolume, view, mode: str = "mip", *,
               threshold: float | None = None, tf=None, ert: float | None = None,
               stats: bool = True, shading=None) -> MPIFrame:
        """Render `dvol` with `view` in `mode`; the image lands on the root.

        Parameters are those of :meth:`lscem.Renderer.render`; defaults of `threshold`
        and `tf` are computed from the whole volume (:meth:`parameters`). With
        `stats`, the root also collects each rank's timings and traffic
        (:attr:`MPIFrame.ranks`: rank, host, slices, samples, render_ms, kernel_ms,
        composite_ms, composite_wait_ms, composite_compute_ms, bytes_sent,
        bytes_received, gather_bytes_sent, gather_bytes_received, role, vrank).
        """
        from ..render import ERT_DEFAULT, RenderError, finish

        if mode not in OPERATOR_FOR_MODE:
            raise RenderError(f"unknown mode {mode!r}; choose from {', '.join(OPERATOR_FOR_MODE)}")
        t0 = time.perf_counter()
        kw: dict = {"ert": ERT_DEFAULT if ert is None else ert}
        used: dict = {}
        if mode == "nearest":
            kw["threshold"] = (self.parameters(dvol)["threshold"] if threshold is None
                               else float(threshold))
            used["threshold"] = kw["threshold"]
        if mode == "alpha":
            if tf is None:
                p = self.parameters(dvol)
                tf = _tf_from(p)
            kw["tf"] = tf
            used.update(tf_lo=tf.lo, tf_hi=tf.hi, ert=kw["ert"])
        t1 = time.perf_counter()
        if shading is None:
            local = self.renderer.render(dvol.volume, view, mode, **kw)
        else:
            # the slab's samples, (z0, z1], from the ghosted block: the gradients at its
            # faces read the neighbour slabs' slices, as one process reads them
            z0, z1 = dvol.z_range
            local = self.renderer.render(dvol.ghosted, view, mode, shading=shading,
                                         z_range=(float(z0), float(z1), int(z0 > 0)), **kw)
        render_ms = (time.perf_counter() - t1) * 1e3
        op = OPERATOR_FOR_MODE[mode]
        g = local.geometry
        if g.perspective and g.z_order == 0:
            raise RenderError("sort-last compositing of a perspective view needs the eye "
                              "above the first slice or below the last (every ray then "
                              "crosses the slabs in one order); move it (distance=, rotate=)")
        order = visibility_order(dvol.bounds, float(g.z_order))
        t2 = time.perf_counter()
        result, cst = composite(self.comm, local.partial, op, order=order, root=self.root,
                                timeout=self.timeout, abort=self.abort, return_stats=True)
        composite_ms = (time.perf_counter() - t2) * 1e3
        mine = {"rank": self.rank, "host": self.host, "slices": list(dvol.z_range),
                "samples": local.samples, "render_ms": render_ms, "kernel_ms": local.kernel_ms,
                "composite_ms": composite_ms, "composite_wait_ms": cst.seconds_wait * 1e3,
                "composite_compute_ms": cst.seconds_compute * 1e3, "role": cst.role,
                "vrank": cst.vrank, "bytes_sent": cst.bytes_sent,
                "bytes_received": cst.bytes_received, "gather_bytes_sent": cst.gather_bytes_sent,
                "gather_bytes_received": cst.gather_bytes_received,
                "params_ms": (t1 - t0) * 1e3}
        ranks = self.msg.to_root(mine, self.root, _TAG_STATS, "the statistics") if stats else None
        image = depth = None
        samples = local.samples
        if self.rank == self.root:
            image, depth = finish(mode, result, shaded=shading is not None)
            if ranks is not None:
                samples = sum(r["samples"] for r in ranks)
        return MPIFrame(mode=mode, image=image, depth=depth, partial=result, local=local,
                        order=order, operator=op, samples=samples, render_ms=render_ms,
                        kernel_ms=local.kernel_ms, composite_ms=composite_ms, composite=cst,
                        frame_ms=(time.perf_counter() - t0) * 1e3, ranks=ranks,
                        parameters=used or None)

    # ------------------------------------------------------------------ channels
    def distribute_channels(self, data, spacing, n_channels: int | None = None,
                            description: dict | None = None) -> list:
        """Give every rank its slab of every channel: one :class:`DistributedVolume` per
        channel, in order.

        Parameters
        ----------
        data : sequence of SlabSource, or array_like
            One :class:`SlabSource` per channel on every rank (e.g.
            ``SlabSource.from_npy(path, channel=c)``), or the whole ``(c, z, y, x)``
            array on the root (None elsewhere; then give ``n_channels``).
        """
        if data is not None and not isinstance(data, np.ndarray) and all(
                isinstance(d, SlabSource) for d in data):
            srcs = list(data)
        else:
            if n_channels is None:
                raise ValueError("a (c, z, y, x) array on the root needs n_channels= on "
                                 "every rank")
            if self.rank == self.root:
                a = np.asarray(data)
                if a.ndim != 4 or a.shape[0] != n_channels:
                    raise ValueError(f"the root's channels are {a.shape}, not "
                                     f"({n_channels}, z, y, x)")
                srcs = [a[c] for c in range(n_channels)]
            else:
                srcs = [None] * int(n_channels)
        dvs = [self.distribute(d, spacing, description=description) for d in srcs]
        if len({dv.global_shape for dv in dvs}) != 1:
            from ..render import RenderError

            raise _collective(RenderError(f"the channels differ in shape: "
                                          f"{[dv.global_shape for dv in dvs]}"))
        return dvs

    def channel_settings(self, dvols: Sequence[DistributedVolume], mode: str,
                         settings=None):
        """``settings`` (default channels 0..C-1 in the default colours) with every
        whole-volume default resolved as one process resolves it
        (:func:`lscem.multichannel.resolve_settings`, :meth:`lscem.Renderer.render`):
        each grey window unset -- with several channels the channel's own
        :func:`lscem.outputs.channel_window`, with one the full scale --, nearest's
        threshold unset -- the channel's Otsu threshold --, alpha's transfer function
        unset -- the channel's percentile ramp. Collective (:meth:`parameters`)."""
        from ..channels import ChannelSettings, ChannelSpec
        from ..render import RenderError

        n = len(dvols)
        if settings is None:
            settings = ChannelSettings.build(range(n))
        if len(settings) != n:
            raise _collective(RenderError(f"{len(settings)} channel setting(s) for {n} "
                                          f"distributed channel(s)"))
        specs = []
        for s, dv in zip(settings, dvols):
            win, th, tf = s.window, s.threshold, s.tf
            if win is None and mode != "alpha":
                p = self.parameters(dv)
                win = tuple(p["channel_window"] if n > 1 else p["window"])
            if th is None and mode == "nearest":
                th = float(self.parameters(dv)["threshold"])
            if tf is None and mode == "alpha":
                tf = _tf_from(self.parameters(dv), "grey" if n > 1 else "hot")
            specs.append(ChannelSpec(s.index, s.colour, win, tf, th))
        return ChannelSettings(tuple(specs))

    def channel_volume(self, dvols: Sequence[DistributedVolume]):
        """This rank's slab of every channel interleaved in one
        :class:`lscem.volume.ChannelVolume` (``z_offset`` and ``global_nz`` the slab's),
        what the one-launch alpha render reads. Built once per list of channels and
        kept (the renderer keeps its device copy with it)."""
        from ..volume import ChannelVolume

        key = tuple(id(dv) for dv in dvols)
        got = self._channel_volumes.get(key)
        if got is None:
            v0 = dvols[0].volume
            cv = ChannelVolume(np.stack([dv.volume.data for dv in dvols]), v0.spacing,
                               z_offset=v0.z_offset, global_nz=v0.global_nz)
            # the DistributedVolumes are held with it, so that their ids stay theirs
            got = self._channel_volumes[key] = (list(dvols), cv)
        return got[1]

    def _channel_partials(self, dvols, view, mode, settings, ert, shading) -> list:
        """This rank's partial image(s) of its slab.  The grey modes (and alpha with one
        channel): one Frame per channel, each its own launch (:data:`CHANNEL_PATH`).
        Alpha with several channels: one launch of the slab's :meth:`channel_volume`
        with every channel's transfer function and colour (:data:`ALPHA_CHANNEL_PATH`),
        split as :func:`lscem.multichannel.split_frame` splits it -- one Frame per
        channel, each holding the one merged premultiplied RGBA partial and its share
        of the launch's time.  The partials that travel are :func:`_travelling`'s."""
        if mode == "alpha" and len(dvols) > 1:
            from ..multichannel import split_frame

            frame = self.renderer.render(self.channel_volume(dvols), view, mode, ert=ert,
                                         tf=[s.tf for s in settings],
                                         colours=settings.colours)
            return split_frame(frame, len(dvols))
        frames = []
        for s, dv in zip(settings, dvols):
            kw: dict = {"ert": ert}
            if mode == "nearest":
                kw["threshold"] = s.threshold
            if mode == "alpha":
                kw["tf"] = s.tf
            if shading is None:
                frames.append(self.renderer.render(dv.volume, view, mode, **kw))
            else:
                z0, z1 = dv.z_range
                frames.append(self.renderer.render(
                    dv.ghosted, view, mode, shading=shading,
                    z_range=(float(z0), float(z1), int(z0 > 0)), **kw))
        return frames

    def render_channels(self, dvols: Sequence[DistributedVolume], view, mode: str = "mip",
                        settings=None, *, ert: float | None = None, shading=None,
                        stats: bool = True) -> MPIChannelFrame:
        """Render C channels and blend them; the picture lands on the root.

        Every rank renders its slab of each channel (:data:`CHANNEL_PATH`), the C
        partial images travel side by side through *one* binary swap
        (:func:`stack_partials`: one exchange per step carrying all channels), and the
        root finishes each channel and blends them exactly as
        :func:`lscem.multichannel.render_channels` does (:func:`lscem.colour.composite`
        with the same resolved settings, :meth:`channel_settings`).

        Alpha with several channels: every rank renders its slab of all channels in
        one launch (:meth:`channel_volume`, the per-channel transfer functions and
        colours of :meth:`channel_settings`), its one merged premultiplied RGBA partial
        goes through the ordinary alpha swap (``over``, front to back), and the root's
        picture is :func:`lscem.colour.composite` of the merged image, as one process's
        (:data:`ALPHA_CHANNEL_PATH`; every frame of ``frames`` holds the merged image).

        Parameters are those of :func:`lscem.multichannel.render_channels`; ``dvols``
        from :meth:`distribute_channels`.
        """
        from ..colour import composite as blend
        from ..multichannel import check_mode
        from ..render import ERT_DEFAULT, RenderError, finish

        t0 = time.perf_counter()
        dvols = list(dvols)
        if mode not in OPERATOR_FOR_MODE:
            raise _collective(RenderError(f"unknown mode {mode!r}; choose from "
                                          f"{', '.join(OPERATOR_FOR_MODE)}"))
        try:
            check_mode(mode, len(dvols))
            if mode == "alpha" and len(dvols) > 1:
                # one launch, as one process renders it: no per-channel gradients or
                # block keys (shading, a skipping renderer: refused on every rank alike)
                self.renderer.params_for(mode, dvols[0].dtype, shade=shading is not None,
                                         channels=len(dvols))
        except RenderError as e:
            raise _collective(e)
        path = channel_path(mode, len(dvols))
        ert = ERT_DEFAULT if ert is None else ert
        settings = self.channel_settings(dvols, mode, settings)
        t1 = time.perf_counter()
        locs = self._channel_partials(dvols, view, mode, settings, ert, shading)
        render_ms = (time.perf_counter() - t1) * 1e3
        kernel_ms = float(sum(f.kernel_ms for f in locs))
        g = locs[0].geometry
        if g.perspective and g.z_order == 0:
            raise RenderError("sort-last compositing of a perspective view needs the eye "
                              "above the first slice or below the last (every ray then "
                              "crosses the slabs in one order); move it (distance=, rotate=)")
        op = OPERATOR_FOR_MODE[mode]
        order = visibility_order(dvols[0].bounds, float(g.z_order))
        t2 = time.perf_counter()
        # alpha with several channels: the one merged partial; else every channel's
        travelling = [locs[0].partial] if path == ALPHA_CHANNEL_PATH else [f.partial for f in locs]
        result, cst = composite(self.comm, stack_partials(travelling), op,
                                order=order, root=self.root, timeout=self.timeout,
                                abort=self.abort, overwrite_input=True, return_stats=True)
        composite_ms = (time.perf_counter() - t2) * 1e3
        mine = {"rank": self.rank, "host": self.host, "slices": list(dvols[0].z_range),
                "samples": int(sum(f.samples for f in locs)),
                "channel_samples": [int(f.samples) for f in locs],
                "channel_kernel_ms": [float(f.kernel_ms) for f in locs],
                "render_ms": render_ms, "kernel_ms": kernel_ms,
                "composite_ms": composite_ms, "composite_wait_ms": cst.seconds_wait * 1e3,
                "composite_compute_ms": cst.seconds_compute * 1e3, "role": cst.role,
                "vrank": cst.vrank, "bytes_sent": cst.bytes_sent,
                "bytes_received": cst.bytes_received, "gather_bytes_sent": cst.gather_bytes_sent,
                "gather_bytes_received": cst.gather_bytes_received,
                "params_ms": (t1 - t0) * 1e3}
        ranks = self.msg.to_root(mine, self.root, _TAG_STATS, "the statistics") if stats else None
        parts = unstack_partials(result, len(travelling)) if self.rank == self.root else None
        frames = []
        for c, (s, loc) in enumerate(zip(settings, locs)):
            image = depth = partial = None
            samples = loc.samples
            if parts is not None:
                partial = parts[c if len(travelling) > 1 else 0]
                image, depth = finish(mode, partial, shaded=shading is not None)
                if ranks is not None:
                    samples = sum(r["channel_samples"][c] for r in ranks)
            used: dict = {}
            if mode == "nearest":
                used["threshold"] = s.threshold
            if mode == "alpha":
                used.update(tf_lo=s.tf.lo, tf_hi=s.tf.hi, ert=ert)
            frames.append(MPIFrame(mode=mode, image=image, depth=depth, partial=partial,
                                   local=loc, order=order, operator=op, samples=samples,
                                   render_ms=render_ms, kernel_ms=float(loc.kernel_ms),
                                   composite_ms=composite_ms, composite=cst,
                                   frame_ms=0.0, parameters=used or None))
        rgb = rgb8 = None
        if parts is not None:
            imgs = [f.image for f in frames]
            rgb, rgb8 = blend(mode, imgs[0] if mode == "alpha" else np.stack(imgs), settings)
        frame_ms = (time.perf_counter() - t0) * 1e3
        for f in frames:
            f.frame_ms = frame_ms
        return MPIChannelFrame(mode=mode, frames=frames, settings=settings, rgb=rgb, rgb8=rgb8,
                               order=order, operator=op, composite=cst, render_ms=render_ms,
                               kernel_ms=kernel_ms, composite_ms=composite_ms,
                               frame_ms=frame_ms, ranks=ranks, path=path)


def render_mpi(comm, data, spacing, view, mode: str = "mip", *, timeout=DEFAULT_TIMEOUT,
               device=None, threshold=None, tf=None, ert=None, **renderer_kwargs) -> MPIFrame:
    """One-shot: build an :class:`MPIRenderer`, distribute `data`, render one frame.

    `data` as for :meth:`MPIRenderer.distribute`: a :class:`SlabSource` on every rank,
    a path to a ``.npy`` file (memory-mapped where possible), or the array on the root.
    """
    mr = MPIRenderer(comm, device, timeout=timeout, **renderer_kwargs)
    if isinstance(data, (str, Path)):
        data = SlabSource.from_npy(data)
    dv = mr.distribute(data, spacing)
    return mr.render(dv, view, mode, threshold=threshold, tf=tf, ert=ert)
