"""The benchmarks: render (PoCL), native C, transfers, program build, empty kernel,
accumulative update.  Each is a :class:`lscem.bench.lifecycle.Benchmark`.

:class:`Context` holds what benchmarks share: one OpenCL runtime, renderers per
configuration, generated phantom volumes, the reference cache and the native baseline.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import time
from typing import Any

import numpy as np

from . import model as _model
from .lifecycle import (Benchmark, Outcome, ReferenceCache, Validation, compare_partials, value_tolerance,
                        row_stride)

__all__ = ["Context", "Dataset", "RenderBench", "NativeBench", "TransferBench", "BuildBench",
           "EmptyKernelBench", "AccumulateBench", "PhantomBench", "PHANTOM_LABEL", "FLOPS_PER_SAMPLE", "view_name",
           "POCL_LABEL", "NATIVE_LABEL"]

POCL_LABEL = "CPU emulation (PoCL)"
NATIVE_LABEL = "native C (CPU)"
PHANTOM_LABEL = "host CPU (NumPy/SciPy)"

#: Estimated float operations per sample (for arithmetic intensity): trilinear
#: (7 lerps a*(1-t)+b*t at 4 flops, 3 fractions), the march (3 adds), compositing
#: (mip/minip/average/nearest: 1; alpha: TF index 3, 4-component lerp 12, weight 2,
#: accumulate 8).
FLOPS_PER_SAMPLE = {"mip": 35, "minip": 35, "average": 35, "nearest": 35, "alpha": 59}

_VIEWS = {(0.0, 0.0, 0.0): "axis", (30.0, 20.0, 0.0): "oblique"}


def view_name(rotate) -> str:
    r = tuple(float(a) for a in rotate)
    return _VIEWS.get(r, "rot" + ",".join(f"{a:g}" for a in r))


def shape_name(shape) -> str:
    return "x".join(str(int(s)) for s in shape)


@dataclasses.dataclass
class Dataset:
    key: tuple
    stack: np.ndarray
    volume: Any
    spacing: tuple
    tf: Any
    threshold: float


class Context:
    """Shared state of one benchmark run."""

    def __init__(self, device: str | None = None, *, validate_budget: int | None = 2_000_000,
                 progress=None, runtime=None):
        import lscem
        from lscem.runtime import Runtime

        self.lscem = lscem
        self.rt = runtime or Runtime(device)
        self.device = device
        self.validate_budget = validate_budget
        self.refs = ReferenceCache()
        self.progress = progress or (lambda s: None)
        self._renderers: dict = {}
        self._datasets: dict = {}
        self._native = None
        self._native_error: str | None = None
        self._prepared: dict = {}

    # ---------------------------------------------------------------- inputs
    def dataset(self, shape, dtype) -> Dataset:
        shape = tuple(int(s) for s in shape)
        dt = np.dtype(dtype)
        key = ("phantom", shape, dt.name)
        ds = self._datasets.get(key)
        if ds is None:
            from lscem.phantom import PHANTOM_SPACING
            from lscem.render import Renderer

            t = time.perf_counter()
            from lscem.phantom import phantom

            stack = phantom(shape, dtype=dt)
            vol = self.lscem.Volume(stack, PHANTOM_SPACING)
            r = self.renderer("ndrange", "cubic")
            ds = Dataset(key, stack, vol, PHANTOM_SPACING, Renderer.default_tf(vol),
                         float(r.default_threshold(vol)))
            self._datasets[key] = ds
            self.progress(f"generated phantom {shape_name(shape)} {dt.name} "
                          f"in {time.perf_counter() - t:.1f} s")
        return ds

    def renderer(self, variant, layout, preset="pocl", skip=False, **overrides):
        from lscem.render import Renderer

        key = (variant, layout, preset, bool(skip), tuple(sorted(overrides.items())))
        r = self._renderers.get(key)
        if r is None:
            kw = dict(overrides)
            if not skip:
                r = Renderer(variant=variant, layout=layout, preset=preset, runtime=self.rt, **kw)
            else:
                from lscem.params import PARAMS

                try:           # the keyword the brief names
                    r = Renderer(variant=variant, layout=layout, preset=preset, runtime=self.rt,
                                 skip=True, **kw)
                except (TypeError, ValueError):
                    if "SKIP" not in PARAMS:  # or a build parameter SKIP=1
                        raise
                    r = Renderer(variant=variant, layout=layout, preset=preset, runtime=self.rt,
                                 SKIP=1, **kw)
            self._renderers[key] = r
        return r

    def release_device_memory(self) -> int:
        """Drop every cached renderer's device copies (between rows: the datasets stay,
        each row uploads what it renders again, untimed; without this a full suite holds
        a copy of every dataset in every layout and renderer it used, and the 24 GiB
        machine runs out before the end).  Returns the bytes dropped."""
        return sum(r.release_all() for r in self._renderers.values())

    def native(self):
        """The native baseline, or raise NativeUnavailable (the reason is kept)."""
        from .native import NativeUnavailable, load

        if self._native is None and self._native_error is None:
            try:
                self._native = load()
            except NativeUnavailable as e:
                self._native_error = str(e)
        if self._native is None:
            raise NativeUnavailable(self._native_error)
        return self._native

    def native_description(self) -> dict:
        try:
            return self.native().describe()
        except Exception as e:
            return {"unavailable": str(e)}

    def prepared(self, ds: Dataset):
        p = self._prepared.get(ds.key)
        if p is None:
            p = self._prepared[ds.key] = self.native().prepare(ds.stack)
        return p

    def reference(self, ds: Dataset, view, mode, geometry, stride, *, ert, shading=None):
        kw: dict = {} if shading is None else {"shading": shading}
        if mode == "nearest":
            kw["threshold"] = ds.threshold
        if mode == "alpha":
            kw["tf"] = ds.tf
            kw["ert"] = ert if ert <= 1 else None
        return self.refs.get(ds.key, ds.stack, ds.spacing, view, mode, geometry, stride, **kw)


def _msps(samples, e) -> dict:
    def f(ms):
        return samples / (ms * 1e3) if ms and ms > 0 else None

    return {"median": f(e.get("median")), "min": f(e.get("max")), "max": f(e.get("min")),
            "unit": "Msamples/s"}


_FRAME_FIELDS = {"mode", "partial", "image", "depth", "kernel_ms", "samples", "geometry",
                 "view", "variant", "layout", "params"}


def _frame_extras(frame) -> dict:
    """Attributes a Frame has beyond the documented ones (skipping statistics...)."""
    out = {}
    for k, v in vars(frame).items():
        if k in _FRAME_FIELDS or k.startswith("_"):
            continue
        if isinstance(v, (int, float, str, bool, type(None))):
            out[k] = v
        elif isinstance(v, dict):
            out[k] = {str(a): (b.item() if hasattr(b, "item") else b) for a, b in v.items()
                      if isinstance(b, (int, float, str, bool, np.generic))}
        elif isinstance(v, np.generic):
            out[k] = v.item()
    return out


def ray_sample_counts(geom, z_lo: float, z_hi: float) -> np.ndarray:
    """Samples per ray by the rule of kernels/include/ray.h, in float32 (closed bounds)."""
    f = np.float32
    px = np.arange(geom.width, dtype=f)[None, :]
    py = np.arange(geom.height, dtype=f)[:, None]
    big = f(1e9)
    nmin = np.full((geom.height, geom.width), -big, f)
    nmax = np.full((geom.height, geom.width), big, f)
    nx, ny, _ = geom.dims
    bounds = [(0.0, nx - 1.0), (0.0, ny - 1.0), (z_lo, z_hi)]
    for a, (lo, hi) in enumerate(bounds):
        p = (f(geom.p00[a]) + px * f(geom.du[a])) + py * f(geom.dv[a])
        d = f(geom.dstep[a])
        lo, hi = f(lo), f(hi)
        if d > 0:
            mn, mx = np.ceil((lo - p) / d), np.floor((hi - p) / d)
        elif d < 0:
            mx, mn = np.floor((lo - p) / d), np.ceil((hi - p) / d)
        else:
            inside = (p >= lo) & (p <= hi)
            mn = np.where(inside, -big, big).astype(f)
            mx = np.where(inside, big, -big).astype(f)
        nmin = np.maximum(nmin, np.clip(mn, -big, big))
        nmax = np.minimum(nmax, np.clip(mx, -big, big))
    return np.where(nmax >= nmin, nmax.astype(np.int64) - nmin.astype(np.int64) + 1, 0)


def access_summary(access: dict, samples: int, mode: str) -> dict:
    """Bytes per sample and arithmetic intensity from a frame's access counts.

    ``access`` is the renderer's flat dict (``volume_words``, ``volume_reads``,
    ``volume_bytes``, ``tf_words``, ``framebuffer_words``, ``bytes`` total), or maps buffer
    names to dicts with ``bytes``/``words``."""
    if isinstance(access.get("bytes"), (int, float, np.integer)):
        s = max(int(samples), 1)
        total = float(access["bytes"])
        words = float(sum(v for k, v in access.items() if str(k).endswith("_words")))
        out = {"counts": {k: (int(v) if isinstance(v, (int, np.integer)) else v)
                          for k, v in access.items()},
               "bytes": total, "words": words, "bytes_per_sample": total / s,
               "words_per_sample": words / s, "flops_per_sample": FLOPS_PER_SAMPLE[mode],
               "arithmetic_intensity": FLOPS_PER_SAMPLE[mode] / (total / s) if total else None,
               "unit": "bytes; flops/byte"}
        if "volume_reads" in access:
            out["volume_reads_per_sample"] = float(access["volume_reads"]) / s
        if "volume_bytes" in access:
            out["volume_bytes_per_sample"] = float(access["volume_bytes"]) / s
        return out
    total_bytes = 0.0
    total_words = 0.0
    per = {}
    for name, v in access.items():
        if isinstance(v, dict):
            b = float(v.get("bytes", 0) or 0)
            w = float(v.get("words", 0) or 0)
        else:
            b, w = float(v), 0.0
            if str(name).endswith("_words") or str(name) == "words":
                b, w = 0.0, float(v)
        total_bytes += b
        total_words += w
        per[str(name)] = {"bytes": b, "words": w}
    s = max(int(samples), 1)
    bps = total_bytes / s
    return {"per_buffer": per, "bytes": total_bytes, "words": total_words,
            "bytes_per_sample": bps, "words_per_sample": total_words / s,
            "flops_per_sample": FLOPS_PER_SAMPLE[mode],
            "arithmetic_intensity": FLOPS_PER_SAMPLE[mode] / bps if bps > 0 else None,
            "unit": "bytes; flops/byte"}


class RenderBench(Benchmark):
    """One frame of a Renderer configuration; kernel time from profiling events."""

    kind = "render"

    @property
    def label(self) -> str:
        """What the figure is: CPU emulation on PoCL, or on another runtime (named)."""
        platform = self.ctx.rt.info.platform
        return POCL_LABEL if "Portable Computing Language" in platform else \
            f"CPU emulation ({platform})"

    def __init__(self, ctx: Context, *, variant="ndrange", layout="cubic", mode="mip",
                 dtype="uint16", shape=(32, 256, 256), size=(256, 256), rotate=(30, 20, 0),
                 preset="pocl", skip=False, overrides=None, ert=None, group="matrix",
                 series=None, x=None, x_label=None, name=None, volume=None, depth=None,
                 view_kw=None, shade=False):
        from lscem.render import ERT_DEFAULT

        self.view_kw = dict(view_kw or {})      # e.g. {"perspective": 40.0}
        self.shade = bool(shade)                # gradient shading (lscem.Shading defaults)
        self.ctx = ctx
        self.variant, self.layout, self.mode = variant, layout, mode
        self.dtype = np.dtype(dtype).name
        self.shape, self.size = tuple(shape), tuple(size)
        self.rotate = tuple(float(a) for a in rotate)
        self.preset, self.skip = preset, bool(skip)
        self.overrides = dict(overrides or {})
        self.ert = ERT_DEFAULT if ert is None else float(ert)
        self.group, self.series, self.x, self.x_label = group, series, x, x_label
        self.depth = depth
        suffix = "".join([f"/{preset}" if preset != "pocl" else "",
                          "".join(f"/{k}={v}" for k, v in sorted(self.overrides.items())),
                          "/skip" if skip else "", f"/ert={self.ert:g}" if ert is not None else "",
                          f"/depth={depth}" if depth else "",
                          "".join(f"/{k}={v:g}" for k, v in sorted(self.view_kw.items())),
                          "/shade" if self.shade else ""])
        self.name = name or (f"{variant}/{layout}/{mode}/{self.dtype}/{shape_name(self.shape)}/"
                             f"{shape_name(self.size)}/{view_name(self.rotate)}{suffix}")

    def params(self) -> dict:
        return {"variant": self.variant, "layout": self.layout, "mode": self.mode,
                "dtype": self.dtype, "shape": list(self.shape), "size": list(self.size),
                "rotate": list(self.rotate), "preset": self.preset, "skip": self.skip,
                "overrides": self.overrides, "ert": self.ert, "depth": self.depth,
                "view": self.view_kw, "shade": self.shade, "volume": "phantom"}

    def generate(self):
        lscem = self.ctx.lscem
        self.ds = self.ctx.dataset(self.shape, self.dtype)
        self.vol = self.ds.volume
        self.stack = self.ds.stack
        if self.depth:
            self.stack = self.ds.stack[: self.depth]
            self.vol = lscem.Volume(self.stack, self.ds.spacing)
        self.view = lscem.View(rotate=self.rotate, size=self.size, **self.view_kw)
        self.shading = lscem.Shading() if self.shade else None
        self.r = self.ctx.renderer(self.variant, self.layout, self.preset, self.skip,
                                   **self.overrides)

    def execute(self) -> Outcome:
        kw: dict = {"ert": self.ert}
        if self.mode == "nearest":
            kw["threshold"] = self.ds.threshold
        if self.mode == "alpha":
            kw["tf"] = self.ds.tf
        if self.shading is not None:
            kw["shading"] = self.shading
        t = time.perf_counter()
        f = self.r.render(self.vol, self.view, self.mode, **kw)
        wall = (time.perf_counter() - t) * 1e3
        return Outcome(f.partial, {"kernel_ms": f.kernel_ms, "wall_ms": wall}, {"frame": f})

    def validate(self, o: Outcome) -> Validation:
        f = o.extra["frame"]
        h = self.size[1]
        stride = row_stride(f.samples, h, self.ctx.validate_budget)
        if self.depth:
            key_ds = dataclasses.replace(self.ds, key=self.ds.key + ("depth", self.depth),
                                         stack=self.stack)
        else:
            key_ds = self.ds
        ref, info = self.ctx.reference(key_ds, self.view, self.mode, f.geometry, stride,
                                       ert=self.ert, shading=self.shading)
        v = compare_partials(self.mode, f.partial[::stride], ref, self.dtype,
                             strict_counts=not self.skip,
                             tol_rel=value_tolerance(f.geometry.dims, f.geometry.perspective))
        v.details.update(row_stride=stride, rows_validated=int(ref.shape[0]),
                         reference_samples=int(info["samples"]),
                         ambiguous_rays=int(info["ambiguous"]))
        return v

    def report(self, entry, validation, reps):
        entry["params"]["group_series"] = self.series
        if self.series is not None:
            entry.update(series=self.series, x=self.x, x_label=self.x_label)
        if not reps:
            return entry
        f = reps[0].extra["frame"]
        from lscem import params as P

        entry["samples"] = int(f.samples)
        entry["rays"] = int(self.size[0] * self.size[1])
        entry["launch"] = self.r.describe()
        entry["defines"] = dict(f.params)
        entry["build_options"] = P.build_options(f.params)
        g = f.geometry
        entry["geometry"] = {"p00": list(map(float, g.p00)), "du": list(map(float, g.du)),
                             "dv": list(map(float, g.dv)), "dstep": list(map(float, g.dstep)),
                             "dt_um": float(g.dt), "dims_xyz": list(g.dims)}
        entry["msamples_per_s"] = _msps(f.samples, entry)
        extras = _frame_extras(f)
        if extras:
            entry["frame_extras"] = extras
        counted = None
        access = getattr(f, "access", None)
        if access:
            acc = access_summary(access, f.samples, self.mode)
            entry["access"] = acc
            counted = acc["bytes"]
        entry["model"] = _model.predict_all(samples=int(f.samples), rays=entry["rays"],
                                            mode=self.mode, layout=self.layout,
                                            dtype=self.dtype, counted_bytes=counted)
        entry["volume_layout"] = layout_summary(self.r, self.vol, f)
        return entry


def layout_summary(r, vol, f) -> dict:
    """What the frame's layout costs: device bytes of the volume buffer and per voxel
    (and against the raw volume), and the volume reads and words one sample makes (the
    kernel's loop table, kernels/raycast_pipeline.loops.json; the instrumented build
    counts them: the access rows)."""
    layout = f.layout
    nbytes = int(r.device_volume(vol).nbytes)
    voxels = int(vol.capacity) * int(vol.shape[1]) * int(vol.shape[2])
    reads, per_read = _model.volume_reads(layout)
    if layout == "linear" and f.params.get("PAIR_READS") == 1 and vol.dtype != np.float32:
        reads, per_read = reads // 2, per_read * 2     # sample.h: CPU builds' paired reads
    fetches = 7 if f.shading is not None else 1
    return {"layout": layout, "device_bytes": nbytes,
            "bytes_per_voxel": nbytes / voxels if voxels else None,
            "memory_vs_raw": nbytes / (voxels * vol.dtype.itemsize) if voxels else None,
            "reads_per_sample": reads * fetches, "words_per_sample": reads * per_read * fetches}


class NativeBench(Benchmark):
    """The native C baseline on the same rays (linear layout)."""

    kind = "native"
    label = NATIVE_LABEL

    def __init__(self, ctx: Context, *, mode="mip", dtype="uint16", shape=(32, 256, 256),
                 size=(256, 256), rotate=(30, 20, 0), vectorised=True, threads=0, ert=None,
                 group="native", series=None, x=None, x_label=None, narrow=False):
        from lscem.render import ERT_DEFAULT

        self.ctx = ctx
        self.mode, self.dtype = mode, np.dtype(dtype).name
        self.shape, self.size = tuple(shape), tuple(size)
        self.rotate = tuple(float(a) for a in rotate)
        self.vectorised, self.threads = bool(vectorised), int(threads)
        self.narrow = bool(narrow) and self.vectorised      # the 8-lane path on AVX-512
        self.ert = ERT_DEFAULT if ert is None else float(ert)
        self.group, self.series, self.x, self.x_label = group, series, x, x_label
        sched = ("vector8" if self.narrow else "vector") if vectorised else "scalar"
        self.name = (f"native-{sched}/linear/{mode}/{self.dtype}/{shape_name(self.shape)}/"
                     f"{shape_name(self.size)}/{view_name(self.rotate)}"
                     + (f"/threads={threads}" if threads else "")
                     + (f"/ert={self.ert:g}" if ert is not None else ""))

    def params(self) -> dict:
        return {"variant": "native-vector" if self.vectorised else "native-scalar",
                "layout": "linear", "mode": self.mode, "dtype": self.dtype,
                "shape": list(self.shape), "size": list(self.size), "rotate": list(self.rotate),
                "vectorised": self.vectorised, "narrow": self.narrow, "threads": self.threads,
                "ert": self.ert, "volume": "phantom"}

    def generate(self):
        from lscem.params import PARAMS
        from lscem.view import ray_geometry

        lscem = self.ctx.lscem
        self.nat = self.ctx.native()
        self.ds = self.ctx.dataset(self.shape, self.dtype)
        self.view = lscem.View(rotate=self.rotate, size=self.size)
        self.geom = ray_geometry(self.view, self.ds.volume.global_shape, self.ds.spacing)
        self.cp = self.tf_table = None
        if self.mode == "alpha":
            tf = self.ds.tf
            self.tf_table = tf.kernel_table(PARAMS["TF_SIZE"].default, self.geom.dt)
            self.cp = np.array([tf.lo, tf.scale, 0.0, self.ert], np.float32)
        self.buf = self.ctx.prepared(self.ds)
        nz = self.ds.stack.shape[0]
        self.samples = int(ray_sample_counts(self.geom, 0.0, float(nz - 1)).sum())

    def execute(self) -> Outcome:
        t = time.perf_counter()
        out, ms = self.nat.render(self.buf, self.geom, self.mode, cp=self.cp,
                                  tf_table=self.tf_table, threads=self.threads,
                                  vectorised=self.vectorised, narrow=self.narrow)
        wall = (time.perf_counter() - t) * 1e3
        return Outcome(out, {"kernel_ms": ms, "wall_ms": wall})

    def validate(self, o: Outcome) -> Validation:
        stride = row_stride(self.samples, self.size[1], self.ctx.validate_budget)
        ref, info = self.ctx.reference(self.ds, self.view, self.mode, self.geom, stride,
                                       ert=self.ert)
        v = compare_partials(self.mode, o.output[::stride], ref, self.dtype,
                             tol_rel=value_tolerance(self.geom.dims))
        v.details.update(row_stride=stride, rows_validated=int(ref.shape[0]),
                         reference_samples=int(info["samples"]))
        return v

    def report(self, entry, validation, reps):
        if self.series is not None:
            entry.update(series=self.series, x=self.x, x_label=self.x_label)
        if reps:
            entry["samples"] = self.samples
            entry["rays"] = int(self.size[0] * self.size[1])
            entry["msamples_per_s"] = _msps(self.samples, entry)
            entry["native"] = self.nat.describe()
        return entry


class TransferBench(Benchmark):
    """Host-to-device upload of a volume buffer or device-to-host download of an image,
    timed by the copy's profiling event (apart from any kernel)."""

    kind = "transfer"
    group = "overhead"
    metric = "transfer_ms"

    def __init__(self, ctx: Context, *, direction="upload", what="linear", shape=(32, 256, 256),
                 dtype="uint16", size=(256, 256)):
        self.ctx, self.direction, self.what = ctx, direction, what
        self.shape, self.dtype, self.size = tuple(shape), np.dtype(dtype).name, tuple(size)
        tag = shape_name(self.shape) + "/" + self.dtype if direction == "upload" else \
            shape_name(self.size) + "/float4"
        self.name = f"transfer/{direction}/{what}/{tag}"

    def params(self):
        return {"direction": self.direction, "what": self.what, "shape": list(self.shape),
                "dtype": self.dtype, "size": list(self.size)}

    def generate(self):
        import pyopencl as cl

        if self.direction == "upload":
            ds = self.ctx.dataset(self.shape, self.dtype)
            if self.what == "cubic":
                from lscem.layout import cubic_from_stack
                from lscem.params import PRESETS

                t = time.perf_counter()
                self.host = cubic_from_stack(ds.stack, PRESETS["pocl"]["BRICK"]).cells
                self.layout_ms = (time.perf_counter() - t) * 1e3
            elif self.what == "pair":
                from lscem.layout import pair_from_stack

                t = time.perf_counter()
                self.host = pair_from_stack(ds.stack).entries
                self.layout_ms = (time.perf_counter() - t) * 1e3
            else:
                self.host = np.ascontiguousarray(ds.stack)
                self.layout_ms = None
        else:
            w, h = self.size
            self.host = np.random.default_rng(0).random((h, w, 4)).astype(np.float32)
            self.layout_ms = None
        self.buf = cl.Buffer(self.ctx.rt.context, cl.mem_flags.READ_WRITE, size=self.host.nbytes)
        if self.direction == "download":
            cl.enqueue_copy(self.ctx.rt.queue, self.buf, self.host).wait()
        self.back = np.empty_like(self.host)

    def execute(self):
        import pyopencl as cl

        q = self.ctx.rt.queue
        t = time.perf_counter()
        if self.direction == "upload":
            ev = cl.enqueue_copy(q, self.buf, self.host)
        else:
            ev = cl.enqueue_copy(q, self.back, self.buf)
        ev.wait()
        wall = (time.perf_counter() - t) * 1e3
        return Outcome(None, {"transfer_ms": (ev.profile.end - ev.profile.start) * 1e-6,
                              "wall_ms": wall})

    def validate(self, o):
        import pyopencl as cl

        if self.direction == "upload":
            cl.enqueue_copy(self.ctx.rt.queue, self.back, self.buf).wait()
        ok = bool(np.array_equal(self.back, self.host))
        return Validation(ok, 0.0 if ok else 1.0, "round trip equal (0) or not (1)", 0.0,
                          {"bytes": int(self.host.nbytes)}, "" if ok else "round trip differs")

    def report(self, entry, validation, reps):
        if reps:
            entry["bytes"] = int(self.host.nbytes)
            med = entry["median"]
            entry["gb_per_s"] = self.host.nbytes / (med * 1e6) if med else None
            if self.layout_ms is not None:
                entry[f"{self.what}_layout_build_ms"] = self.layout_ms
            if self.direction == "upload":
                voxels = int(np.prod(self.shape))
                entry["bytes_per_voxel"] = self.host.nbytes / voxels
        return entry


_BUILD_SCRIPT = r"""
import json, sys, time
from lscem.runtime import Runtime
from lscem import params as P
spec = json.loads(sys.argv[1])
rt = Runtime(spec["device"])
vals = P.resolve("pocl", **spec["values"])
t = time.perf_counter()
prg = rt.program(spec["file"], vals)
ms = (time.perf_counter() - t) * 1e3
print(json.dumps({"build_ms": ms, "kernels": sorted(k.function_name for k in prg.all_kernels())}))
"""


class BuildBench(Benchmark):
    """Program build time of a kernel file: ``warm`` in-process with a fresh Runtime
    (PoCL's on-disk kernel cache may hit), ``cold`` in a subprocess with the cache off."""

    kind = "build"
    group = "overhead"
    metric = "build_ms"

    def __init__(self, ctx, *, file="raycast_ndrange.cl", cold=False, mode="mip",
                 layout="cubic", dtype="uint16"):
        self.ctx, self.file, self.cold = ctx, file, bool(cold)
        self.values = {"MODE": mode, "LAYOUT": layout, "VOXEL_TYPE": dtype}
        self.name = f"build/{'cold' if cold else 'warm'}/{file}/{mode}/{layout}/{dtype}"
        self.expected = {"raycast"} if "ndrange" in file else {
            "ray_setup", "sample_fetch", "composite", "write_out"}

    def params(self):
        return {"file": self.file, "cold": self.cold, **self.values}

    def execute(self):
        if self.cold:
            with tempfile.TemporaryDirectory() as d:
                env = dict(os.environ, POCL_KERNEL_CACHE="0", POCL_CACHE_DIR=d)
                spec = json.dumps({"device": self.ctx.device, "values": self.values,
                                   "file": self.file})
                t = time.perf_counter()
                r = subprocess.run([sys.executable, "-c", _BUILD_SCRIPT, spec], env=env,
                                   capture_output=True, text=True, timeout=600)
                wall = (time.perf_counter() - t) * 1e3
                if r.returncode != 0:
                    raise RuntimeError(f"cold build subprocess failed: {r.stderr.strip()[-500:]}")
                res = json.loads(r.stdout.strip().splitlines()[-1])
                return Outcome(None, {"build_ms": res["build_ms"], "subprocess_wall_ms": wall},
                               {"kernels": set(res["kernels"])})
        from lscem import params as P
        from lscem.runtime import Runtime

        rt = Runtime(self.ctx.device)
        vals = P.resolve("pocl", **self.values)
        t = time.perf_counter()
        prg = rt.program(self.file, vals)
        ms = (time.perf_counter() - t) * 1e3
        return Outcome(None, {"build_ms": ms},
                       {"kernels": {k.function_name for k in prg.all_kernels()}})

    def validate(self, o):
        ok = self.expected <= o.extra["kernels"]
        return Validation(ok, 0.0 if ok else 1.0, "kernels present (0) or missing (1)", 0.0,
                          {"kernels": sorted(o.extra["kernels"])},
                          "" if ok else f"kernels missing: {self.expected - o.extra['kernels']}")


_EMPTY_SRC = "__kernel void empty(__global int* out, const int v) { if (get_global_id(0) == 0) out[0] = v; }\n"


class EmptyKernelBench(Benchmark):
    """Launch overhead: ``launches`` enqueues of a trivial kernel, each waited for.
    ``launch_ms``: host time per enqueue-to-completion; ``device_ms``: profiling end -
    start; ``queue_ms``: profiling start - queued."""

    kind = "empty-kernel"
    group = "overhead"
    metric = "launch_ms"

    def __init__(self, ctx, *, launches=50, global_size=1):
        self.ctx, self.launches, self.gs = ctx, int(launches), int(global_size)
        self.name = f"empty-kernel/global={global_size}"
        self._n = 0

    def params(self):
        return {"launches": self.launches, "global_size": self.gs}

    def generate(self):
        import pyopencl as cl

        ctx = self.ctx.rt.context
        self.k = cl.Kernel(cl.Program(ctx, _EMPTY_SRC).build(), "empty")
        self.out = cl.Buffer(ctx, cl.mem_flags.READ_WRITE, size=4)

    def execute(self):
        import pyopencl as cl

        q = self.ctx.rt.queue
        self._n += 1
        v = np.int32(self._n)
        launch, dev, queued = [], [], []
        for _ in range(self.launches):
            t = time.perf_counter()
            ev = self.k(q, (self.gs,), None, self.out, v)
            ev.wait()
            launch.append((time.perf_counter() - t) * 1e3)
            dev.append((ev.profile.end - ev.profile.start) * 1e-6)
            queued.append((ev.profile.start - ev.profile.queued) * 1e-6)
        res = np.zeros(1, np.int32)
        cl.enqueue_copy(q, res, self.out).wait()
        med = lambda a: float(np.median(a))  # noqa: E731
        return Outcome(None, {"launch_ms": med(launch), "device_ms": med(dev),
                              "queue_ms": med(queued)}, {"value": int(res[0]), "expect": self._n})

    def validate(self, o):
        ok = o.extra["value"] == o.extra["expect"]
        return Validation(ok, 0.0 if ok else 1.0, "kernel wrote its value (0) or not (1)", 0.0,
                          {}, "" if ok else "the empty kernel did not run")


class AccumulateBench(Benchmark):
    """Accumulative update: the time of ``Accumulator.update()`` compositing ``chunk``
    new slices onto a volume that already holds ``depth - chunk`` (lscem.accumulate)."""

    kind = "accumulate"
    group = "scaling-depth"
    label = POCL_LABEL

    def __init__(self, ctx, *, depth, chunk=8, variant="ndrange", layout="cubic", mode="mip",
                 dtype="uint16", shape=(32, 256, 256), size=(256, 256), rotate=(30, 20, 0)):
        self.ctx, self.depth, self.chunk = ctx, int(depth), int(chunk)
        self.variant, self.layout, self.mode = variant, layout, mode
        self.dtype, self.shape, self.size = np.dtype(dtype).name, tuple(shape), tuple(size)
        self.rotate = tuple(float(a) for a in rotate)
        self.series, self.x, self.x_label = "accumulative update", self.depth, "depth (slices)"
        self.full_render = False
        self.name = (f"accumulate/{variant}/{layout}/{mode}/{self.dtype}/{shape_name(shape)}/"
                     f"{shape_name(size)}/{view_name(self.rotate)}/depth={depth}/chunk={chunk}")

    def params(self):
        return {"variant": self.variant, "layout": self.layout, "mode": self.mode,
                "dtype": self.dtype, "shape": list(self.shape), "size": list(self.size),
                "rotate": list(self.rotate), "depth": self.depth, "chunk": self.chunk}

    def generate(self):
        from lscem.accumulate import Accumulator  # ImportError: the suite skips it

        self.Accumulator = Accumulator
        lscem = self.ctx.lscem
        self.ds = self.ctx.dataset(self.shape, self.dtype)
        self.view = lscem.View(rotate=self.rotate, size=self.size)
        self.r = self.ctx.renderer(self.variant, self.layout)

    def execute(self):
        lscem = self.ctx.lscem
        st = self.ds.stack
        vol = lscem.Volume.growing(st.shape[1:], self.shape[0], st.dtype, self.ds.spacing)
        first = max(self.depth - self.chunk, 2)
        for k in range(first):
            vol.append(st[k])
        kw: dict = {}
        if self.mode == "nearest":
            kw["threshold"] = self.ds.threshold
        if self.mode == "alpha":
            kw["tf"] = self.ds.tf
        acc = self.Accumulator(self.r, vol, self.view, self.mode, **kw)
        try:
            acc.update()
            for k in range(first, self.depth):
                vol.append(st[k])
            t = time.perf_counter()
            res = acc.update()
            wall = (time.perf_counter() - t) * 1e3
        finally:
            close = getattr(acc, "close", None)
            if close:
                close()
        if getattr(res, "full_render", False):
            self.full_render = True
        out = getattr(res, "partial", None)
        if out is None:
            out = getattr(res, "image", None)
        self._vol = vol
        return Outcome(out, {"kernel_ms": float(res.kernel_ms), "wall_ms": wall})

    def validate(self, o):
        if o.output is None:
            return Validation(True, 0.0, "not compared (update result has no image)", 0.0, {},
                              "")
        kw: dict = {}
        if self.mode == "nearest":
            kw["threshold"] = self.ds.threshold
        if self.mode == "alpha":
            kw["tf"] = self.ds.tf
        f = self.r.render(self._vol, self.view, self.mode, **kw)
        ref = f.partial if np.asarray(o.output).ndim == 3 else f.image
        got = np.asarray(o.output)
        tol = value_tolerance(f.geometry.dims, f.geometry.perspective)
        if got.ndim == 2:
            err = float(np.max(np.abs(got - ref))) / (4095.0 if self.dtype == "uint16" else 1.0)
            ok = err <= tol
            return Validation(ok, err, "fraction of value range vs full render", tol, {},
                              "" if ok else "accumulated image differs from a full render")
        v = compare_partials(self.mode, got, ref, self.dtype, strict_counts=False, tol_rel=tol)
        v.details["against"] = "full re-render of the same slices (itself validated)"
        return v

    def report(self, entry, validation, reps):
        entry.update(series=self.series, x=self.x, x_label=self.x_label)
        entry["full_render"] = self.full_render
        return entry


class PhantomBench(Benchmark):
    """Phantom generation on the host: ``lscem.phantom.phantom_slice`` of slices spread
    over the depth (every stratum of the model: superficial, spinous, basal/papillae,
    lamina propria) of a ``shape`` volume at the default spacing.  ``slice_ms``: mean time
    per slice; ``slices_per_s`` and ``volume_s`` (shape[0] slices) in the entry.  The
    per-volume state (cell layout, basement membrane; cached) is built in ``generate`` and
    timed there as ``state_ms``, so the reps time the per-slice work an emulator replays."""

    kind = "phantom"
    group = "overhead"
    label = PHANTOM_LABEL
    metric = "slice_ms"

    def __init__(self, ctx=None, *, shape=(40, 1024, 1024), slices=4, seed=0):
        self.ctx, self.shape, self.seed = ctx, tuple(int(s) for s in shape), int(seed)
        n = max(1, min(int(slices), self.shape[0]))
        self.slices = sorted({round(i * (self.shape[0] - 1) / max(1, n - 1)) for i in range(n)})
        self.name = f"phantom build/slice/{shape_name(self.shape[1:])}/of {shape_name(self.shape)}"
        self.state_ms = None

    def params(self):
        from lscem.phantom import PHANTOM_SPACING, PHANTOM_VERSION

        return {"shape": list(self.shape), "spacing": list(PHANTOM_SPACING), "slices": self.slices,
                "seed": self.seed, "dtype": "uint16", "phantom_version": PHANTOM_VERSION}

    def generate(self):
        import importlib

        ph = importlib.import_module("lscem.phantom")
        t = time.perf_counter()
        ph._state(self.shape, ph.PHANTOM_SPACING, self.seed)
        self.state_ms = (time.perf_counter() - t) * 1e3

    def execute(self):
        from lscem.phantom import phantom_slice

        times, outs = {}, []
        for k in self.slices:
            t = time.perf_counter()
            outs.append(phantom_slice(k, self.shape, seed=self.seed))
            times[f"slice{k}_ms"] = (time.perf_counter() - t) * 1e3
        times["slice_ms"] = float(np.mean(list(times.values())))
        return Outcome(np.stack(outs), times)

    def validate(self, o):
        from lscem.phantom import phantom_slice

        ny, nx = self.shape[1:]
        ok = o.output.shape == (len(self.slices), ny, nx) and o.output.dtype == np.uint16 \
            and int(o.output.max()) <= 4095
        # the contract an emulator relies on: a slice on its own is the same bit for bit
        again = phantom_slice(self.slices[-1], self.shape, seed=self.seed)
        same = bool(np.array_equal(again, o.output[-1]))
        ok = ok and same
        return Validation(ok, 0.0 if ok else 1.0, "slices valid and reproducible (0) or not (1)",
                          0.0, {"reproducible": same},
                          "" if ok else "phantom slice has the wrong shape/range or is not reproducible")

    def report(self, entry, validation, reps):
        from lscem.phantom import PHANTOM_VERSION

        med = entry.get("median")
        entry["phantom_version"] = PHANTOM_VERSION
        entry["state_ms"] = self.state_ms
        if med:
            entry["slices_per_s"] = 1e3 / med
            entry["volume_s"] = med * self.shape[0] / 1e3
        return entry
