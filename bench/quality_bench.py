"""The quality monitor's cost per slice (lscem.quality), on the host CPU.

:class:`QualityBench` times :func:`lscem.quality.slice_metrics` of phantom slices against
the slice before each (the work the monitor's thread does per slice: shift, focus,
noise, SNR, saturation, mean) and :func:`lscem.quality.apply_shift` (what motion
correction adds per slice), and validates the shift on a phantom slice against a
Fourier-shifted copy of it with a known sub-pixel shift.
"""

from __future__ import annotations

import time

import numpy as np

from .benchmarks import shape_name
from .lifecycle import Benchmark, Outcome, Validation

__all__ = ["QualityBench", "QUALITY_LABEL", "SHIFT_TOL_PX", "KNOWN_SHIFT"]

QUALITY_LABEL = "host NumPy/scikit-image"
#: Tolerance of the validation's shift (pixels); measured 0.0-0.05 on the phantom.
SHIFT_TOL_PX = 0.1
#: The known shift (dy, dx) of the validation's Fourier-shifted copy, pixels.
KNOWN_SHIFT = (3.35, -2.7)
#: The metrics timed separately (``slice_metrics``'s ``ms`` keys).
_PARTS = ("shift", "focus", "noise", "snr", "saturated", "mean")


class QualityBench(Benchmark):
    """``slice_metrics`` per slice of a ``shape`` phantom (default 40x1024x1024):
    ``slice_ms`` the mean total over ``slices`` slices spread over the depth, each
    against the slice before it; every metric's own time (``shift_ms``, ``focus_ms``,
    ``noise_ms``, ``snr_ms``, ``saturated_ms``, ``mean_ms``) and ``apply_shift_ms`` (a
    sub-pixel shift of one slice, the motion correction's cost) in ``other_times`` and,
    as medians, in ``per_metric_ms``; ``budget_fraction``: the median against the
    1.4 s slice period."""

    kind = "quality"
    group = "overhead"
    label = QUALITY_LABEL
    metric = "slice_ms"

    def __init__(self, ctx=None, *, shape=(40, 1024, 1024), slices=4, seed=0, bits=12,
                 period_s=1.4):
        self.ctx, self.shape, self.seed = ctx, tuple(int(s) for s in shape), int(seed)
        self.bits, self.period_s = int(bits), float(period_s)
        n = max(1, min(int(slices), self.shape[0] - 1))
        self.slices = sorted({1 + round(i * (self.shape[0] - 2) / max(1, n - 1)) for i in range(n)})
        self.name = f"quality metrics/slice/{shape_name(self.shape[1:])}/of {shape_name(self.shape)}"
        self.pairs = None
        self.probe = None

    def params(self):
        from lscem.phantom import PHANTOM_SPACING, PHANTOM_VERSION

        return {"shape": list(self.shape), "spacing": list(PHANTOM_SPACING), "slices": self.slices,
                "seed": self.seed, "bits": self.bits, "dtype": "uint16",
                "phantom_version": PHANTOM_VERSION, "known_shift_px": list(KNOWN_SHIFT)}

    def generate(self):
        from scipy import ndimage

        from lscem.phantom import phantom_slice

        self.pairs = [(phantom_slice(k - 1, self.shape, seed=self.seed),
                       phantom_slice(k, self.shape, seed=self.seed)) for k in self.slices]
        ref = self.pairs[len(self.pairs) // 2][1]
        moved = np.fft.ifft2(ndimage.fourier_shift(np.fft.fft2(ref.astype(np.float64)),
                                                   KNOWN_SHIFT)).real
        self.probe = (ref, moved)

    def execute(self):
        from lscem.quality import apply_shift, slice_metrics

        sums = {p: 0.0 for p in _PARTS}
        total = 0.0
        rows = []
        for prev, cur in self.pairs:
            m = slice_metrics(cur, bits=self.bits, previous=prev)
            total += m["ms"]["total"]
            for p in _PARTS:
                sums[p] += m["ms"][p]
            rows.append([m["shift_px"][0], m["shift_px"][1], m["shift_match"], m["focus"],
                         m["noise_sigma"], m["snr"], m["saturated"], m["mean"]])
        n = len(self.pairs)
        times = {"slice_ms": total / n, **{f"{p}_ms": v / n for p, v in sums.items()}}
        t = time.perf_counter()
        apply_shift(self.pairs[0][1], (1.3, -0.7))
        times["apply_shift_ms"] = (time.perf_counter() - t) * 1e3
        return Outcome(np.array(rows, dtype=np.float64), times)

    def validate(self, o):
        from lscem.quality import estimate_shift

        ref, moved = self.probe
        got = estimate_shift(ref, moved)
        err = float(np.abs(np.subtract(got, KNOWN_SHIFT)).max())
        finite = bool(np.all(np.isfinite(o.output)))
        ok = err <= SHIFT_TOL_PX and finite and o.output.shape == (len(self.slices), 8)
        return Validation(ok, err, "px (max |estimated - known shift| of a Fourier-shifted slice)",
                          SHIFT_TOL_PX, {"estimated_px": list(got), "known_px": list(KNOWN_SHIFT),
                                         "metrics_finite": finite},
                          "" if ok else f"shift off by {err:.3f} px or non-finite metrics")

    def report(self, entry, validation, reps):
        med = entry.get("median")
        others = entry.get("other_times") or {}
        entry["per_metric_ms"] = {k[:-3]: v.get("median") for k, v in others.items()
                                  if k.endswith("_ms")}
        if med:
            entry["slices_per_s"] = 1e3 / med
            entry["budget_fraction"] = med / (1e3 * self.period_s)
        return entry
