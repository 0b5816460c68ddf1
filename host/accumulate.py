"""Accumulative rendering: composite only the newest slab onto the previous image.

When slice k arrives, the samples between slice k-1 and slice k, z in (k-1, k], are
the only ones a render of the k+1-slice volume has that the render of the k-slice
volume had not (the sample grid is global, see :mod:`lscem.view`).  They are
interpolated from those two slices alone (bilinear in plane, linear in z), so an update
costs the same at depth 40 as at depth 1.

For any parallel view whose direction has a non-zero z component, z changes
monotonically along each ray, so the new slab lies entirely *behind* what is composited
(looking into the tissue, dstep_z > 0) or entirely *in front* of it (looking from below,
dstep_z < 0):

* behind: each ray simply continues from the previous partial pixel, the same
  compositing operations in the same order as one ray through the whole volume (the
  sample positions differ in the last bits only: the slab's march starts at P + n0*D
  rather than adding D n0 times); rays the previous image already finalises (first hit
  found, opacity past early termination) are skipped;
* in front: the slab is rendered on its own and composited *over* the previous image
  (``comp_over`` in composite.h): max/min/sum/first-hit exactly, alpha up to float
  rounding (and up to 1 - ert where early termination would have cut the full ray).

A view with no z component (rays parallel to the slices) cannot accumulate: each update
then re-renders the volume so far, and :attr:`Accumulator.exact` is False.

The live image on the device.  One channel, NDRange (the default on CPUs and GPUs):
one image in the planar form, updated in place (``PARTIAL_PLANAR=1``, composite.h): an
update reads only what its mode continues from (MIP: the maximum and the count, 8 bytes
a pixel) and writes only what changed (MIP: the count, and maximum and depth where the
maximum moved), instead of reading one float4 image and writing another.  Otherwise (several
channels, the pipeline variant) two float4 images, as in the seed system: read the
previous one, write the next, swap.  On the host, two display buffers: the display
reads the last completed one while the next is produced; read-back runs on a queue of
its own, after the update it shows, and the next update waits for it only when it is
still in flight on the image it writes.

Device ring (``device="ring"``, the default), as in the seed system's accumulative mode:
an update reads only the slices its slab touches (the newest two; with shading one more
on either side for the gradient), so only those are on the device, in a small buffer
refilled each update (:meth:`lscem.Volume.refill`) and placed by its z_offset; the
whole volume never needs to be.  A render that needs more (the first, a view change)
sizes the ring to what it reads, and the ring shrinks back at the next update.  Views
that cannot accumulate keep the whole volume on the device (``device="volume"`` always
does).  :attr:`Accumulator.device_bytes` tells what the live image holds on the device.
The samples are the same as from the whole volume: positions relative to the ring's
first slice differ from the whole volume's by a whole number of slices, which float32
subtracts exactly; only MARCH=float's additions along a ray round differently (last
bits; MARCH=fixed is exact).
"""

from __future__ import annotations

import dataclasses
import math
import threading

import numpy as np
import pyopencl as cl

from .render import ERT_DEFAULT, Renderer, RenderError, finish
from .view import View
from .volume import ChannelVolume, Volume

__all__ = ["Accumulator", "AccumUpdate"]


class _Deferred:
    """A value computed on first use: ``AccumUpdate(partial=_Deferred(f))``."""

    __slots__ = ("make",)

    def __init__(self, make):
        self.make = make


class _OnFirstUse:
    """Descriptor of a dataclass field that may be given as a :class:`_Deferred`: the
    value is made when the field is first read, and kept."""

    def __set_name__(self, owner, name):
        self._slot = "_" + name

    def __get__(self, obj, owner=None):
        if obj is None:
            raise AttributeError(self._slot)       # dataclasses: the field has no default
        v = obj.__dict__[self._slot]
        if isinstance(v, _Deferred):
            v = obj.__dict__[self._slot] = v.make()
        return v

    def __set__(self, obj, value):
        obj.__dict__[self._slot] = value


@dataclasses.dataclass
class AccumUpdate:
    """What one :meth:`Accumulator.update` did."""

    slices: list          #: slice indices absorbed by this update (empty: nothing new)
    kernel_ms: float      #: device time of the composite (profiling events)
    image: np.ndarray | None     #: finished display image after the update (None: update(read=False))
    #: partial form (composite.h) (None: update(read=False)); the one-channel planar image's
    #: is made from its planes when first read (a 16 MB transpose at 1024^2 that a live
    #: display does not need)
    partial: np.ndarray | None = _OnFirstUse()
    nz: int               #: slices in the image
    full_render: bool     #: True when the update re-rendered instead of accumulating
    #: depth along the ray (µm) of the hit / extremum, as Frame.depth (nearest, mip,
    #: minip; NaN: no sample); None for average and alpha
    depth: np.ndarray | None = None

    def __getstate__(self):
        """Pickled with its partial form made (a deferred one holds a closure)."""
        state = dict(self.__dict__)
        state["_partial"] = self.partial
        return state


class Accumulator:
    """Online compositor over a growing :class:`Volume`.

    Parameters
    ----------
    renderer : Renderer
        Device, variant and layout to use.
    volume : Volume
        Usually a growing volume (:meth:`Volume.growing`) filled by acquisition.
    view : View
    mode : str
        Any compositing mode.
    threshold, tf, ert
        Mode parameters, fixed for the whole accumulation.  When left out they are
        computed from the slices present at the first update (Otsu's threshold, the
        default transfer function) and then kept, so that every update uses the same.
    shading : lscem.Shading, optional
        Gradient shading (alpha, nearest).  A sample's gradient needs the slice after
        it, so the newest cell cannot be shaded yet: after k slices the image holds the
        samples up to slice k - 2 (a lag of one slice), and once the volume's last
        slice (its capacity) has arrived, all of them -- the full render's image.
    z_limits : (z0, z1), optional
        Composite only the samples with global z in ``(z0, z1]`` (``[0, z1]`` for
        z0 = 0) although the volume holds more: an MPI rank's slab with a ghost slice
        either side (lscem.cluster.online, shaded).
    device : {"ring", "volume"}
        What the updates read on the device: a ring of the slices each one needs
        (default), or the renderer's copy of the whole volume (see the module text).
    """

    def __init__(self, renderer: Renderer, volume: Volume, view: View, mode: str = "mip", *,
                 threshold: float | None = None, tf=None, ert: float = ERT_DEFAULT,
                 shading=None, z_limits: tuple | None = None, device: str = "ring",
                 colours=None):
        if not isinstance(renderer, Renderer):
            raise RenderError("Accumulator needs a lscem.Renderer")
        if device not in ("ring", "volume"):
            raise RenderError(f"device must be 'ring' or 'volume', got {device!r}")
        self.device = device
        self._ring: Volume | None = None
        #: the most :attr:`device_bytes` held after an update (kept after close)
        self.peak_device_bytes = 0
        self.renderer, self.volume, self.mode = renderer, volume, mode
        self._kw = dict(threshold=threshold, tf=tf, ert=ert, shading=shading)
        if colours is not None:
            self._kw["colours"] = colours
        #: a ChannelVolume's channels: every update composites all of them in one launch
        #: (kernels/include/channels.h); images and partials gain a leading channel axis
        #: in the grey modes, alpha's is the one merged RGBA image
        self.channels = volume.n_channels if isinstance(volume, ChannelVolume) else None
        self._planes = self.channels if self.channels and mode != "alpha" else 1
        #: the live image is one planar image updated in place (module text)
        self.planar = self.channels is None and renderer.variant == "ndrange"
        self._zhi = None                       # global z up to which the image holds samples
        self._limits = None if z_limits is None else (int(z_limits[0]), int(z_limits[1]))
        self._job = None
        self.view = view
        rt = renderer.rt
        self._read_queue = cl.CommandQueue(rt.context, rt.device)
        self._lock = threading.Lock()          # one update at a time
        self._display_lock = threading.Lock()
        self._fb = None
        self._cur = 0                          # index of the framebuffer holding the image
        self._readback = [None, None]          # events of the last read-back of each fb
        self._host = None                      # two pinned display buffers
        self._display = None                   # (image, nz) last completed display
        self._pending = None                   # (event, host index, nz) read-back in flight
        self.nz_done = 0
        self.updates = 0
        self._alloc(view)

    # ------------------------------------------------------------------ set-up
    def _alloc(self, view: View) -> None:
        w, h = view.size
        ctx = self.renderer.rt.context
        p = self._planes
        n_fb = 1 if self.planar else 2
        self._fb = [cl.Buffer(ctx, cl.mem_flags.READ_WRITE, size=p * w * h * 16) for _ in range(n_fb)]
        self._host = [np.zeros(self._device_shape(h, w), np.float32) for _ in range(2)]
        self._readback = [None, None]
        self._pending = None
        empty = np.zeros((h, w), np.float32) if self.mode != "alpha" else np.zeros((h, w, 4), np.float32)
        if self.channels and self.mode != "alpha":
            empty = np.zeros((self.channels, h, w), np.float32)
        self._display = (empty, 0)

    def _partial_shape(self, h: int, w: int) -> tuple:
        return (self._planes, h, w, 4) if self.channels and self.mode != "alpha" else (h, w, 4)

    def _device_shape(self, h: int, w: int) -> tuple:
        """The live image as the device holds it: four planes, or the partial form."""
        return (4, h, w) if self.planar else self._partial_shape(h, w)

    def _as_partial(self, planes: np.ndarray, copy: bool = True) -> np.ndarray:
        """The partial form (h, w, 4) of the planar image: a copy, or a view of the
        planes (``copy=False``, for finishing a display image)."""
        p = np.moveaxis(planes, 0, -1)
        return np.ascontiguousarray(p) if copy else p

    def _finish(self, partial):
        """(image, depth) of a partial image (channels: each plane finished)."""
        if self.channels and self.mode != "alpha":
            done = [finish(self.mode, partial[c]) for c in range(self._planes)]
            return (np.stack([d[0] for d in done]),
                    None if done[0][1] is None else np.stack([d[1] for d in done]))
        return finish(self.mode, partial, shaded=self.shaded)

    @property
    def exact(self) -> bool:
        """Whether updates accumulate (the view has a z component) or re-render."""
        if self._job is None:
            from .view import ray_geometry

            gshape = self.volume.global_shape
            g = ray_geometry(self.view, (max(gshape[0], 2),) + gshape[1:], self.volume.spacing)
            return g.z_order != 0
        return self._job.geometry.z_order != 0

    def _prepare(self) -> None:
        if self._job is None:
            job = self.renderer.prepare(self.volume, self.view, self.mode, **self._kw)
            g = job.geometry
            if g.perspective and g.z_order == 0:
                raise RenderError(
                    f"accumulating a perspective view needs every ray to cross the slices in "
                    f"order: the eye above slice 0 or below the last; it is at slice "
                    f"{g.p00[2]:.1f} of 0..{g.dims[2] - 1} (move it with distance= or "
                    f"rotate=, or render the volume in full)")
            self._job = job
            # the block table would change with every slice: accumulate without skipping
            self._job.values = {**self._job.values, "SKIP": 0,
                                "PARTIAL_PLANAR": int(self.planar)}
            # keep what defaults resolved to, for view changes
            self._kw["threshold"] = self._job.threshold
            self._kw["tf"] = self._job.transfer

    # ------------------------------------------------------------------ updates
    def _bounds(self, nz: int):
        """(lo, lo_open, hi), the global z range the image composites once ``nz`` slices
        are in the volume, or None while it holds no sample: from the volume's first
        slice (open above slice 0, as an MPI slab's; or z_limits' z0) to its last (shaded:
        the one before, until the stack's last slice has arrived; at most z_limits' z1)."""
        z_off = self.volume.z_offset
        lo = z_off if self._limits is None else self._limits[0]
        lo_open = int(lo > 0)
        hi = z_off + nz - 1
        if self.shaded and z_off + nz < self.volume.global_shape[0]:
            hi -= 1
        if self._limits is not None:
            hi = min(hi, self._limits[1])
        if hi < lo or (lo_open and hi <= lo):
            return None
        return float(lo), lo_open, float(hi)

    def _renderable(self, nz: int) -> bool:
        """A slab that starts above slice 0 renders nothing until it holds a cell."""
        return nz >= (2 if self.volume.z_offset > 0 else 1)

    @property
    def shaded(self) -> bool:
        return self._kw.get("shading") is not None

    @property
    def has_image(self) -> bool:
        """Whether the image holds any sample yet (else it is the operator's empty)."""
        return self._zhi is not None

    def update(self, read: bool = True) -> AccumUpdate:
        """Composite every slice appended since the last update (one launch).

        ``read``: read the image back and return it (and make it the display image);
        False skips that read (image, partial and depth are None): the image reaches
        :meth:`display` through a read-back on a queue of its own, which the next
        update does not wait for."""
        with self._lock:
            nz = self.volume.nz
            if nz == self.nz_done or not self._renderable(nz):
                return self._result([], 0.0, False, read)
            self._prepare()
            first, self.nz_done = self.nz_done, nz
            z0 = self.volume.z_offset
            slices = [z0 + k for k in range(first, nz)]
            b = self._bounds(nz)
            prev = self._zhi
            if b is None or (prev is not None and b[2] <= prev):
                return self._result(slices, 0.0, False, read)      # shaded: waits for the next
            lo, lo_open, hi = b
            self._zhi = hi
            if not self.exact or prev is None:
                ms = self._launch(lo, hi, lo_open, acc=0)
                return self._result(slices, ms, not self.exact, read)
            behind = self._job.geometry.z_order > 0
            ms = self._launch(prev, hi, 1, acc=1 if behind else 2)
            return self._result(slices, ms, False, read)

    def set_view(self, view: View) -> AccumUpdate:
        """Change the view: re-render once from the volume so far, then accumulate."""
        with self._lock:
            if view.size != self.view.size:
                self._wait_readbacks()
                self._alloc(view)
            self.view = view
            self._job = None
            nz = self.volume.nz
            if not self._renderable(nz):
                self.nz_done, self._zhi = 0, None
                return self._result([], 0.0, True)
            self.nz_done = nz
            self._prepare()
            b = self._bounds(nz)
            self._zhi = None if b is None else b[2]
            if b is None:
                return self._result([], 0.0, True)
            ms = self._launch(b[0], b[2], b[1], acc=0)
            z0 = self.volume.z_offset
            return self._result([z0 + k for k in range(nz)], ms, True)

    def _launch(self, z_lo, z_hi, lo_open, acc) -> float:
        nxt = 0 if self.planar else 1 - self._cur      # planar: in place (prev unread)
        # the buffer about to be written may still be read back for display
        wait = [e for e in (self._readback[nxt],) if e is not None]
        prev = self._fb[self._cur] if acc and not self.planar else None
        ms = self.renderer.launch(self._job, z_lo, z_hi, lo_open, self._fb[nxt],
                                  prev=prev, acc=acc,
                                  wait_for=wait or None, volume=self._source(z_lo, z_hi))
        self._cur = nxt
        self.updates += 1
        self.peak_device_bytes = max(self.peak_device_bytes, self.device_bytes)
        return ms

    def _source(self, z_lo: float, z_hi: float) -> Volume | None:
        """The volume a launch over global z in [z_lo, z_hi] reads: the ring refilled
        with the slices it touches, or None (the whole volume)."""
        if self.device != "ring" or not self.exact:
            return None
        vol = self.volume
        halo = 1 if self.shaded else 0             # the gradient's neighbours at z +- 1
        with vol.lock:
            z_off, nz = vol.z_offset, vol.nz
            a = max(math.floor(z_lo) - halo - z_off, 0)
            b = min(math.ceil(z_hi) + halo - z_off, nz - 1)
            if b - a + 1 < 2:                      # the kernels need two slices
                a = max(b - 1, 0)
                b = min(a + 1, nz - 1)
            n = b - a + 1
            ring = self._ring
            if ring is None or ring.capacity < n or ring.capacity > max(2 * n, 4):
                if ring is not None:
                    self.renderer.release(ring)
                ring = self._ring = vol.like(max(n, 2)) if self.channels else Volume.growing(
                    vol.shape[1:], max(n, 2), vol.dtype, vol.spacing,
                    global_nz=vol.global_nz)
            ring.refill(vol.data[a:b + 1], z_off + a)
        return ring

    @property
    def device_bytes(self) -> int:
        """Bytes the live image holds on the device: the ring, or the renderer's copy of
        the whole volume (``device="volume"``, or a view that cannot accumulate); the
        two framebuffers not counted."""
        if self.device == "ring" and self._job is not None and self.exact:
            return self.renderer.device_bytes(self._ring) if self._ring is not None else 0
        return self.renderer.device_bytes(self.volume)

    def _result(self, slices, ms, full, read: bool = True) -> AccumUpdate:
        h, w = self.view.size[1], self.view.size[0]
        if not read:
            if self._zhi is not None and slices:
                self._start_readback()
            return AccumUpdate(slices=slices, kernel_ms=ms, image=None, partial=None,
                               nz=self.nz_done, full_render=full, depth=None)
        if self._zhi is not None:
            dev = np.empty(self._device_shape(h, w), np.float32)
            cl.enqueue_copy(self.renderer.rt.queue, dev, self._fb[self._cur]).wait()
            if self.planar:
                image, depth = self._finish(self._as_partial(dev, copy=False))
                partial = _Deferred(lambda: self._as_partial(dev))
            else:
                image, depth = self._finish(dev)
                partial = dev
        else:
            partial = np.zeros(self._partial_shape(h, w), np.float32)
            image, depth = self._finish(partial)
        if self._zhi is not None:
            with self._display_lock:       # this read is the display's too: no second one
                self._display, self._pending = (image, self.nz_done), None
        return AccumUpdate(slices=slices, kernel_ms=ms, image=image, partial=partial,
                           nz=self.nz_done, full_render=full, depth=depth)

    # ------------------------------------------------------------------ display
    def _start_readback(self) -> None:
        with self._display_lock:
            self._poll()
            hi = 0 if self._pending is None or self._pending[1] == 1 else 1
            ev = cl.enqueue_copy(self._read_queue, self._host[hi], self._fb[self._cur],
                                 is_blocking=False)
            self._readback[self._cur] = ev
            self._pending = (ev, hi, self.nz_done)
            self._read_queue.flush()

    def _poll(self) -> None:
        p = self._pending
        if p is not None and p[0].command_execution_status == cl.command_execution_status.COMPLETE:
            host = self._host[p[1]]
            image, _ = self._finish(self._as_partial(host, copy=False)
                                    if self.planar else host)
            self._display = (image, p[2])
            self._pending = None

    def _wait_readbacks(self) -> None:
        self._read_queue.finish()
        with self._display_lock:
            self._poll()

    def display(self) -> tuple[np.ndarray, int]:
        """The latest completed display image and its slice count; never waits."""
        with self._display_lock:
            self._poll()
            return self._display

    def close(self) -> None:
        self._read_queue.finish()
        if self._ring is not None:
            self.renderer.release(self._ring)
