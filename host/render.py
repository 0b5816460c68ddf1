"""Full ray casting: the pipeline and NDRange variants behind one API.

>>> import lscem
>>> vol = lscem.Volume(lscem.phantom((40, 256, 256)), spacing=(3.0, 0.5, 0.5))
>>> r = lscem.Renderer()                           # PoCL CPU device, NDRange, linear
>>> frame = r.render(vol, lscem.View(rotate=(30, 20, 0), size=(256, 256)), mode="mip")
>>> frame.image.shape
(256, 256)

``Frame.partial`` holds the kernel's output in the partial form of composite.h (what
compositing across slabs and MPI ranks takes); ``Frame.image`` is the finished picture.
"""

from __future__ import annotations

import dataclasses
import math
import weakref
from typing import Any

import numpy as np
import pyopencl as cl

from . import binary as _binary
from . import frame as _frame
from . import launch as _launch
from . import params as _params
from .layout import CubicBricked, SlicePair, cubic_from_stack, interleave, pair_from_stack
from .runtime import Runtime
from .transfer import TransferFunction
from .view import RayGeometry, View, ray_geometry
from .volume import ChannelVolume, Volume

__all__ = ["Renderer", "Frame", "RenderError", "VARIANTS", "ERT_DEFAULT", "finish",
           "default_preset", "MAX_SAMPLES_PER_RAY", "MAX_FRAME_SAMPLES"]

VARIANTS = ("ndrange", "pipeline")

#: The most samples one ray may take, and one frame: a request beyond them (a tiny
#: --step, say) is an error naming the limit rather than a render that runs for hours.
MAX_SAMPLES_PER_RAY = 1 << 20
MAX_FRAME_SAMPLES = 1 << 34

#: Early ray termination opacity: what is left after it (< 1/512) is below one 8-bit step.
ERT_DEFAULT = 1.0 - 1.0 / 512


class RenderError(ValueError):
    """A render request is invalid."""


@dataclasses.dataclass
class Frame:
    """One rendered image and how it was made."""

    mode: str
    partial: np.ndarray          #: (H, W, 4) float32, partial form (composite.h)
    image: np.ndarray            #: (H, W) float32, or (H, W, 4) premultiplied RGBA (alpha)
    #: depth in µm along the ray (n * dt) of the hit (nearest) or of the first sample that
    #: holds the maximum (mip) or minimum (minip); NaN where no sample; None otherwise
    depth: np.ndarray | None
    kernel_ms: float             #: device time from profiling events, transfers apart
    samples: int                 #: samples inside the volume (before early termination)
    geometry: RayGeometry
    view: View
    variant: str
    layout: str
    params: dict
    access: dict | None = None   #: COUNT_ACCESS=1 builds: words read per buffer
    strategy: str = ""           #: launch strategy (lscem.launch)
    threshold: float | None = None  #: nearest: the threshold used (given or Otsu's)
    tf: TransferFunction | None = None  #: alpha: the transfer function used
    shading: Any = None          #: lscem.Shading where the render was shaded

    @property
    def msamples_per_s(self) -> float:
        return self.samples / (self.kernel_ms * 1e3) if self.kernel_ms > 0 else math.inf


def finish(mode: str, partial: np.ndarray, shaded: bool = False):
    """The display image and the depth map (µm along the ray; NaN where no sample; None
    for average and alpha) from a partial image; shaded nearest: the hit's value times
    its shade factor (the partial's w)."""
    p = partial
    f32 = dict(dtype=np.float32, copy=False)
    if mode in ("mip", "minip"):
        some = p[..., 1] > 0
        img = np.where(some, p[..., 0], 0.0).astype(**f32)
        return img, np.where(some, p[..., 2], np.nan).astype(**f32)
    if mode == "average":
        with np.errstate(invalid="ignore", divide="ignore"):
            img = np.where(p[..., 1] > 0, p[..., 0] / np.maximum(p[..., 1], 1), 0.0)
        return img.astype(**f32), None
    if mode == "nearest":
        hit = p[..., 2] > 0
        val = p[..., 0] * p[..., 3] if shaded else p[..., 0]
        return (np.where(hit, val, 0.0).astype(**f32),
                np.where(hit, p[..., 1], np.nan).astype(**f32))
    return p.copy(), None


#: Opacity per minimum voxel spacing at the top of the default transfer function: rays
#: through the phantom's epithelium saturate within a few slices, as a clinician reading
#: the surface layers wants (and early ray termination then pays).
DEFAULT_TF_OPACITY = 0.3


def subsample_step(size: int) -> int:
    """Stride of the ~2-million-voxel subsample the mode defaults are computed from."""
    return max(1, int(round((size / 2e6) ** (1 / 3))))


def subsample(data: np.ndarray) -> np.ndarray:
    s = subsample_step(data.size)
    return data[::s, ::s, ::s]


def mode_defaults(sub: np.ndarray, spacing) -> dict:
    """Defaults of the mode parameters from a volume's :func:`subsample`: nearest's
    threshold (Otsu's) and alpha's transfer-function window (50th to 99.9th percentile)
    and unit length (the smallest spacing).  One function, so that every rank of an MPI
    render and every session computes the same."""
    from skimage.filters import threshold_otsu

    f = sub.astype(np.float32)
    thr = float(threshold_otsu(f)) if np.ptp(f) > 0 else float(f.max())
    lo, hi = np.percentile(sub, [50.0, 99.9])
    if hi <= lo:
        lo, hi = float(sub.min()), float(sub.max()) + 1.0
    return {"threshold": thr, "tf_lo": float(lo), "tf_hi": float(hi),
            "tf_unit": float(min(spacing))}


def default_tf_from(params: dict, colour: str = "hot") -> TransferFunction:
    """The default transfer function for :func:`mode_defaults` values: a hot ramp for one
    channel; ``colour="grey"`` for each channel of several, so that the channel shows in
    its own colour (a hot ramp's red end times a green channel's colour is black)."""
    return TransferFunction.ramp(params["tf_lo"], params["tf_hi"], opacity=DEFAULT_TF_OPACITY,
                                 unit=params["tf_unit"], colour=colour)


#: The kernels' index widths (kernels/include/sample.h): the linear layout addresses
#: voxels with 32-bit signed offsets, the slice-pair layout its entries and the cubic
#: layout its cells with 32-bit unsigned indices.  A volume past them is refused before
#: anything is allocated.
LINEAR_MAX_VOXELS = 2 ** 31 - 1
PAIR_MAX_ENTRIES = 2 ** 32 - 1
CUBIC_MAX_CELLS = 2 ** 32 - 1

#: What each layout indexes (the unit of its index width) and how.
_INDEX_UNITS = {"linear": ("voxels", "signed"), "pair": ("entries", "unsigned"),
                "cubic": ("cells", "unsigned")}

#: The layouts in the order a refusal names the one that fits: fewest volume reads per
#: sample first (cubic one, pair two, linear eight), what a layout other than linear is
#: asked for.
_PREFERENCE = ("cubic", "pair", "linear")


def layout_needs(shape_zyx, dtype, layout: str, brick: int,
                 channels: int = 1) -> tuple[int, int, int]:
    """(device bytes, index count, index limit) of a volume in ``layout``; ``channels``
    interleaved (kernels/include/channels.h: C values per voxel, C voxel2_t per entry, C
    voxel8_t per cell, and the kernels index those: the count is C times the voxels,
    entries or cells)."""
    nz, ny, nx = (int(s) for s in shape_zyx)
    item = np.dtype(dtype).itemsize
    c = int(channels)
    if layout == "cubic":
        nbytes = CubicBricked.nbytes_for((nz, ny, nx), dtype, brick) * c
        return nbytes, nbytes // (8 * item), CUBIC_MAX_CELLS
    if layout == "pair":
        nbytes = SlicePair.nbytes_for((nz, ny, nx), dtype) * c
        return nbytes, nbytes // (2 * item), PAIR_MAX_ENTRIES
    return nz * ny * nx * item * c, nz * ny * nx * c, LINEAR_MAX_VOXELS


def _size(nbytes: int) -> str:
    return f"{nbytes / 2**30:.2f} GiB" if nbytes >= 2**30 else f"{nbytes / 2**20:.1f} MiB"


def check_layout_fits(rt: Runtime, shape_zyx, dtype, layout: str, brick: int,
                      channels: int = 1) -> int:
    """The device bytes of the volume in ``layout``; RenderError (index widths) or
    MemoryError (device memory) naming what was wrong and the layout, if any, that fits
    (of the others, the one with the fewest reads per sample: cubic, pair, linear)."""
    nz, ny, nx = (int(s) for s in shape_zyx)
    what = f"{nz}x{ny}x{nx} {np.dtype(dtype)}" + (f" x {channels} channels" if channels > 1 else "")
    nbytes, count, limit = layout_needs(shape_zyx, dtype, layout, brick, channels)
    d = rt.device
    room = min(d.max_mem_alloc_size, d.global_mem_size)
    # a CPU device's buffers are host memory, beside the host's own copy of the cubic
    # cells or slice-pair entries: both must fit what the machine has free
    free = _host_available() if _is_cpu(d) else None

    def host_need(layout_, nbytes_):
        return nbytes_ * (1 if layout_ == "linear" else 2)

    def alternative() -> str:
        for other in _PREFERENCE:
            if other == layout:
                continue
            o_bytes, o_count, o_limit = layout_needs(shape_zyx, dtype, other, brick, channels)
            if o_count <= o_limit and o_bytes <= room and (
                    free is None or host_need(other, o_bytes) <= free):
                return (f"the {other} layout fits ({_size(o_bytes)}, "
                        f"{_INDEX_UNITS[other][0]} within its index range): "
                        f"layout={other!r} / --layout {other}")
        return ("no layout fits it on this device: split it over MPI ranks (render --mpi: "
                "each rank holds and indexes only its slab) or render a smaller stack")

    if count > limit:
        unit, bits = _INDEX_UNITS[layout]
        raise RenderError(f"a {what} volume has {count} {unit} in the {layout} layout, more "
                          f"than the kernels' 32-bit {bits} indices address ({limit}); "
                          + alternative())
    if nbytes > room:
        raise MemoryError(f"the {layout} volume buffer of {what} needs {_size(nbytes)}, more "
                          f"than the device {d.name!r} allows ({_size(d.max_mem_alloc_size)} "
                          f"per buffer, {_size(d.global_mem_size)} in all); " + alternative())
    if free is not None and host_need(layout, nbytes) > free:
        host_copy = {"cubic": "the host cells and ", "pair": "the host entries and "}.get(layout, "")
        raise MemoryError(f"the {layout} volume of {what} needs {_size(host_need(layout, nbytes))} "
                          f"of this machine's memory ({host_copy}"
                          f"the CPU device's buffer), more than the {_size(free)} available; "
                          + alternative())
    return nbytes


def _is_cpu(device) -> bool:
    try:
        return bool(device.type & cl.device_type.CPU)
    except Exception:  # noqa: BLE001 - a device that does not say
        return False


def _host_available() -> int | None:
    """MemAvailable from /proc/meminfo in bytes (None where it cannot be read)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


class _DeviceVolume:
    """A volume's buffer on one device in one layout, kept in step with its slices."""

    def __init__(self, rt: Runtime, vol: Volume, layout: str, brick: int):
        self.layout, self.brick = layout, brick
        ny, nx = vol.shape[1:]
        cap = vol.capacity
        #: channels interleaved (a ChannelVolume; kernels/include/channels.h), else None
        self.channels = vol.n_channels if isinstance(vol, ChannelVolume) else None
        nbytes = check_layout_fits(rt, (cap, ny, nx), vol.dtype, layout, brick,
                                   self.channels or 1)
        self.buffer = cl.Buffer(rt.context, cl.mem_flags.READ_ONLY, size=max(nbytes, 16))
        self.nbytes = nbytes
        self.host: CubicBricked | SlicePair | None = None
        self.nz = 0
        self.version = -1
        self.generation = vol.generation
        self.update(rt, vol)

    def update(self, rt: Runtime, vol: Volume) -> None:
        if vol.version == self.version and vol.nz == self.nz:
            return
        with vol.lock:
            if vol.generation != self.generation:      # refilled (Volume.refill): afresh
                self.generation, self.nz, self.host = vol.generation, 0, None
            data, nz, version = vol.data, vol.nz, vol.version
            if self.channels is not None and self.layout != "linear":
                self._update_channels(rt, vol, nz)
            elif self.layout == "cubic":
                if self.host is None or nz < self.nz:
                    if nz >= 2 and vol.capacity == nz:
                        self.host = cubic_from_stack(data, self.brick)
                        cl.enqueue_copy(rt.queue, self.buffer, self.host.cells)
                    else:
                        self.host = CubicBricked(data.shape[1:], vol.capacity, vol.dtype, self.brick)
                        self._append(rt, data[:nz])
                else:
                    self._append(rt, data[self.nz:nz])
            elif self.layout == "pair":
                if self.host is None or nz < self.nz:
                    if nz >= 2 and vol.capacity == nz:
                        self.host = pair_from_stack(data)
                        cl.enqueue_copy(rt.queue, self.buffer, self.host.entries)
                    else:
                        self.host = SlicePair(data.shape[1:], vol.capacity, vol.dtype)
                        self._append(rt, data[:nz])
                else:
                    self._append(rt, data[self.nz:nz])
            else:
                row = int(np.prod(data.shape[1:])) * data.itemsize    # channels: C values a voxel
                lo = 0 if nz < self.nz else self.nz
                if nz > lo:
                    cl.enqueue_copy(rt.queue, self.buffer, np.ascontiguousarray(data[lo:nz]),
                                    dst_offset=lo * row)
            self.nz, self.version = nz, version
        rt.queue.finish()

    def _update_channels(self, rt: Runtime, vol: ChannelVolume, nz: int) -> None:
        """Pair and cubic layouts of a ChannelVolume: one host layout per channel
        (host/layout.py), uploaded interleaved: entry or cell ``i`` of channel ``c`` at
        ``i * C + c`` (kernels/include/channels.h)."""
        C = self.channels
        fresh = self.host is None or nz < self.nz
        if fresh:
            if nz >= 2 and vol.capacity == nz:
                build = cubic_from_stack if self.layout == "cubic" else pair_from_stack
                args = (self.brick,) if self.layout == "cubic" else ()
                self.host = [build(np.ascontiguousarray(vol.channel_data(c)), *args)
                             for c in range(C)]
                cl.enqueue_copy(rt.queue, self.buffer, interleave([h.flat() for h in self.host]))
                return
            shape = vol.shape[1:]
            self.host = [CubicBricked(shape, vol.capacity, vol.dtype, self.brick)
                         if self.layout == "cubic" else SlicePair(shape, vol.capacity, vol.dtype)
                         for _ in range(C)]
            lo = 0
        else:
            lo = self.nz
        touched = set()
        for k in range(lo, nz):
            for c, h in enumerate(self.host):
                touched.add(h.append(vol.channel_data(c)[k]))
        if not touched:
            return
        per = 8 if self.layout == "cubic" else 2
        item = per * C * self.host[0].dtype.itemsize
        if self.layout == "pair":
            ranges = [self.host[0].layer_range(k) for k in sorted(touched)]
        else:
            ranges = [self.host[0].brick_layer_range(bz * self.brick)
                      for bz in sorted({k // self.brick for k in touched})]
        flats = [h.flat() for h in self.host]
        for a, b in ranges:
            cl.enqueue_copy(rt.queue, self.buffer, interleave([f[a:b] for f in flats]),
                            dst_offset=a * item)

    def _append(self, rt: Runtime, slices: np.ndarray) -> None:
        touched = []
        for s in slices:
            touched.append(self.host.append(s))
        if self.layout == "pair":
            # only the entry layers written: slice k completes layer k-1
            item = 2 * self.host.dtype.itemsize
            flat = self.host.flat()
            for k in sorted(set(touched)):
                a, b = self.host.layer_range(k)
                cl.enqueue_copy(rt.queue, self.buffer, flat[a:b], dst_offset=a * item)
            return
        item = 8 * self.host.dtype.itemsize
        flat = self.host.flat()
        for bz in sorted({k // self.brick for k in touched}):
            a, b = self.host.brick_layer_range(bz * self.brick)
            cl.enqueue_copy(rt.queue, self.buffer, flat[a:b], dst_offset=a * item)


@dataclasses.dataclass
class _Job:
    """A validated render request with its fixed geometry and mode values."""

    vol: Volume
    view: View
    mode: str
    geometry: RayGeometry
    values: dict
    cp: np.ndarray
    tf: Any
    threshold: float | None
    transfer: TransferFunction | None
    tf_table: np.ndarray
    shading: Any = None
    #: a ChannelVolume's channels (kernels/include/channels.h), else None
    channels: int | None = None

    @property
    def planes(self) -> int:
        """Partial images a launch writes: one per channel in the grey modes."""
        return self.channels if self.channels and self.mode != "alpha" else 1


def default_preset(rt: Runtime) -> str:
    """The preset a device gets when none is asked for: ``intel-fpga-emu`` where the
    kernels build for INTEL_FPGA (Intel's FPGA emulator; a board loads a binary whose
    sidecar fixes every parameter), else ``pocl``."""
    return "intel-fpga-emu" if rt.target == "INTEL_FPGA" else "pocl"


def _check_z_range(z_range) -> tuple[float, float, int]:
    """(z_lo, z_hi, lo_open) of a render's z_range argument, or a RenderError naming
    what is wrong with it."""
    try:
        vals = tuple(z_range)
    except TypeError:
        raise RenderError(f"z_range must be (z_lo, z_hi) or (z_lo, z_hi, lo_open), "
                          f"got {z_range!r}") from None
    if len(vals) not in (2, 3):
        raise RenderError(f"z_range must be (z_lo, z_hi) or (z_lo, z_hi, lo_open): "
                          f"2 or 3 values, got {len(vals)} ({z_range!r})")
    try:
        lo, hi = float(vals[0]), float(vals[1])
        lo_open = int(vals[2]) if len(vals) == 3 else 0
    except (TypeError, ValueError):
        raise RenderError(f"z_range values must be numbers, got {z_range!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi)) or lo_open not in (0, 1):
        raise RenderError(f"z_range must be finite slice positions with lo_open 0 or 1, "
                          f"got {z_range!r}")
    return lo, hi, lo_open


class Renderer:
    """Ray casting of :class:`Volume` objects on one OpenCL device.

    Parameters
    ----------
    device : str, optional
        Device choice (see :mod:`lscem.runtime`); default the PoCL CPU device.
    variant : {"ndrange", "pipeline"}
        NDRange (one work-item per ray packet) or the single work-item pipeline with
        replicated compute units.  How the pipeline runs depends on the device
        (:mod:`lscem.launch`): with emulated channels on PoCL and other plain devices,
        as concurrent tasks joined by real channels where the kernels build for
        INTEL_FPGA (Intel's FPGA emulator, a board).
    layout : {"auto", "linear", "pair", "cubic"}
        Volume layout on the device (kernels/include/sample.h).  ``linear``: the plain
        stack, eight reads per sample; ``pair``: slice pairs (each entry a voxel and the
        one below it), two reads of two entries per sample, 2x the memory; ``cubic``:
        cubic-bricked, one wide read per sample, about 8x.  ``auto``: linear on CPU
        devices (measured about 2x faster on PoCL than cubic: the cubic buffer is 8x
        larger and defeats the caches), cubic elsewhere (one wide read per sample: what
        cache-less FPGA memory wants).
    preset : str, optional
        Build-parameter preset (:data:`lscem.params.PRESETS`); default
        :func:`default_preset` for the device.
    runtime : Runtime, optional
        Share a context and program cache with other renderers.
    skip : bool
        Empty-space skipping with a per-block table (build parameter ``SKIP``); the image
        is the same, the work less where blocks cannot matter (kernels/include/skip.h).
    binary : path, optional
        A prebuilt program (``.aocx``, ``.xclbin``, or one saved by ``lscem build``) to
        load instead of compiling; its sidecar ``BINARY.json`` fixes variant, layout and
        every build parameter, and a render it cannot serve is an error
        (:mod:`lscem.binary`).
    watchdog_s : float, optional
        Device pipeline only: seconds a frame may take before it counts as stalled
        (default: :data:`lscem.launch.WATCHDOG_MIN_S` plus a margin per sample).
    **build : parameter overrides, e.g. ``BRICK=16``.
    """

    def __init__(self, device: str | None = None, *, variant: str | None = None,
                 layout: str | None = None, preset: str | None = None,
                 runtime: Runtime | None = None, skip: bool = False, binary=None,
                 watchdog_s: float | None = None, **build: Any):
        if watchdog_s is not None and not (watchdog_s > 0 and math.isfinite(watchdog_s)):
            raise RenderError(f"watchdog_s must be a positive number of seconds, got {watchdog_s!r}")
        bin_ = _binary.load(binary) if binary is not None else None
        if bin_ is not None:
            variant, layout = self._binary_choices(bin_, variant, layout, preset, skip, build)
        variant = variant or "ndrange"
        layout = layout or "auto"
        if variant not in VARIANTS:
            raise RenderError(f"unknown variant {variant!r}; choose from {', '.join(VARIANTS)}")
        if layout not in _params.LAYOUTS + ("auto",):
            raise RenderError(f"unknown layout {layout!r}; choose from auto, {', '.join(_params.LAYOUTS)}")
        for k in ("MODE", "VOXEL_TYPE", "LAYOUT", "PERSPECTIVE", "SHADE", "CHANNELS"):
            if k in build:
                raise RenderError(f"{k} is chosen per render (mode=, the volume's dtype, "
                                  f"layout=, the view, shading=, the volume's channels)")
        self.rt = runtime or Runtime(device)
        if layout == "auto":
            layout = "linear" if self.rt.device.type & cl.device_type.CPU else "cubic"
        self.binary = bin_
        if bin_ is not None:
            if bin_.target != self.rt.target:
                raise _binary.BinaryError(
                    f"{bin_.path} was built for {bin_.target or 'emulation'}, but the device "
                    f"{self.rt.info.device!r} builds for {self.rt.target or 'emulation'}")
            self.rt.use_binary(bin_)
            preset = None
        self.preset = preset or default_preset(self.rt)
        self.variant, self.layout = variant, layout
        if bin_ is not None:
            self.base_params = {k: v for k, v in bin_.params.items()
                                if k not in ("MODE", "VOXEL_TYPE", "PERSPECTIVE", "SHADE")}
        else:
            if skip:
                build["SKIP"] = 1
            self.base_params = _params.resolve(
                self.preset, LAYOUT=layout, **{**self.rt.platform_params(), **build})
            if not (self.rt.device.type & cl.device_type.CPU):
                self.base_params["PAIR_READS"] = 0      # misaligned reads: CPUs only
        try:
            self.strategy = _launch.strategy_for(self.rt, variant, **(
                {"watchdog_s": watchdog_s} if variant == "pipeline" and self.rt.target == "INTEL_FPGA"
                else {}))
        except NotImplementedError as e:
            raise RenderError(str(e)) from None
        self.frame_dtype = _frame.device_dtype(self.rt)
        # per-volume caches, dropped (with their device buffers) when the volume is
        self._skip_tables: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
        self._volumes: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
        self._thresholds: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
        self._channel_thresholds: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
        self.last_access: dict | None = None

    @staticmethod
    def _binary_choices(b, variant, layout, preset, skip, build):
        """Variant and layout a binary fixes; asking for others is an error."""
        asked = {"variant": (variant, b.variant), "layout": (layout, b.params["LAYOUT"])}
        bad = [f"{k}={a!r} (the binary has {h!r})" for k, (a, h) in asked.items()
               if a not in (None, "auto", h)]
        if preset is not None:
            bad.append(f"preset={preset!r} (a binary's sidecar fixes every parameter)")
        if skip and b.params["SKIP"] != 1:
            bad.append("skip=True (the binary was built with SKIP=0)")
        bad += [f"{k}={v!r} (the binary has {b.params.get(k)!r})" for k, v in build.items()
                if b.params.get(k) != v]
        if bad:
            raise _binary.BinaryError(f"{b.path} ({b.describe()}) cannot serve "
                                      + ", ".join(bad))
        return b.variant, b.params["LAYOUT"]

    def describe(self) -> dict:
        """How this renderer runs: strategy, build target define, preset, binary."""
        return {**self.strategy.describe(), "variant": self.variant, "layout": self.layout,
                "preset": None if self.binary is not None else self.preset,
                "binary": str(self.binary.path) if self.binary is not None else None}

    @property
    def device_info(self):
        return self.rt.info

    # ------------------------------------------------------------------ helpers
    def params_for(self, mode: str, dtype, perspective: bool = False, shade: bool = False,
                   channels: int = 1) -> dict:
        dt = np.dtype(dtype).name
        if channels > 1 and shade:
            raise RenderError(f"shading takes one channel: {channels} channels would need a "
                              f"gradient per channel, which the kernels do not build "
                              f"(docs/channels.md); render without shading, or one channel")
        if channels > 1 and self.base_params.get("SKIP") == 1:
            raise RenderError(f"empty-space skipping (skip=True, SKIP=1) takes one channel: its "
                              f"block table keys one channel's values; render {channels} "
                              f"channels without it")
        values = _params.resolve(None, **{**self.base_params, "MODE": mode, "VOXEL_TYPE": dt,
                                          "PERSPECTIVE": int(bool(perspective)),
                                          "SHADE": int(bool(shade)),
                                          "CHANNELS": int(channels)})
        if self.binary is not None:
            try:
                self.binary.check_values(values)
            except _binary.BinaryError as e:
                raise RenderError(str(e)) from None
        return values

    def device_volume(self, vol: Volume) -> _DeviceVolume:
        """The volume's buffer on this device, created or brought up to date."""
        dv = self._volumes.get(vol)
        if dv is None:
            dv = self._volumes[vol] = _DeviceVolume(self.rt, vol, self.layout,
                                                    self.base_params["BRICK"])
        else:
            dv.update(self.rt, vol)
        return dv

    def release(self, vol: Volume) -> bool:
        """Drop this renderer's device copy of ``vol`` (its buffer is freed once no
        launch uses it); the next render uploads it again.  Returns whether one was held."""
        return self._volumes.pop(vol, None) is not None

    def release_all(self) -> int:
        """Drop every device copy and skip table this renderer holds (for a long-lived
        renderer that has rendered many volumes: the bench between its rows); returns
        the bytes of the volume copies dropped."""
        n = sum(int(dv.nbytes) for dv in self._volumes.values())
        self._volumes.clear()
        self._skip_tables.clear()
        return n

    def device_bytes(self, vol: Volume) -> int:
        """Bytes of this renderer's device copy of ``vol`` (0: none held)."""
        dv = self._volumes.get(vol)
        return 0 if dv is None else int(dv.nbytes)

    def default_threshold(self, vol: Volume) -> float:
        """Nearest-point threshold when none is given: Otsu's threshold of the volume."""
        cached = self._thresholds.get(vol)
        if cached is None or cached[0] != vol.version:
            cached = self._thresholds[vol] = (
                vol.version, mode_defaults(subsample(vol.data), vol.spacing)["threshold"])
        return cached[1]

    @staticmethod
    def default_tf(vol: Volume, colour: str = "hot") -> TransferFunction:
        """A hot ramp over the 50th to 99.9th percentile of the data (see mode_defaults);
        ``colour="grey"``: a grey one (each channel of several)."""
        return default_tf_from(mode_defaults(subsample(vol.data), vol.spacing), colour)

    # ------------------------------------------------------------------ render
    def render(self, vol: Volume, view: View, mode: str = "mip", *, threshold: float | None = None,
               tf: TransferFunction | None = None, ert: float = ERT_DEFAULT,
               shading=None, z_range: tuple | None = None, colours=None) -> Frame:
        """Render ``vol`` with ``view`` in ``mode``; see :class:`Frame`.

        A :class:`lscem.volume.ChannelVolume` of C channels renders them all in one
        launch (a build with ``CHANNELS = C``, kernels/include/channels.h): the grey modes
        give ``partial`` ``(C, H, W, 4)``, ``image`` and ``depth`` ``(C, H, W)`` (each
        channel its own extremum, average or first hit), alpha one merged ``(H, W, 4)``
        premultiplied RGBA image (every channel classified by its own transfer function,
        times its colour, merged per sample as :func:`lscem.colour.merge_samples`).
        ``threshold`` and ``tf`` are then one per channel (a sequence; a single value or
        None entries: each channel's default), ``threshold`` and ``tf`` of the Frame the
        tuples used, and ``colours`` alpha's ``(C, 3)`` RGB in [0, 1] (default white).

        Parameters
        ----------
        threshold : float, optional
            Nearest-point threshold (data units); default Otsu's.
        tf : TransferFunction, optional
            Alpha mode's transfer function; default :meth:`default_tf`.
        ert : float
            Alpha mode's early-termination opacity (> 1 disables it).
        shading : lscem.Shading, optional
            Gradient shading (alpha and nearest; lscem.shading).
        z_range : (z_lo, z_hi[, lo_open]), optional
            Take only the samples with z_lo (<) <= z <= z_hi (global slices; the lower
            bound open if lo_open, closed when left out): an MPI slab rendered from its
            block with ghost slices.  Default: the volume's own slices.
        """
        if z_range is not None:
            z_range = _check_z_range(z_range)
        job = self.prepare(vol, view, mode, threshold=threshold, tf=tf, ert=ert, shading=shading,
                           colours=colours)
        if vol.nz < 2:
            raise RenderError(f"volume holds {vol.nz} slice(s); rendering needs 2 or more")
        w, h = view.size
        planes = job.planes
        out = cl.Buffer(self.rt.context, cl.mem_flags.READ_WRITE, size=planes * w * h * 16)
        z_lo, z_hi = float(vol.z_offset), float(vol.z_offset + vol.nz - 1)
        lo_open = 1 if vol.z_offset > 0 else 0
        if z_range is not None:
            lo, hi, lo_open = z_range
            if not (z_lo <= lo <= hi <= z_hi):
                raise RenderError(f"z_range {lo:g}..{hi:g} lies outside the volume's slices "
                                  f"{z_lo:g}..{z_hi:g}")
            z_lo, z_hi = lo, hi
        ms = self.launch(job, z_lo, z_hi, lo_open, out)
        partial = np.empty((planes, h, w, 4) if job.channels else (h, w, 4), np.float32)
        cl.enqueue_copy(self.rt.queue, partial, out).wait()
        if job.channels and mode != "alpha":         # one partial image per channel
            done = [finish(mode, partial[c]) for c in range(planes)]
            image = np.stack([d[0] for d in done])
            depth = None if done[0][1] is None else np.stack([d[1] for d in done])
        else:
            if job.channels:
                partial = partial[0]
            image, depth = finish(mode, partial, shaded=job.shading is not None)
        samples = int(sample_ranges(job.geometry, z_lo, z_hi, lo_open, _fix_bits(job.values))[1].sum())
        return Frame(mode=mode, partial=partial, image=image, depth=depth, kernel_ms=ms,
                     samples=samples, geometry=job.geometry, view=view, variant=self.variant,
                     layout=self.layout, params=job.values, access=self.last_access,
                     strategy=self.strategy.name,
                     threshold=(job.threshold if job.channels else float(job.threshold))
                     if job.threshold is not None else None,
                     tf=job.transfer if mode == "alpha" else None, shading=job.shading)

    def prepare(self, vol: Volume, view: View, mode: str, *, threshold=None, tf=None,
                ert: float = ERT_DEFAULT, shading=None, colours=None) -> "_Job":
        """Validate a request and fix everything a launch needs (geometry, mode values)."""
        if not isinstance(vol, Volume):
            raise RenderError(f"render takes a lscem.Volume, got {type(vol).__name__}")
        if not isinstance(view, View):
            raise RenderError(f"render takes a lscem.View, got {type(view).__name__}")
        if mode not in _params.MODES:
            raise RenderError(f"unknown mode {mode!r}; choose from {', '.join(_params.MODES)}")
        gshape = vol.global_shape
        geom = ray_geometry(view, (max(gshape[0], 2),) + gshape[1:], vol.spacing)
        per_ray = geom.max_samples
        if per_ray > MAX_SAMPLES_PER_RAY:
            raise RenderError(
                f"a step of {view.step:g} voxels takes up to {per_ray} samples per ray through "
                f"this volume, more than the limit of {MAX_SAMPLES_PER_RAY} "
                f"(lscem.render.MAX_SAMPLES_PER_RAY): use a larger step")
        total = per_ray * view.size[0] * view.size[1]
        if total > MAX_FRAME_SAMPLES:
            raise RenderError(
                f"{view.size[0]}x{view.size[1]} rays of up to {per_ray} samples make up to "
                f"{total} samples, more than the limit of {MAX_FRAME_SAMPLES} per frame "
                f"(lscem.render.MAX_FRAME_SAMPLES): use a smaller image or a larger step")
        if shading is not None:
            from .shading import SHADED_MODES, Shading

            if not isinstance(shading, Shading):
                raise RenderError(f"shading must be a lscem.Shading, got {type(shading).__name__}")
            if mode not in SHADED_MODES:
                raise RenderError(f"shading applies to {' and '.join(SHADED_MODES)}, not {mode}")
        channels = vol.n_channels if isinstance(vol, ChannelVolume) else None
        values = self.params_for(mode, vol.dtype, perspective=geom.perspective,
                                 shade=shading is not None, channels=channels or 1)
        if values["ON_SLICES"] and self.binary is None and not geom.on_slices:
            # no packet would take the one-slice fetch: the build without its loop
            values = {**values, "ON_SLICES": 0}
        if values["MARCH"] == "fixed":
            limit = 1 << (30 - values["FIX_BITS"])
            if max(gshape) >= limit:
                raise RenderError(
                    f"the fixed-point march (MARCH=fixed, FIX_BITS={values['FIX_BITS']}) holds "
                    f"positions up to {limit} voxels; this volume is {gshape[2]}x{gshape[1]}"
                    f"x{gshape[0]}: build with a smaller FIX_BITS or MARCH=float")
        if channels is not None:
            return self._prepare_channels(vol, view, mode, geom, values, threshold, tf, ert,
                                          colours)
        if colours is not None:
            raise RenderError("colours= is alpha's per-channel colours of a ChannelVolume")
        cp = np.zeros(4, np.float32)
        tf_table = np.zeros((values["TF_SIZE"], 4), np.float32)
        if mode == "nearest":
            if threshold is None:
                threshold = self.default_threshold(vol)
            if not np.isfinite(threshold):
                raise RenderError(f"nearest-point threshold must be finite, got {threshold}")
            cp[2] = threshold
        if mode == "alpha":
            tf = tf or self.default_tf(vol)
            if not isinstance(tf, TransferFunction):
                raise RenderError(f"tf must be a lscem.TransferFunction, got {type(tf).__name__}")
            tf_table = tf.kernel_table(values["TF_SIZE"], geom.dt)
            cp[0], cp[1], cp[3] = tf.lo, tf.scale, ert
        tf_buf = cl.Buffer(self.rt.context, cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR,
                           hostbuf=tf_table)
        return _Job(vol=vol, view=view, mode=mode, geometry=geom, values=values, cp=cp,
                    tf=tf_buf, threshold=threshold, transfer=tf, tf_table=tf_table,
                    shading=shading)

    def _prepare_channels(self, vol: ChannelVolume, view, mode, geom, values, threshold, tf,
                          ert, colours) -> "_Job":
        """The mode values of a ChannelVolume's job: the tf buffer of C tables (alpha:
        each channel's, its colour multiplied in; grey modes: zeros) and then C rows
        (lo, scale, threshold, ert), kernels/include/channels.h; with one channel the
        table and the frame's cp as for a Volume."""
        C = vol.n_channels

        def per_channel(x, what):
            if x is None or not isinstance(x, (list, tuple)):
                return [x] * C
            if len(x) != C:
                raise RenderError(f"{len(x)} {what} for {C} channels: give one per channel "
                                  f"(or one for all)")
            return list(x)

        size = values["TF_SIZE"]
        tables = np.zeros((C, size, 4), np.float32)
        cps = np.zeros((C, 4), np.float32)
        cps[:, 3] = ert
        thresholds = transfers = None
        if mode == "nearest":
            thresholds = per_channel(threshold, "thresholds")
            defaults = None
            for c in range(C):
                if thresholds[c] is None:
                    defaults = defaults or self.default_thresholds(vol)
                    thresholds[c] = defaults[c]
                thresholds[c] = float(thresholds[c])
                if not np.isfinite(thresholds[c]):
                    raise RenderError(f"nearest-point threshold of channel {c} must be finite, "
                                      f"got {thresholds[c]}")
            cps[:, 2] = thresholds
            thresholds = tuple(thresholds)
        elif threshold is not None:
            raise RenderError("threshold applies to mode nearest")
        if mode == "alpha":
            transfers = per_channel(tf, "transfer functions")
            k = np.ones((C, 3)) if colours is None else np.asarray(colours, np.float64)
            if k.shape != (C, 3) or not np.all(np.isfinite(k)) or k.min() < 0 or k.max() > 1:
                raise RenderError(f"colours must be one RGB in [0, 1] per channel: ({C}, 3), "
                                  f"got {np.shape(colours)}")
            for c in range(C):
                t = transfers[c] or default_tf_from(
                    mode_defaults(subsample(vol.channel_data(c)), vol.spacing),
                    "grey" if C > 1 else "hot")
                if not isinstance(t, TransferFunction):
                    raise RenderError(f"tf must be a lscem.TransferFunction, got {type(t).__name__}")
                transfers[c] = t
                tables[c] = t.kernel_table(size, geom.dt)
                tables[c, :, :3] *= k[c].astype(np.float32)   # emission k_c * rgb_c
                cps[c, 0], cps[c, 1] = t.lo, t.scale
            transfers = tuple(transfers)
        elif tf is not None:
            raise RenderError("tf applies to mode alpha")
        if C == 1:
            tf_table, cp = tables[0], cps[0]
        else:
            tf_table, cp = np.concatenate([tables.reshape(-1, 4), cps]), cps[0]
        tf_buf = cl.Buffer(self.rt.context, cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR,
                           hostbuf=np.ascontiguousarray(tf_table))
        return _Job(vol=vol, view=view, mode=mode, geometry=geom, values=values, cp=cp,
                    tf=tf_buf, threshold=thresholds, transfer=transfers, tf_table=tf_table,
                    shading=None, channels=C)

    def default_thresholds(self, vol: ChannelVolume) -> list[float]:
        """Each channel's nearest-point threshold when none is given (Otsu's)."""
        cached = self._channel_thresholds.get(vol)
        if cached is None or cached[0] != vol.version:
            cached = self._channel_thresholds[vol] = (vol.version, [
                mode_defaults(subsample(vol.channel_data(c)), vol.spacing)["threshold"]
                for c in range(vol.n_channels)])
        return list(cached[1])

    def launch(self, job: "_Job", z_lo: float, z_hi: float, lo_open: int, out,
               prev=None, acc: int = 0, wait_for=None, volume: Volume | None = None) -> float:
        """Cast the rays of ``job`` through z in [z_lo, z_hi] (lower bound open if
        ``lo_open``) into the device buffer ``out``; ``prev``/``acc`` accumulate onto a
        previous partial image (see kernels/include/frame.h).  ``volume``: read the
        samples from this part of ``job``'s volume instead (its z_offset placing it; it
        must hold every slice the range's samples touch).  Returns kernel
        milliseconds."""
        vol = job.vol if volume is None else volume
        dv = self.device_volume(vol)
        w, h = job.view.size
        g = job.geometry
        ny, nx = vol.shape[1:]
        nbx = nby = 0
        if self.layout == "cubic":
            host = dv.host[0] if isinstance(dv.host, list) else dv.host   # channels: one each
            nbx, nby = int(host.nb[2]), int(host.nb[1])
        keys, sb = self._skip_table(job) if job.values["SKIP"] else (self._dummy(), (0, 0, 0))
        # the slices actually on the device: another thread may append meanwhile
        frame = _frame.pack(
            p00=g.p00, du=g.ddu if g.perspective else g.du, dv=g.ddv if g.perspective else g.dv,
            dstep=g.dir00 if g.perspective else g.dstep, spacing=g.spacing, n_eye=g.n_eye,
            light=np.append(-np.asarray(g.direction, np.float64),
                            job.shading.opacity_scale if job.shading is not None else 0.0),
            phong=job.shading.phong if job.shading is not None else np.zeros(4),
            cp=job.cp,
            nx=nx, ny=ny, nz=max(dv.nz, 2), z0=vol.z_offset,
            width=w, height=h, lo_open=lo_open, acc=acc,
            z_lo=z_lo, z_hi=z_hi, dt=g.dt, nbx=nbx, nby=nby, sbx=sb[0], sby=sb[1], sbz=sb[2],
            **_frame.clip_fields(g))
        frame_buf = cl.Buffer(self.rt.context, cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR,
                              hostbuf=frame)
        lanes = job.values["LANES"]
        counting = job.values["COUNT_ACCESS"] == 1
        req = _launch.Launch(
            values=job.values,
            buffers={"vol": dv.buffer, "frame": frame_buf, "tf": job.tf, "keys": keys,
                     "prev": prev if prev is not None else self._dummy(), "out": out},
            width=w, height=h,
            steps=packet_steps(g, z_lo, z_hi, lo_open, lanes, _fix_bits(job.values))
            if self.strategy.name == "emulated-pipeline" else 0,
            samples=int(sample_ranges(g, z_lo, z_hi, lo_open, _fix_bits(job.values))[1].sum())
            if self.strategy.name == "device-pipeline" else 0,
            wait_for=wait_for)
        counts = self._counts(self.strategy.counter_slots(req) if counting else 0)
        ms = self.strategy.run(req, counts)
        self.last_access = self._read_counts(counts, job.values) if counting else None
        return ms

    def _skip_table(self, job: "_Job"):
        """The block-key buffer of skip.h for this volume, mode and mode values (cached)."""
        from .skipping import block_keys, block_ranges

        vol, values = job.vol, job.values
        block = values["SKIP_BLOCK"]
        state = (vol.version, vol.nz, block)
        tables = self._skip_tables.get(vol)
        if tables is None or tables["state"] != state:
            data = vol.data if vol.nz >= 2 else np.concatenate([vol.data, vol.data])
            tables = self._skip_tables[vol] = {"state": state, "ranges": block_ranges(data, block)}
        lo, hi = tables["ranges"]
        kkey = (job.mode, job.cp.tobytes(), job.tf_table.tobytes() if job.mode == "alpha" else b"")
        if kkey not in tables:
            key = block_keys(job.mode, lo, hi, tf_table=job.tf_table, tf_lo=float(job.cp[0]),
                             tf_scale=float(job.cp[1]))
            buf = cl.Buffer(self.rt.context, cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR,
                            hostbuf=key)
            nbz, nby, nbx = key.shape
            tables[kkey] = (buf, (nbx, nby, nbz))
        return tables[kkey]

    def _counts(self, n_slots: int):
        """A zeroed counter buffer of n_slots x 4 ulong (COUNT_ACCESS), or a dummy."""
        if n_slots == 0:
            return self._dummy()
        buf = cl.Buffer(self.rt.context, cl.mem_flags.READ_WRITE, size=32 * n_slots)
        # waited for: the device pipeline's stages run on queues of their own
        cl.enqueue_fill_buffer(self.rt.queue, buf, np.uint64(0), 0, 32 * n_slots).wait()
        return buf

    def _read_counts(self, buf, values) -> dict:
        host = np.empty(buf.size // 8, np.uint64)
        cl.enqueue_copy(self.rt.queue, host, buf).wait()
        t = host.reshape(-1, 4).sum(axis=0)
        vsize = _params.VOXEL_TYPES[values["VOXEL_TYPE"]]
        return {"volume_words": int(t[0]), "volume_reads": int(t[1]),
                "volume_bytes": int(t[0]) * vsize, "tf_words": int(t[2]),
                "framebuffer_words": int(t[3]),
                "bytes": int(t[0]) * vsize + 4 * int(t[2]) + 4 * int(t[3])}

    def _dummy(self):
        if not hasattr(self, "_dummy_buf"):
            self._dummy_buf = cl.Buffer(self.rt.context, cl.mem_flags.READ_ONLY, size=16)
        return self._dummy_buf


def _fix_bits(values: dict) -> int | None:
    """FIX_BITS where the build marches in fixed point, else None."""
    return values["FIX_BITS"] if values.get("MARCH") == "fixed" else None


def sample_ranges(geom: RayGeometry, z_lo: float, z_hi: float, lo_open: int,
                  fix_bits: int | None = None):
    """(first sample, samples) per ray inside [0,nx-1] x [0,ny-1] x [z_lo, z_hi] and the
    clip, each (H, W) int64: a float64 model of ray.h's float bounds, or, with
    ``fix_bits`` (MARCH=fixed), exactly the kernel's integer decision
    (ray_samples_fixed); perspective rays with each ray's own step."""
    if fix_bits is not None:
        return _fixed_sample_ranges(geom, z_lo, z_hi, lo_open, int(fix_bits))
    if geom.perspective:
        p32, d32 = _rays32(geom)
        p, d = p32.astype(np.float64), d32.astype(np.float64)
    else:
        p, d = geom.origins(), geom.steps()
    nmin = np.full(p.shape[:2], -np.inf)
    nmax = np.full(p.shape[:2], np.inf)
    nx, ny, _ = geom.dims
    bounds = [(0.0, nx - 1.0, 0), (0.0, ny - 1.0, 0), (z_lo, z_hi, lo_open)]
    for a, (lo, hi, lopen) in enumerate(bounds):
        nmin, nmax = _axis_range(p[..., a], d[..., a], lo, hi, nmin, nmax, lopen)
    nmin, nmax = _clip_ranges(geom, p, d, nmin, nmax)
    cnt = nmax - nmin + 1
    ok = np.isfinite(cnt) & (cnt > 0)
    return np.where(ok, nmin, 0).astype(np.int64), np.where(ok, cnt, 0).astype(np.int64)


def _steps32(geom: RayGeometry) -> np.ndarray:
    """Each ray's step as the kernels compute it in float32 (ray.h): the frame's dstep,
    or, perspective, ray.h's ray_dir: (dir00 + px*ddu) + py*ddv scaled to dt."""
    f32 = np.float32
    if not geom.perspective:
        return np.broadcast_to(np.asarray(geom.dstep, np.float64).astype(f32),
                               (geom.height, geom.width, 3))
    c = {k: np.asarray(getattr(geom, k), np.float64).astype(f32)
         for k in ("dir00", "ddu", "ddv", "spacing")}
    px = np.arange(geom.width, dtype=f32)[None, :, None]
    py = np.arange(geom.height, dtype=f32)[:, None, None]
    d = (c["dir00"] + px * c["ddu"]) + py * c["ddv"]
    m = d * c["spacing"]
    k = f32(geom.dt) / np.sqrt((m[..., 0] * m[..., 0] + m[..., 1] * m[..., 1]) + m[..., 2] * m[..., 2])
    return d * k[..., None]


def _rays32(geom: RayGeometry):
    """(sample-0 positions, steps), (H, W, 3) float32 each, as the kernels compute them
    (ray.h: ray_origin, or perspective: p00 + n_eye * D)."""
    f32 = np.float32
    d32 = _steps32(geom)
    g4 = {k: np.asarray(getattr(geom, k), np.float64).astype(f32) for k in ("p00", "du", "dv")}
    if geom.perspective:
        return g4["p00"] + f32(geom.n_eye) * d32, d32
    px = np.arange(geom.width, dtype=f32)[None, :, None]
    py = np.arange(geom.height, dtype=f32)[:, None, None]
    return (g4["p00"] + px * g4["du"]) + py * g4["dv"], d32


def _axis_range(pa, d, lo, hi, nmin, nmax, lopen=0):
    """lo (<) <= pa + n d <= hi narrows [nmin, nmax] (float64; d per ray or one for
    all; hi may be inf)."""
    d = np.broadcast_to(d, np.shape(pa))
    with np.errstate(divide="ignore", invalid="ignore"):
        x, y = (lo - pa) / d, (hi - pa) / d
    up_mn = np.floor(x) + 1 if lopen else np.ceil(x)
    dn_mx = np.ceil(x) - 1 if lopen else np.floor(x)
    inside = ((pa > lo) if lopen else (pa >= lo)) & (pa <= hi)
    mn = np.where(d > 0, up_mn, np.where(d < 0, np.ceil(y), np.where(inside, -np.inf, np.inf)))
    mx = np.where(d > 0, np.floor(y), np.where(d < 0, dn_mx, np.where(inside, np.inf, -np.inf)))
    return np.maximum(nmin, mn), np.minimum(nmax, mx)


def _clip_ranges(geom: RayGeometry, p, d, nmin, nmax):
    """ray.h's clip_range on the float64 model: the box, then each plane."""
    if geom.clip_box is not None:
        for a in range(3):
            nmin, nmax = _axis_range(p[..., a], d[..., a], geom.clip_box[0][a],
                                     geom.clip_box[1][a], nmin, nmax)
    for a, b, c, e in np.asarray(geom.planes).reshape(-1, 4):
        s = a * p[..., 0] + b * p[..., 1] + c * p[..., 2]
        ds = a * d[..., 0] + b * d[..., 1] + c * d[..., 2]
        nmin, nmax = _axis_range(s, ds, e, np.inf, nmin, nmax)
    return nmin, nmax


_FIX_LIMIT = 1 << 30


def _fixed_sample_ranges(geom: RayGeometry, z_lo, z_hi, lo_open, fix_bits):
    """The fixed-point march's sample ranges, in int64: sample-0 positions from the
    kernel's float32 arithmetic ((p00 + px*du) + py*dv), scaled by 2^fix_bits and
    rounded to nearest even, clamped to +-2^30; each ray's step likewise; per axis the n
    with lo (<) <= P + n*D <= hi, by floor division; the clip on the float positions."""
    f32 = np.float32
    one = float(1 << fix_bits)
    p32, d32 = _rays32(geom)
    P = np.clip(np.rint(p32.astype(np.float64) * one), -_FIX_LIMIT, _FIX_LIMIT).astype(np.int64)
    D = np.broadcast_to(np.rint(d32.astype(np.float64) * one).astype(np.int64), P.shape)
    big = 1_000_000_000
    nmin = np.full(P.shape[:2], -big, np.int64)
    nmax = np.full(P.shape[:2], big, np.int64)
    nx, ny, _ = geom.dims
    zl = int(np.rint(float(f32(z_lo)) * one))
    zh = int(np.rint(float(f32(z_hi)) * one))
    for a, (lo, hi, lopen) in enumerate([(0, (nx - 1) << fix_bits, 0),
                                        (0, (ny - 1) << fix_bits, 0), (zl, zh, lo_open)]):
        d, pa = D[..., a], P[..., a]
        dd = np.where(d == 0, 1, d)
        up_mn = (lo - pa) // dd + 1 if lopen else -((pa - lo) // dd)
        dn_mx = -((pa - lo) // dd) - 1 if lopen else (lo - pa) // dd
        inside = ((pa > lo) if lopen else (pa >= lo)) & (pa <= hi)
        mn = np.where(d > 0, up_mn, np.where(d < 0, -((pa - hi) // dd), np.where(inside, -big, big)))
        mx = np.where(d > 0, (hi - pa) // dd, np.where(d < 0, dn_mx, np.where(inside, big, -big)))
        nmin = np.maximum(nmin, mn)
        nmax = np.minimum(nmax, mx)
    # the clip, on the float positions (ray_samples_fixed)
    cmin, cmax = _clip_ranges(geom, p32.astype(np.float64), d32.astype(np.float64),
                              np.full(nmin.shape, -np.inf), np.full(nmin.shape, np.inf))
    nmin = np.maximum(nmin, np.clip(cmin, -big, big).astype(np.int64))
    nmax = np.minimum(nmax, np.clip(cmax, -big, big).astype(np.int64))
    ok = nmax >= nmin
    return np.where(ok, nmin, 0), np.where(ok, nmax - nmin + 1, 0)


def packet_steps(geom: RayGeometry, z_lo: float, z_hi: float, lo_open: int, lanes: int,
                 fix_bits: int | None = None) -> int:
    """Upper bound of the steps any packet of ``lanes`` adjacent pixels takes: the span
    of the union of its lanes' sample ranges, which also bounds a packet whose lanes
    start each at its own sample (kernels/include/march.h).  Sizes the emulated sample
    channel; a wrong bound raises ChannelError, never more."""
    n0, cnt = sample_ranges(geom, z_lo, z_hi, lo_open, fix_bits)
    h, w = cnt.shape
    pw = -(-w // lanes) * lanes
    big = np.iinfo(np.int64).max // 4
    lo = np.full((h, pw), big, np.int64)
    hi = np.full((h, pw), -big, np.int64)
    lo[:, :w] = np.where(cnt > 0, n0, big)
    hi[:, :w] = np.where(cnt > 0, n0 + cnt, -big)
    span = hi.reshape(h, -1, lanes).max(axis=2) - lo.reshape(h, -1, lanes).min(axis=2)
    span = np.where(span > 0, span, 0)
    return int(span.max(initial=0)) + 2     # +2: float32 vs float64 rounding at each end


