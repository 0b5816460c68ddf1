"""The benchmark lifecycle, shared by the suite and the tests.

Every benchmark goes through the same five steps (STYLE.md pattern 12), driven by
:func:`run_benchmark`:

1. ``generate()``  build the input (volume, view, transfer function, reference), untimed;
2. ``execute()``   one run, returning an :class:`Outcome` (output array and times in ms);
3. ``validate(outcome)``  compare the first run's output with the reference: a
   :class:`Validation`.  A benchmark whose first run fails validation is *not timed*:
   its entry has status ``"invalid"`` and no repetitions;
4. ``collect``     ``warmup`` untimed and ``reps`` timed runs; each repetition's output must
   equal the validated one (else status ``"unstable"``);
5. ``report(...)`` the record entry (a dict: parameters, every repetition with its unit,
   median/min/max, the validation, the model's prediction).

Render benchmarks validate against :func:`lscem.reference.reference_render` (float64
SciPy) on the same float32 ray parameters.  Large frames are validated on every k-th row
(k a power of two, so that the float32 ray origins ``p00 + px*du + (k*q)*dv`` are bit
for bit those of the full frame); the entry records k.

Tolerances, on the phantom's noisy data: the kernel marches by repeated float32
additions, the reference samples at exact positions, so a value differs by
|gradient| x position error (up to ~1e-4 voxel after 1000 steps).  Scalar modes: the
finished image within ``TOL_REL`` of the value range (``value_tolerance``: more for
perspective views and volumes wider than 512 voxels) and the sample counts exact;
nearest: on ``TOL_FLIP`` of the rays the hit may differ, in whether there is one or in
which sample it is (a value within rounding of the threshold), the values compared where
both hit the same sample; alpha: ``TOL_ALPHA`` absolute in premultiplied RGBA (early termination
leaves at most 1 - ert = 1/512 of transmittance).
"""

from __future__ import annotations

import dataclasses
import math
import statistics
import time
from typing import Any, Callable

import numpy as np

__all__ = ["Outcome", "Validation", "Benchmark", "run_benchmark", "compare_partials",
           "ReferenceCache", "PairedBench", "row_stride", "summarise", "TOL_REL", "TOL_REL_PERSPECTIVE",
           "TOL_ALPHA", "TOL_FLIP", "TOL_REL_WIDE", "value_tolerance", "nearest_flips"]

#: Value tolerance, relative to the data range.  The kernels march by float32 addition
#: (the FPGA design's additions-only loop); on the shot-noise phantom, rays of ~1000 steps
#: through 1024x1024x40 drift far enough for 6e-4 of the range (2.4 of 4095 grey levels),
#: while the tests' smooth volumes stay under 2e-5.
TOL_REL = 1e-3
#: Perspective views: each ray's step is its own float32 vector, rounded in set-up, and
#: the drift over a ray grows with it (measured 1.16e-3 of the range, 64x512x512 phantom,
#: 512^2, 40 degrees).
TOL_REL_PERSPECTIVE = 2e-3
TOL_ALPHA = 3e-3
TOL_FLIP = 2e-3
#: Volumes wider than 512 voxels along x or y: float32 positions there have half the
#: resolution (ulp 6.1e-5 voxel between 512 and 1024), and the float march's samples lie
#: further from the exact positions.  Measured on the 40x1024x1024 phantom, 1024^2
#: oblique (30, 20) MIP: 2.5e-3 of the range for the kernels (every layout, variant and
#: packet width), the same 2.5e-3 for the native C baseline's independently written
#: float32 march, 1.2e-7 for the kernels' fixed-point march (MARCH=fixed) against its
#: reference.
TOL_REL_WIDE = 4e-3


def value_tolerance(dims_xyz, perspective: bool = False) -> float:
    """The scalar modes' value tolerance for a frame of a volume of ``dims_xyz`` voxels."""
    tol = TOL_REL_PERSPECTIVE if perspective else TOL_REL
    if max(int(dims_xyz[0]), int(dims_xyz[1])) > 512:
        tol = max(tol, TOL_REL_WIDE)
    return tol


@dataclasses.dataclass
class Outcome:
    """One execution: its output and its times (ms; ``times[metric]`` is the one reported)."""

    output: Any
    times: dict
    extra: dict = dataclasses.field(default_factory=dict)


@dataclasses.dataclass
class Validation:
    """Result of comparing one output with the reference."""

    ok: bool
    error: float                 #: the error measure below, in its unit
    unit: str                    #: what ``error`` is (e.g. "fraction of value range")
    tolerance: float
    details: dict = dataclasses.field(default_factory=dict)
    reason: str = ""

    def as_dict(self) -> dict:
        d = dataclasses.asdict(self)
        return d


class Benchmark:
    """Base class of a benchmark; subclasses fill in the lifecycle steps."""

    name = "benchmark"
    kind = "generic"
    group = "misc"
    label = "CPU emulation (PoCL)"
    metric = "kernel_ms"

    def params(self) -> dict:
        return {}

    def generate(self) -> None:
        pass

    def execute(self) -> Outcome:
        raise NotImplementedError

    def validate(self, outcome: Outcome) -> Validation:
        raise NotImplementedError

    def same(self, a: Outcome, b: Outcome) -> bool:
        """Whether a repetition's output equals the validated one."""
        if a.output is None or b.output is None:
            return True
        return bool(np.array_equal(np.asarray(a.output), np.asarray(b.output), equal_nan=True))

    def report(self, entry: dict, validation: Validation, reps: list[Outcome]) -> dict:
        """Add benchmark-specific fields (samples, model...) to ``entry``."""
        return entry


def summarise(values) -> dict:
    v = [float(x) for x in values]
    if not v:
        return {"median": None, "min": None, "max": None, "mean": None, "stdev": None, "n": 0}
    return {"median": statistics.median(v), "min": min(v), "max": max(v),
            "mean": statistics.fmean(v), "stdev": statistics.stdev(v) if len(v) > 1 else 0.0,
            "n": len(v)}


def run_benchmark(b: Benchmark, *, reps: int = 5, warmup: int = 1,
                  progress: Callable[[str], None] | None = None) -> dict:
    """Run ``b`` through the lifecycle; return its record entry (never raises for a
    benchmark's own failure: the entry then has status "error" and the message)."""
    entry = {"name": b.name, "kind": b.kind, "group": b.group, "label": b.label,
             "params": b.params(), "metric": b.metric, "unit": getattr(b, "unit", "ms"),
             "status": "ok"}
    t0 = time.perf_counter()
    try:
        b.generate()
        first = b.execute()
        val = b.validate(first)
        entry["validation"] = val.as_dict()
        if not val.ok:
            entry["status"] = "invalid"
            entry["reps"] = []
            entry.update(summarise([]))
            if progress:
                progress(f"INVALID {b.name}: {val.reason}")
            return b.report(entry, val, [])
        for _ in range(warmup):
            b.execute()
        outs = [b.execute() for _ in range(reps)]
        if not all(b.same(first, o) for o in outs):
            entry["status"] = "unstable"
        entry["reps"] = [o.times[b.metric] for o in outs]
        entry.update(summarise(entry["reps"]))
        others = sorted({k for o in outs for k in o.times} - {b.metric})
        entry["other_times"] = {k: {"unit": "ms", "reps": [o.times.get(k) for o in outs],
                                    **summarise([o.times[k] for o in outs if k in o.times])}
                                for k in others}
        entry = b.report(entry, val, outs)
    except Exception as e:  # a broken benchmark must not end the suite
        entry["status"] = "error"
        entry["error"] = f"{type(e).__name__}: {e}"
        entry.setdefault("reps", [])
        if progress:
            progress(f"ERROR {b.name}: {entry['error']}")
    entry["bench_wall_s"] = round(time.perf_counter() - t0, 3)
    return entry


class PairedBench(Benchmark):
    """Two validated benchmarks timed alternately (A B, B A, ...), so that load from
    other processes hits both alike; the metric is the per-pair time ratio A/B."""

    kind = "paired"
    group = "goals"
    metric = "ratio"
    unit = "A/B time ratio"

    def __init__(self, a: Benchmark, b: Benchmark, name: str | None = None):
        self.a, self.b = a, b
        self.name = name or f"pair/{a.name}/vs/{b.name}"
        self.label = f"{a.label} vs {b.label}"
        self._flip = False

    def params(self):
        return {"a": self.a.name, "b": self.b.name, "a_params": self.a.params(),
                "b_params": self.b.params()}

    def generate(self):
        self.a.generate()
        self.b.generate()

    def execute(self):
        self._flip = not self._flip
        if self._flip:
            oa, ob = self.a.execute(), self.b.execute()
        else:
            ob, oa = self.b.execute(), self.a.execute()
        ta, tb = oa.times[self.a.metric], ob.times[self.b.metric]
        return Outcome(None, {"ratio": ta / tb if tb > 0 else math.inf, "a_ms": ta, "b_ms": tb},
                       {"a": oa, "b": ob})

    def validate(self, o):
        va, vb = self.a.validate(o.extra["a"]), self.b.validate(o.extra["b"])
        ok = va.ok and vb.ok
        return Validation(ok, max(va.error, vb.error), "max of both", max(va.tolerance, vb.tolerance),
                          {"a": va.as_dict(), "b": vb.as_dict()},
                          "" if ok else f"A: {va.reason} B: {vb.reason}")

    def report(self, entry, validation, reps):
        if reps:
            ea = self.a.report({"params": self.a.params(), "median": entry["other_times"]["a_ms"]["median"],
                                "min": entry["other_times"]["a_ms"]["min"],
                                "max": entry["other_times"]["a_ms"]["max"]},
                               validation, [o.extra["a"] for o in reps])
            entry["a_samples"] = ea.get("samples")
            entry["a_msamples_per_s"] = ea.get("msamples_per_s")
            samples_b = getattr(self.b, "samples", None)
            if samples_b:
                med = entry["other_times"]["b_ms"]["median"]
                entry["b_msamples_per_s"] = samples_b / (med * 1e3) if med else None
        return entry


# ---------------------------------------------------------------- render validation
def value_range(dtype) -> float:
    return {np.dtype(np.uint8): 255.0, np.dtype(np.uint16): 4095.0}.get(np.dtype(dtype), 1.0)


def _finish(mode: str, p: np.ndarray) -> np.ndarray:
    from lscem.reference import reference_finish

    return np.asarray(reference_finish(mode, p), dtype=np.float64)


def nearest_flips(got: np.ndarray, ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest's rays that hit differently in two partial images: (hit in one only,
    both hit but on another sample, told by the hit depth n * dt -- equal to float32
    rounding for the same sample, a whole step apart otherwise)."""
    hit_g, hit_r = got[..., 2] > 0, ref[..., 2] > 0
    same = np.isclose(got[..., 1], ref[..., 1], rtol=1e-5, atol=1e-4)
    return hit_g != hit_r, hit_g & hit_r & ~same


def compare_partials(mode: str, got: np.ndarray, ref: np.ndarray, dtype, *,
                     strict_counts: bool = True, tol_rel: float = TOL_REL) -> Validation:
    """Validate a partial image (H, W, 4) against the reference's (same rays).

    ``strict_counts``: mip/minip/average sample counts must match exactly (else only
    whether a ray has samples at all: empty-space skipping may composite fewer).
    ``tol_rel``: the scalar modes' value tolerance (:data:`TOL_REL`)."""
    got = np.asarray(got, np.float64)
    ref = np.asarray(ref, np.float64)
    if got.shape != ref.shape:
        return Validation(False, math.inf, "shape", 0.0, {"got": got.shape, "ref": ref.shape},
                          f"shape {got.shape} != reference {ref.shape}")
    if mode == "alpha":
        err = float(np.max(np.abs(got - ref))) if got.size else 0.0
        ok = err <= TOL_ALPHA and np.isfinite(got).all()
        return Validation(bool(ok), err, "absolute (premultiplied RGBA)", TOL_ALPHA,
                          {"ref_max_opacity": float(ref[..., 3].max(initial=0))},
                          "" if ok else f"max |RGBA - reference| = {err:.3g} > {TOL_ALPHA}")
    vr = value_range(dtype)
    a, r = _finish(mode, got), _finish(mode, ref)
    details: dict = {"value_range": vr}
    if mode == "nearest":
        # A ray whose first sample at or above the threshold lies within rounding of it
        # may hit one sample earlier or later (or not at all) in the kernel's float32
        # march than in the reference: a flip of *which* sample is hit, told by the hit
        # depth (n * dt: equal to float32 rounding for the same sample, a whole step
        # apart otherwise).  Flips of either kind are bounded together by TOL_FLIP;
        # values are compared on the rays that hit the same sample.
        flipped, moved = nearest_flips(got, ref)
        flips = int(np.count_nonzero(flipped))
        n_moved = int(np.count_nonzero(moved))
        keep = (got[..., 2] > 0) & (ref[..., 2] > 0) & ~moved
        err = float(np.max(np.abs(a[keep] - r[keep]), initial=0.0)) / vr
        frac = (flips + n_moved) / max(flipped.size, 1)
        details.update(flips=flips, moved_hits=n_moved, flip_fraction=frac)
        ok = err <= tol_rel and frac <= TOL_FLIP
        reason = "" if ok else (f"error {err:.3g} of range (tol {tol_rel}), hit flips {flips} and "
                                f"hits on another sample {n_moved}: {frac:.3g} of the rays (tol {TOL_FLIP})")
        return Validation(bool(ok), err, "fraction of value range", tol_rel, details, reason)
    err = float(np.max(np.abs(a - r), initial=0.0)) / vr
    if strict_counts or mode == "average":
        cnt = int(np.count_nonzero(got[..., 1] != ref[..., 1]))
    else:
        cnt = int(np.count_nonzero((got[..., 1] > 0) != (ref[..., 1] > 0)))
    details["count_mismatches"] = cnt
    ok = err <= tol_rel and cnt == 0 and np.isfinite(a).all()
    reason = "" if ok else f"error {err:.3g} of range (tol {tol_rel}), {cnt} rays with other sample counts"
    return Validation(bool(ok), err, "fraction of value range", tol_rel, details, reason)


def row_stride(samples: int, height: int, budget: int | None) -> int:
    """Smallest power-of-two row stride that brings the reference under ``budget`` samples."""
    if not budget or samples <= budget:
        return 1
    k = 1
    while samples / k > budget and k < height:
        k *= 2
    return k


class ReferenceCache:
    """Reference partial images per (input, view, mode, compositing parameters, stride)."""

    def __init__(self):
        self._cache: dict = {}
        self.seconds = 0.0

    def get(self, key, stack, spacing, view, mode, geometry, stride: int, **kw):
        full = (key, view, mode, stride, tuple(sorted((k, _hashable(v)) for k, v in kw.items())))
        hit = self._cache.get(full)
        if hit is not None:
            return hit
        from lscem.reference import reference_render

        g = geometry
        w, h = view.size
        rows = -(-h // stride)
        sub_view = view.replace(size=(w, rows))
        if getattr(g, "perspective", False):     # direction increments scale like rows
            geom = (g.p00, g.ddu, g.ddv * stride, g.dir00, g.dt, g.n_eye)
        else:
            geom = (g.p00, g.du, g.dv * stride, g.dstep, g.dt)
        t = time.perf_counter()
        ref, info = reference_render(stack, spacing, sub_view, mode, geometry=geom, **kw)
        self.seconds += time.perf_counter() - t
        self._cache[full] = (ref, info)
        return ref, info


def _hashable(v):
    if isinstance(v, np.ndarray):
        return (v.shape, v.tobytes())
    if dataclasses.is_dataclass(v):
        d = dataclasses.asdict(v)
        return tuple(sorted((k, _hashable(x)) for k, x in d.items()))
    if isinstance(v, (list, tuple)):
        return tuple(_hashable(x) for x in v)
    return v
