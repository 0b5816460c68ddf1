"""The accumulative live image against its goal (issue 16): one whole acquisition.

:class:`LiveUpdateBench` appends the slices of a phantom one at a time to a growing
volume and runs :meth:`lscem.accumulate.Accumulator.update` after each, as a session's
render thread does, with the default renderer (the device's default layout and preset)
and the accumulator's default device ring.  Each repetition is one acquisition; its
reported time is the median update's kernel time over slices 2..N (profiling events:
every kernel of the update), and the entry keeps every update's kernel and wall time
besides:

* ``early_ms`` / ``late_ms``   median kernel ms of updates 2-6 and of the last five
* ``flatness``                 late / early (the goal: <= 1.1, cost flat in depth)
* ``full_ms``                  a full re-render of all N slices, same view, same run
* ``full_over_update``         full_ms / the median update (the goal: >= 30)
* ``device_bytes``             what the live image holds on the device (the ring)
* ``read_ms``                  median wall time of update() minus its kernel: launch,
                               upload of the new slice, read-back of the image

Validation: the last update's partial image against the float64 reference of all N
slices (:mod:`lscem.reference`, exact sample positions; every k-th row of a large frame,
as the render benchmarks), with the sample counts exact.  Not against the float32 full
re-render: with MARCH=float that one drifts along its ~1000-step rays (up to 3e-3 of the
range at 1024² oblique on the phantom), while the accumulated image restarts the march
at each slab and stays closer to the exact positions; the difference is kept as
``validation.details.vs_full_render``.
"""

from __future__ import annotations

import statistics
import time

import numpy as np

from .benchmarks import POCL_LABEL, shape_name, view_name
from .lifecycle import Benchmark, Outcome, compare_partials, row_stride, value_range

__all__ = ["LiveUpdateBench"]


def _max_diff(a: np.ndarray, b: np.ndarray) -> float:
    """Largest |a - b| of the values (partial x) where b took a sample."""
    some = b[..., 1] > 0
    return float(np.max(np.abs(a[..., 0][some] - b[..., 0][some]), initial=0.0))


class LiveUpdateBench(Benchmark):
    kind = "accumulate-live"
    group = "accumulate-goal"
    label = POCL_LABEL

    def __init__(self, ctx, *, shape=(40, 1024, 1024), size=(1024, 1024), mode="mip",
                 rotate=(0, 0, 0), dtype="uint16", device="ring"):
        self.ctx, self.shape, self.size, self.mode = ctx, tuple(shape), tuple(size), mode
        self.rotate, self.dtype, self.device = tuple(float(a) for a in rotate), dtype, device
        self.name = (f"accumulate-live/{mode}/{dtype}/{shape_name(self.shape)}/"
                     f"{shape_name(self.size)}/{view_name(self.rotate)}/{device}")

    def params(self):
        return {"mode": self.mode, "dtype": self.dtype, "shape": list(self.shape),
                "size": list(self.size), "rotate": list(self.rotate), "device": self.device}

    def generate(self):
        from lscem.accumulate import Accumulator
        from lscem.render import Renderer

        lscem = self.ctx.lscem
        self.Accumulator = Accumulator
        self.ds = self.ctx.dataset(self.shape, self.dtype)
        self.view = lscem.View(rotate=self.rotate, size=self.size)
        self.r = Renderer(runtime=self.ctx.rt)          # the default layout and preset
        self._kw = ({"threshold": self.ds.threshold} if self.mode == "nearest" else
                    {"tf": self.ds.tf} if self.mode == "alpha" else {})

    def execute(self):
        lscem = self.ctx.lscem
        st = self.ds.stack
        vol = lscem.Volume.growing(st.shape[1:], st.shape[0], st.dtype, self.ds.spacing)
        acc = self.Accumulator(self.r, vol, self.view, self.mode, device=self.device, **self._kw)
        kernel, wall = [], []
        try:
            for k in range(st.shape[0]):
                vol.append(st[k])
                t = time.perf_counter()
                up = acc.update()
                wall.append(1e3 * (time.perf_counter() - t))
                kernel.append(float(up.kernel_ms))
            held = acc.device_bytes
        finally:
            acc.close()
        full = self.r.render(vol, self.view, self.mode, **self._kw)
        self.r.release(vol)
        upd = kernel[1:]
        med = statistics.median(upd)
        early, late = statistics.median(kernel[1:6]), statistics.median(kernel[-5:])
        times = {"kernel_ms": med, "early_ms": early, "late_ms": late,
                 "full_ms": float(full.kernel_ms)}
        extra = {"update_kernel_ms": kernel, "update_wall_ms": wall, "device_bytes": held,
                 "flatness": late / early, "full_over_update": float(full.kernel_ms) / med,
                 "read_ms": statistics.median(w - k for w, k in zip(wall[1:], upd)),
                 "full_frame": full}
        return Outcome(up.partial, times, extra)

    def validate(self, o):
        full = o.extra["full_frame"]
        stride = row_stride(full.samples, self.size[1], self.ctx.validate_budget)
        from lscem.render import ERT_DEFAULT

        ref, info = self.ctx.reference(self.ds, self.view, self.mode, full.geometry, stride,
                                       ert=ERT_DEFAULT)
        v = compare_partials(self.mode, o.output[::stride], ref, self.dtype, strict_counts=True)
        v.details.update(row_stride=stride, rows_validated=int(ref.shape[0]),
                         against="the float64 reference of all slices (lscem.reference)",
                         vs_full_render=_max_diff(o.output, full.partial) / value_range(self.dtype))
        return v

    def report(self, entry, validation, reps):
        entry["layout"] = self.r.layout
        if not reps:
            return entry

        def med(key):
            return statistics.median(float(r.extra[key]) for r in reps)

        for key in ("early_ms", "late_ms", "full_ms"):
            entry[key] = statistics.median(r.times[key] for r in reps)
        for key in ("flatness", "full_over_update", "read_ms"):
            entry[key] = med(key)
        entry["device_bytes"] = int(reps[-1].extra["device_bytes"])
        entry["update_kernel_ms"] = [r.extra["update_kernel_ms"] for r in reps]
        entry["update_wall_ms"] = [r.extra["update_wall_ms"] for r in reps]
        entry["goals"] = {"median update <= 5 ms": entry["median"] <= 5.0,
                          "late / early <= 1.1": entry["flatness"] <= 1.1,
                          "full / update >= 30": entry["full_over_update"] >= 30}
        return entry

    def same(self, a, b):
        return True         # each repetition is a new acquisition; validated on the first
