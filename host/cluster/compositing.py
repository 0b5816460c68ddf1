"""Sort-last compositing of partial images by binary swap.

In sort-last parallel rendering every MPI rank renders the part of the volume it owns
into a full-size *partial image*; compositing merges the partial images into the final
image. This module does that merge, independent of OpenCL: the renderer hands over NumPy
arrays of shape ``(H, W, C)`` (``C >= 4`` for ``over``, ``C >= 2`` otherwise; float32 in
practice), one per rank.

Operators (see :data:`OPERATORS`), written as ``front (+) back``:

``over``
    Premultiplied RGBA, front-to-back: ``front + (1 - front.alpha) * back`` on every
    channel (alpha is channel 3). Associative, not commutative: ranks must be merged in
    the visibility order.
``max`` (MIP) and ``min`` (minIP)
    Channel 0 is the value; an empty pixel holds ``-inf`` (``max``) or ``+inf``
    (``min``). The whole fragment (all channels) of the larger (smaller) value is kept,
    so a renderer may carry e.g. the depth of the maximum in channel 1. Ties keep the
    front fragment.
``sum`` (average)
    Channel 0 is a sum of samples, channel 1 their count; all channels are added.
    :func:`finish_average` turns the composited image into ``sum / count``.
``nearest``
    Channel 0 value, channel 1 depth; the fragment with the smallest depth is kept
    (empty pixels have depth ``+inf``). Ties keep the front fragment.

The selection operators (``max``, ``min``, ``nearest``) break ties by visibility order,
which makes them associative and the result independent of how the merge is grouped: it is
bit-identical to :func:`composite_reference`. ``over`` and ``sum`` are associative only up
to float rounding.

Data flow of :func:`composite` for ``p`` ranks, ``m = 2**floor(log2 p)``::

    rank images, renumbered by visibility order (virtual rank v = position in `order`)
      |
      | fold: the first 2*(p-m) virtual ranks pair up (2i, 2i+1); 2i+1 sends its whole
      |       image to 2i, which composites (2i) over (2i+1); m ranks remain, still in order
      v
    binary swap, round k = 0 .. log2(m)-1, survivor index w:
      partner = w XOR 2**k; both hold the same row range; split it in half (rows, so
      halves are contiguous); bit k of w = 0 keeps the top half and is the front group
      (its block of 2**k survivors precedes the partner's block in visibility order)
      |
      v
    gather: every survivor sends its final row range (1/m of the image) to `root`
      (point-to-point into the root's image, the same data movement as MPI_Gatherv:
      a blocking Gatherv cannot time out, and an Igatherv cannot say whose piece is
      missing)

Each survivor sends ``(1 - 1/m)`` of an image during the swap plus ``1/m`` in the gather;
a folded rank sends one whole image. All messages are nonblocking (``Isend``/``Irecv``)
and completed by a polling loop with a deadline, so a rank that died or hangs makes its
partners raise :class:`ClusterError` naming the silent rank and the round, instead of
blocking forever (MPI's blocking calls cannot time out). By default the failing rank
then calls ``comm.Abort``, which makes ``mpiexec`` end the whole job with a non-zero
status: an MPI job in which a peer is stuck cannot be recovered, and MPICH's
``MPI_Finalize`` would wait on it forever.

Measured with the ``mpich`` wheel (MPICH 5) on this project's machines: a rank that
ends with ``os._exit(n)``, ``n != 0``, or is killed makes ``mpiexec`` kill the others at
once; a rank that raises an uncaught exception or calls ``sys.exit`` (mpi4py then runs
``MPI_Finalize`` at exit) does *not*: it waits in ``MPI_Finalize`` and its peers wait for
it, forever, unless they time out as done here. :func:`abort_on_error` turns uncaught
exceptions into ``comm.Abort`` for scripts.

mpi4py is imported only by :func:`composite` with ``timeout=None``, so the operators, the
reference and the sequential simulation work without MPI.
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
import traceback
from dataclasses import dataclass, field
from typing import Callable, Iterator, Sequence

import numpy as np

__all__ = [
    "ALIASES",
    "DEFAULT_TIMEOUT",
    "OPERATORS",
    "TAG_BASE",
    "ClusterError",
    "CompositeStats",
    "Operator",
    "SwapPlan",
    "SwapRound",
    "abort_on_error",
    "combine",
    "composite",
    "composite_reference",
    "empty_image",
    "finish_average",
    "get_operator",
    "plan_binary_swap",
    "simulate_composite",
]

#: First MPI tag used by :func:`composite` (fold: ``TAG_BASE``, round k: ``TAG_BASE+1+k``,
#: gather: ``TAG_BASE+63``). Use a dedicated communicator (``comm.Dup()``) if the
#: application sends point-to-point messages with these tags concurrently.
TAG_BASE = 7300
_TAG_GATHER = TAG_BASE + 63

#: Default time budget in seconds of each phase (fold, each round, gather) of
#: :func:`composite`.
DEFAULT_TIMEOUT = 60.0


class ClusterError(RuntimeError):
    """A peer rank failed to communicate within the deadline."""


# --------------------------------------------------------------------------- operators


def _over_into(mine: np.ndarray, other: np.ndarray, mine_is_front: bool) -> None:
    # front + (1 - front.a) * back, in place in `mine`; `other` is scratch.
    if mine_is_front:
        other *= 1.0 - mine[..., 3:4]
        mine += other
    else:
        mine *= 1.0 - other[..., 3:4]
        mine += other


_PIXEL_DTYPES = {8: np.dtype(np.uint64), 16: np.dtype(np.complex128)}


def _pixels(a: np.ndarray) -> np.ndarray:
    # One element per pixel where a dtype of the pixel's size exists: a masked copy with
    # a (H, W) mask is then about 3x faster than broadcasting a (H, W, 1) mask over C.
    pix = _PIXEL_DTYPES.get(a.shape[-1] * a.itemsize)
    if pix is None or not a.flags.c_contiguous:
        return a
    return a.view(pix)[..., 0]


def _select_into(channel: int, back_wins: Callable) -> Callable:
    # Keep the front fragment unless the back one is strictly better; `back_wins(b, f)`.
    # Whole pixels are moved bit for bit (through an integer or complex view).
    def into(mine: np.ndarray, other: np.ndarray, mine_is_front: bool) -> None:
        a, b = mine[..., channel], other[..., channel]
        take = back_wins(b, a) if mine_is_front else ~back_wins(a, b)
        pm, po = _pixels(mine), _pixels(other)
        if pm.ndim == take.ndim:
            np.copyto(pm, po, where=take)
        else:
            np.copyto(mine, other, where=take[..., None])

    return into


def _sum_into(mine: np.ndarray, other: np.ndarray, mine_is_front: bool) -> None:
    mine += other


@dataclass(frozen=True)
class Operator:
    """A compositing operator ``front (+) back``.

    Attributes
    ----------
    name : str
        Canonical name, a key of :data:`OPERATORS`.
    min_channels : int
        Fewest channels (last axis) an image must have.
    empty : tuple of float
        Value of an empty pixel for the first ``len(empty)`` channels; further
        channels are 0.
    ordered : bool
        True where the result depends on the visibility order beyond rounding
        (``over``, and the tie-breaking of the selection operators).
    into : callable
        ``into(mine, other, mine_is_front)`` overwrites ``mine`` with ``front (+) back``
        where ``front`` is ``mine`` if ``mine_is_front`` else ``other``; ``other`` may
        be overwritten (it is a receive buffer).
    """

    name: str
    min_channels: int
    empty: tuple
    ordered: bool
    into: Callable = field(repr=False, compare=False)


#: The operators by name.
OPERATORS: dict[str, Operator] = {
    "over": Operator("over", 4, (0.0, 0.0, 0.0, 0.0), True, _over_into),
    # max/min: (value, count, depth of the extremum), as the kernels' partial form
    "max": Operator("max", 1, (-np.inf, 0.0, np.inf), True, _select_into(0, np.greater)),
    "min": Operator("min", 1, (np.inf, 0.0, np.inf), True, _select_into(0, np.less)),
    "sum": Operator("sum", 2, (0.0, 0.0), False, _sum_into),
    "nearest": Operator("nearest", 2, (0.0, np.inf), True, _select_into(1, np.less)),
}

#: Other accepted names: rendering-mode names mapped to operator names.
ALIASES: dict[str, str] = {"mip": "max", "minip": "min", "average": "sum"}


def get_operator(op: str | Operator) -> Operator:
    """Return the :class:`Operator` for a name, an alias or an operator.

    Parameters
    ----------
    op : str or Operator
        A key of :data:`OPERATORS` or :data:`ALIASES`, or an operator.

    Returns
    -------
    Operator

    Raises
    ------
    ValueError
        If the name is unknown.
    """
    if isinstance(op, Operator):
        return op
    name = ALIASES.get(op, op)
    try:
        return OPERATORS[name]
    except (KeyError, TypeError):
        known = sorted(OPERATORS) + sorted(ALIASES)
        raise ValueError(f"unknown compositing operator {op!r}; known: {known}") from None


def empty_image(shape: tuple, op: str | Operator, dtype=np.float32) -> np.ndarray:
    """Return an image in which every pixel is empty for `op`.

    Parameters
    ----------
    shape : tuple of int
        ``(H, W, C)``.
    op : str or Operator
        The operator whose empty value is used.
    dtype : dtype, optional
        Floating dtype, float32 by default.

    Returns
    -------
    ndarray
        ``op.empty`` in the first channels, 0 in the rest.
    """
    op = get_operator(op)
    img = np.zeros(shape, dtype)
    _check_image(img, op)
    k = min(len(op.empty), shape[-1])
    img[..., :k] = op.empty[:k]
    return img


def combine(front: np.ndarray, back: np.ndarray, op: str | Operator) -> np.ndarray:
    """Composite two partial images, ``front (+) back``, into a new array.

    Parameters
    ----------
    front, back : ndarray
        Images of the same shape ``(..., C)``; `front` is nearer the viewer.
    op : str or Operator
        The operator.

    Returns
    -------
    ndarray
        The composite, same shape and dtype as `front`.
    """
    op = get_operator(op)
    if front.shape != back.shape:
        raise ValueError(f"shapes differ: {front.shape} and {back.shape}")
    out = np.array(front, copy=True)
    op.into(out, np.array(back, dtype=out.dtype, copy=True), True)
    return out


def composite_reference(
    images: Sequence[np.ndarray],
    op: str | Operator,
    order: Sequence[int] | None = None,
    *,
    dtype=np.float64,
) -> np.ndarray:
    """Composite images sequentially in visibility order: the golden model.

    Written with plain ``np.where`` expressions, independently of the in-place kernels
    that :func:`composite` uses, and folded left to right:
    ``((img[o0] (+) img[o1]) (+) img[o2]) ...``.

    Parameters
    ----------
    images : sequence of ndarray
        ``images[r]`` is rank r's partial image, all of shape ``(H, W, C)``.
    op : str or Operator
        The operator.
    order : sequence of int, optional
        Ranks front to back; ``range(len(images))`` by default.
    dtype : dtype, optional
        Arithmetic and result dtype, float64 by default.

    Returns
    -------
    ndarray
        The composited image.
    """
    op = get_operator(op)
    order = _check_order(order, len(images))
    acc = np.array(images[order[0]], dtype=dtype, copy=True)
    for r in order[1:]:
        back = np.asarray(images[r], dtype=dtype)
        if op.name == "over":
            acc = acc + (1.0 - acc[..., 3:4]) * back
        elif op.name == "sum":
            acc = acc + back
        else:
            ch = 1 if op.name == "nearest" else 0
            better = back[..., ch] > acc[..., ch] if op.name == "max" else back[..., ch] < acc[..., ch]
            acc = np.where(better[..., None], back, acc)
    return acc


def finish_average(image: np.ndarray, *, fill: float = 0.0) -> np.ndarray:
    """Turn a composited ``sum`` image into the average.

    Parameters
    ----------
    image : ndarray
        ``(H, W, C)`` with the sum in channel 0 and the count in channel 1.
    fill : float, optional
        Value where the count is 0 (no samples), 0 by default.

    Returns
    -------
    ndarray
        ``(H, W)`` array ``sum / count``, same dtype as `image`.
    """
    s, n = image[..., 0], image[..., 1]
    out = np.full(s.shape, fill, dtype=image.dtype)
    np.divide(s, n, out=out, where=n != 0)
    return out


# --------------------------------------------------------------------------- schedule


@dataclass(frozen=True)
class SwapRound:
    """One binary-swap round seen from one rank (virtual ranks = visibility positions).

    Attributes
    ----------
    partner : int
        Virtual rank of the partner.
    keep, send : tuple of int
        Row ranges ``(r0, r1)``, half-open, kept (and composited) and sent.
    mine_is_front : bool
        Whether this rank's group precedes the partner's in visibility order.
    """

    partner: int
    keep: tuple
    send: tuple
    mine_is_front: bool


@dataclass(frozen=True)
class SwapPlan:
    """What one rank does in :func:`composite` (see :func:`plan_binary_swap`).

    Attributes
    ----------
    vrank : int
        Position of this rank in the visibility order.
    fold : tuple or None
        ``("send", v)`` or ``("recv", v)`` with the partner's virtual rank, or None.
    rounds : list of SwapRound
        Empty for a rank that folded its image into a partner.
    final : tuple or None
        Row range this rank holds at the end (sends to the root), None if folded out.
    """

    vrank: int
    fold: tuple | None
    rounds: list
    final: tuple | None


def _survivors(p: int) -> tuple[int, int]:
    m = 1 << (p.bit_length() - 1)
    return m, p - m


def _w_to_v(w: int, extra: int) -> int:
    return 2 * w if w < extra else w + extra


def plan_binary_swap(p: int, vrank: int, height: int) -> SwapPlan:
    """Schedule of binary swap with folding for `p` ranks, seen from one rank.

    Parameters
    ----------
    p : int
        Number of ranks, ``p >= 1``.
    vrank : int
        This rank's position in the visibility order (0 = front).
    height : int
        Image height in rows; rows are split, the first half getting the extra row.

    Returns
    -------
    SwapPlan
    """
    if not 0 <= vrank < p:
        raise ValueError(f"vrank {vrank} outside 0..{p - 1}")
    m, extra = _survivors(p)
    if vrank < 2 * extra:
        if vrank % 2:
            return SwapPlan(vrank, ("send", vrank - 1), [], None)
        fold, w = ("recv", vrank + 1), vrank // 2
    else:
        fold, w = None, vrank - extra
    r0, r1 = 0, height
    rounds = []
    for k in range(m.bit_length() - 1):
        mid = r0 + (r1 - r0 + 1) // 2
        top, bottom = (r0, mid), (mid, r1)
        first = not (w >> k) & 1
        keep, send = (top, bottom) if first else (bottom, top)
        rounds.append(SwapRound(_w_to_v(w ^ (1 << k), extra), keep, send, first))
        r0, r1 = keep
    return SwapPlan(vrank, fold, rounds, (r0, r1))


def simulate_composite(
    images: Sequence[np.ndarray], op: str | Operator, order: Sequence[int] | None = None
) -> np.ndarray:
    """Run the schedule of :func:`composite` sequentially, without MPI.

    Uses the same plan and in-place kernels as :func:`composite`, so it checks the
    schedule for any rank count cheaply.

    Parameters
    ----------
    images : sequence of ndarray
        One partial image per rank.
    op : str or Operator
        The operator.
    order : sequence of int, optional
        Ranks front to back.

    Returns
    -------
    ndarray
        The full composited image.
    """
    op = get_operator(op)
    p = len(images)
    order = _check_order(order, p)
    work = [np.array(images[r], copy=True) for r in order]  # indexed by virtual rank
    for im in work:
        _check_image(im, op)
    height = work[0].shape[0]
    plans = [plan_binary_swap(p, v, height) for v in range(p)]
    for pl in plans:
        if pl.fold and pl.fold[0] == "recv":
            op.into(work[pl.vrank], work[pl.fold[1]].copy(), True)
    nrounds = max(len(pl.rounds) for pl in plans)
    for k in range(nrounds):
        snap = [w.copy() for w in work]  # what partners send was computed before round k
        for pl in plans:
            if pl.rounds:
                rd = pl.rounds[k]
                a, b = rd.keep
                op.into(work[pl.vrank][a:b], snap[rd.partner][a:b].copy(), rd.mine_is_front)
    out = np.empty_like(work[0])
    for pl in plans:
        if pl.final is not None:
            a, b = pl.final
            out[a:b] = work[pl.vrank][a:b]
    return out


# --------------------------------------------------------------------------- MPI


@dataclass
class CompositeStats:
    """Traffic and time of one :func:`composite` call on one rank.

    Attributes
    ----------
    rank, size : int
        This rank and the communicator size.
    op : str
        Operator name.
    vrank : int
        Position in the visibility order.
    role : str
        ``"folded"`` (sent its whole image to a partner), ``"fold-root"`` (received
        one) or ``"swap"``.
    rounds : int
        Binary-swap rounds taken part in.
    bytes_sent, bytes_received : int
        Payload of the fold and swap messages.
    gather_bytes_sent, gather_bytes_received : int
        Payload of the final gather (received: on the root only; the root's own piece
        is copied, not counted).
    seconds : float
        Wall time of the call.
    seconds_wait, seconds_compute : float
        Parts of it spent waiting for messages and compositing.
    """

    rank: int = 0
    size: int = 1
    op: str = ""
    vrank: int = 0
    role: str = "swap"
    rounds: int = 0
    bytes_sent: int = 0
    bytes_received: int = 0
    gather_bytes_sent: int = 0
    gather_bytes_received: int = 0
    seconds: float = 0.0
    seconds_wait: float = 0.0
    seconds_compute: float = 0.0


def _check_order(order, p: int) -> list[int]:
    if order is None:
        return list(range(p))
    order = [int(r) for r in order]
    if sorted(order) != list(range(p)):
        raise ValueError(f"order must be a permutation of range({p}), got {order}")
    return order


def _check_image(image: np.ndarray, op: Operator) -> None:
    if image.ndim != 3 or image.shape[2] < op.min_channels:
        raise ValueError(
            f"{op.name!r} needs an image of shape (H, W, C>={op.min_channels}), "
            f"got {image.shape}"
        )
    if image.dtype.kind != "f":
        raise TypeError(f"image dtype must be floating, got {image.dtype}")


class _Exchange:
    """Nonblocking messages of one phase, completed by polling against a deadline."""

    # Spin (Test, then yield the core) this long for low latency, then sleep with
    # growing naps so that a long wait costs little CPU. MPI progresses messages only
    # inside MPI calls here, so the loop keeps calling Test. With the MPICH 5 wheel,
    # 4 ranks on 2 cores, 1024^2 images, SPIN_S from 0 to 1 s changed the timings by
    # less than their noise.
    SPIN_S = 0.02
    SLEEP_MIN_S = 5e-5
    SLEEP_MAX_S = 2e-3

    def __init__(self, comm, rank: int, timeout: float | None, phase: str, deadline: float):
        self.comm, self.rank, self.timeout, self.phase = comm, rank, timeout, phase
        self.deadline = deadline
        self.pending: list[tuple] = []  # (request, kind, peer)

    def send(self, buf: np.ndarray, dest: int, tag: int) -> int:
        if buf.size:
            self.pending.append((self.comm.Isend(buf, dest=dest, tag=tag), "send", dest))
        return buf.nbytes

    def recv(self, buf: np.ndarray, source: int, tag: int) -> int:
        if buf.size:
            self.pending.append((self.comm.Irecv(buf, source=source, tag=tag), "recv", source))
        return buf.nbytes

    def wait(self) -> None:
        if not self.pending:
            return
        if self.timeout is None:
            from mpi4py import MPI

            MPI.Request.Waitall([req for req, _, _ in self.pending])
            self.pending = []
            return
        start = time.monotonic()
        deadline = self.deadline
        nap = self.SLEEP_MIN_S
        while True:
            self.pending = [item for item in self.pending if not item[0].Test()]
            if not self.pending:
                return
            now = time.monotonic()
            if now > deadline:
                self._fail(now - start)
            if now - start < self.SPIN_S:
                os.sched_yield()
            else:
                time.sleep(nap)
                nap = min(2 * nap, self.SLEEP_MAX_S)

    def _fail(self, waited: float):
        recvs = [peer for _, kind, peer in self.pending if kind == "recv"]
        sends = [peer for _, kind, peer in self.pending if kind == "send"]
        for req, kind, _ in self.pending:
            if kind == "recv":  # release the buffer; a pending send cannot be cancelled
                with contextlib.suppress(Exception):
                    req.Cancel()
                    req.Wait()
        t = f"{waited:.3g} s during {self.phase} (timeout {self.timeout:g} s per phase)"
        if recvs:
            msg = f"rank {self.rank}: no message from rank {recvs[0]} within {t}"
        else:
            msg = f"rank {self.rank}: rank {sends[0]} did not take its message within {t}"
        raise ClusterError(msg)


def composite(
    comm,
    image: np.ndarray,
    op: str | Operator,
    *,
    order: Sequence[int] | None = None,
    root: int = 0,
    timeout: float | None = DEFAULT_TIMEOUT,
    abort: bool = True,
    overwrite_input: bool = False,
    return_stats: bool = False,
):
    """Composite the ranks' partial images by binary swap; the result lands on `root`.

    Collective over `comm`: every rank calls it with an image of the same shape and
    dtype, and the same `op`, `order` and `root`. Works for any communicator size
    (ranks beyond the largest power of two are folded into a neighbour in visibility
    order first).

    Parameters
    ----------
    comm : mpi4py.MPI.Comm
        Intracommunicator.
    image : ndarray
        This rank's partial image, ``(H, W, C)`` floating point (float32 in practice).
    op : str or Operator
        ``"over"``, ``"max"``, ``"min"``, ``"sum"`` or ``"nearest"`` (or an alias).
    order : sequence of int, optional
        Ranks front to back for the current view (e.g. from
        :func:`lscem.cluster.decompose.visibility_order`); the same on every rank.
        ``range(size)`` by default.
    root : int, optional
        Rank that receives the full image.
    timeout : float or None, optional
        Time budget in seconds of each phase: phase j (counting from 0 the fold,
        where the size is no power of two, the swap rounds, then the gather) must end
        within ``(j + 1) * timeout`` of this rank's entry into the call, so a rank
        waiting directly on a dead or hung peer gives up first and names it (rather
        than ranks that wait on the waiting rank). It must cover the imbalance of the
        ranks' rendering times. None waits forever (``Waitall``).
    abort : bool, optional
        On a timeout, print the error to stderr and call ``comm.Abort(1)`` (default),
        which ends the job; if False, raise :class:`ClusterError` and leave the
        communicator in an undefined state (pending sends, peers waiting).
    overwrite_input : bool, optional
        Composite in `image` itself (saves a copy); its content is then undefined.
    return_stats : bool, optional
        Also return a :class:`CompositeStats`.

    Returns
    -------
    ndarray or None, or tuple
        The full composited image on `root`, None elsewhere; ``(result, stats)`` if
        `return_stats`.

    Raises
    ------
    ClusterError
        If a peer sends nothing within `timeout` and `abort` is False.
    ValueError, TypeError
        On invalid arguments (raised before any communication).
    """
    t0 = time.perf_counter()
    op = get_operator(op)
    p, rank = comm.Get_size(), comm.Get_rank()
    order = _check_order(order, p)
    if not 0 <= root < p:
        raise ValueError(f"root {root} outside 0..{p - 1}")
    image = np.asarray(image)
    _check_image(image, op)
    if overwrite_input and image.flags.c_contiguous and image.flags.writeable:
        src = work = image
    elif not image.flags.c_contiguous:  # messages need contiguous rows
        src = work = np.ascontiguousarray(image)
    else:
        # Rows are copied into `work` only once they are composited (the kept half of
        # round 0): what is only sent is sent from the input, and untouched pages of
        # `work` are never faulted in.
        src, work = image, np.empty(image.shape, image.dtype)
    height = image.shape[0]
    vrank = order.index(rank)
    plan = plan_binary_swap(p, vrank, height)
    stats = CompositeStats(rank=rank, size=p, op=op.name, vrank=vrank, rounds=len(plan.rounds))
    try:
        result = _run(comm, src, work, op, order, root, timeout, plan, stats)
    except ClusterError as exc:
        if not abort:
            raise
        print(f"lscem.cluster.ClusterError: {exc}; calling MPI_Abort", file=sys.stderr, flush=True)
        abort_job(comm, 1)
        raise  # not reached
    stats.seconds = time.perf_counter() - t0
    return (result, stats) if return_stats else result


def _timed(stats, attr, fn, *args):
    t0 = time.perf_counter()
    fn(*args)
    setattr(stats, attr, getattr(stats, attr) + time.perf_counter() - t0)


def _run(comm, src, work, op, order, root, timeout, plan, stats):
    # `src` holds this rank's current rows: the input until they are copied into `work`.
    rank, p, height = stats.rank, stats.size, work.shape[0]
    # Phase j (fold if p is no power of two, round k, gather) must end within (j + 1) *
    # timeout of entering: where ranks enter together, the rank waiting on a dead or
    # hung peer times out before ranks that only wait on it, and names the culprit.
    t_entry = time.monotonic()
    m, extra = _survivors(p)
    nfold, nrounds = (1 if extra else 0), m.bit_length() - 1

    def exchange(phase: str, j: int) -> _Exchange:
        deadline = None if timeout is None else t_entry + (j + 1) * timeout
        return _Exchange(comm, rank, timeout, phase, deadline)

    if plan.fold is not None:
        kind, pv = plan.fold
        ex = exchange("fold", 0)
        if kind == "send":
            stats.role = "folded"
            stats.bytes_sent += ex.send(src, order[pv], TAG_BASE)
        else:
            stats.role = "fold-root"
            other = np.empty_like(work)
            stats.bytes_received += ex.recv(other, order[pv], TAG_BASE)
            if src is not work:
                work[...] = src
                src = work
        _timed(stats, "seconds_wait", ex.wait)
        if kind == "recv":
            _timed(stats, "seconds_compute", op.into, work, other, True)
    scratch = None
    for k, rd in enumerate(plan.rounds):
        partner = order[rd.partner]
        ex = exchange(f"round {k}", nfold + k)
        (a, b), (c, d) = rd.keep, rd.send
        if scratch is None:
            scratch = np.empty_like(work[: b - a])
        other = scratch[: b - a]
        stats.bytes_received += ex.recv(other, partner, TAG_BASE + 1 + k)
        stats.bytes_sent += ex.send(src[c:d], partner, TAG_BASE + 1 + k)
        if src is not work:  # overlaps the messages
            work[a:b] = src[a:b]
            src = work
        _timed(stats, "seconds_wait", ex.wait)
        _timed(stats, "seconds_compute", op.into, work[a:b], other, rd.mine_is_front)
    # Gather: point-to-point into row ranges of the root's image, like Gatherv, but each
    # piece has its own request so a missing piece names its rank.
    ex = exchange("gather", nfold + nrounds)
    if rank == root:
        full = np.empty_like(work)
        for v in range(p):
            fin = plan_binary_swap(p, v, height).final
            if fin is None:
                continue
            a, b = fin
            if order[v] == root:
                full[a:b] = src[a:b]
            else:
                stats.gather_bytes_received += ex.recv(full[a:b], order[v], _TAG_GATHER)
        _timed(stats, "seconds_wait", ex.wait)
        return full
    if plan.final is not None:
        a, b = plan.final
        stats.gather_bytes_sent += ex.send(src[a:b], root, _TAG_GATHER)
        _timed(stats, "seconds_wait", ex.wait)
    return None


#: Seconds a rank waits after printing its error before MPI_Abort: the launcher forwards
#: stderr asynchronously, and an immediate abort can tear the job down before the message
#: reaches the user (seen with MPICH's hydra on a loaded machine).
ABORT_GRACE_S = 0.5


def abort_job(comm, code: int = 1) -> None:
    """``comm.Abort(code)``, after giving the launcher time to forward what was printed."""
    try:
        sys.stderr.flush()
        sys.stdout.flush()
    except Exception:  # noqa: BLE001 - aborting anyway
        pass
    time.sleep(ABORT_GRACE_S)
    comm.Abort(code)


@contextlib.contextmanager
def abort_on_error(comm, errorcode: int = 1) -> Iterator[None]:
    """Call ``comm.Abort`` when the block raises, so that no peer waits forever.

    An uncaught exception would otherwise make mpi4py run ``MPI_Finalize`` at exit,
    which with MPICH waits for the peers while they wait for this rank.
    ``SystemExit`` with status 0 or None passes through.

    Parameters
    ----------
    comm : mpi4py.MPI.Comm
        Communicator to abort.
    errorcode : int, optional
        Exit status handed to ``mpiexec``.
    """
    try:
        yield
    except SystemExit as exc:
        if exc.code in (0, None):
            raise
        print(f"rank {comm.Get_rank()}: exit {exc.code!r}; calling MPI_Abort", file=sys.stderr, flush=True)
        abort_job(comm, exc.code if isinstance(exc.code, int) else errorcode)
    except BaseException:
        traceback.print_exc()
        sys.stderr.flush()
        abort_job(comm, errorcode)
