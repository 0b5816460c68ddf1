"""1-D RGBA transfer functions for front-to-back alpha compositing.

A transfer function maps a data value ``v`` to colour and opacity through
``u = (v - lo) / (hi - lo)`` clamped to [0, 1], then a table of RGBA rows over u,
linearly interpolated.  Colours are straight (not premultiplied), in [0, 1].  The
opacity of a row is the opacity of a layer ``unit`` µm thick; for a sample spacing of
``dt`` µm the kernel uses the corrected ``a' = 1 - (1 - a)^(dt / unit)``, so the image
does not depend on the step: a constant-opacity slab of thickness L renders with
opacity ``1 - (1 - a)^(L / unit) = 1 - exp(-sigma L)``, ``sigma = -ln(1 - a) / unit``.

The kernel table has ``TF_SIZE`` rows: the user's table is resampled (linear
interpolation over u) and then opacity-corrected per row.
"""

from __future__ import annotations

import dataclasses

import numpy as np

__all__ = ["TransferFunction"]


@dataclasses.dataclass(frozen=True)
class TransferFunction:
    """RGBA table over the value range [lo, hi].

    Parameters
    ----------
    table : array (N, 4)
        Straight RGBA rows in [0, 1], N >= 2, from u = 0 to u = 1.
    lo, hi : float
        Data values mapped to the first and the last row (hi > lo).
    unit : float
        Thickness in µm that a row's opacity refers to.
    """

    table: np.ndarray
    lo: float
    hi: float
    unit: float = 1.0

    def __post_init__(self):
        t = np.asarray(self.table, dtype=np.float64)
        if t.ndim != 2 or t.shape[1] != 4 or t.shape[0] < 2:
            raise ValueError(f"transfer function table must be (N>=2, 4) RGBA, got {t.shape}")
        if not np.all(np.isfinite(t)) or t.min() < 0 or t.max() > 1:
            raise ValueError("transfer function entries must be finite and in [0, 1]")
        if not (np.isfinite(self.lo) and np.isfinite(self.hi) and self.hi > self.lo):
            raise ValueError(f"transfer function range needs lo < hi, got {self.lo}, {self.hi}")
        if not (np.isfinite(self.unit) and self.unit > 0):
            raise ValueError(f"transfer function unit length must be > 0 µm, got {self.unit}")
        object.__setattr__(self, "table", t)

    @classmethod
    def ramp(cls, lo: float, hi: float, *, opacity: float = 0.05, unit: float = 1.0,
             colour: str = "hot") -> "TransferFunction":
        """Opacity rising linearly from 0 at lo to ``opacity`` at hi; a hot colour ramp."""
        u = np.linspace(0.0, 1.0, 64)
        if colour == "grey":
            rgb = np.stack([u, u, u], axis=1)
        else:
            rgb = np.stack([np.clip(3 * u, 0, 1), np.clip(3 * u - 1, 0, 1),
                            np.clip(3 * u - 2, 0, 1)], axis=1)
            rgb = 0.25 + 0.75 * rgb
        a = opacity * u
        return cls(np.concatenate([rgb, a[:, None]], axis=1), float(lo), float(hi), unit)

    @classmethod
    def constant(cls, rgba, *, lo: float = 0.0, hi: float = 1.0, unit: float = 1.0):
        """The same RGBA for every value (closed-form tests)."""
        row = np.asarray(rgba, dtype=np.float64).reshape(1, 4)
        return cls(np.repeat(row, 2, axis=0), lo, hi, unit)

    def kernel_table(self, size: int, dt: float) -> np.ndarray:
        """(size, 4) float32 table for the kernel: resampled, opacity-corrected for dt µm."""
        n = self.table.shape[0]
        u = np.linspace(0.0, 1.0, size)
        src = np.linspace(0.0, 1.0, n)
        out = np.stack([np.interp(u, src, self.table[:, c]) for c in range(4)], axis=1)
        a = np.clip(out[:, 3], 0.0, 1.0)
        out[:, 3] = 1.0 - np.power(1.0 - a, dt / self.unit)
        return out.astype(np.float32)

    @property
    def scale(self) -> float:
        return 1.0 / (self.hi - self.lo)

    # ------------------------------------------------------------------ JSON form
    #: rows a transfer function from points is resampled to (uniform in value)
    POINT_ROWS = 1024

    def to_json(self) -> dict:
        """``{"unit_um": u, "points": [[value, r, g, b, a], ...]}``: every table row at its
        value (what ``--tf FILE.json`` reads and session reports record)."""
        vals = np.linspace(self.lo, self.hi, self.table.shape[0])
        return {"unit_um": float(self.unit),
                "points": [[float(v), *(float(c) for c in row)] for v, row in zip(vals, self.table)]}

    @classmethod
    def from_json(cls, obj) -> "TransferFunction":
        """From :meth:`to_json`'s form: points at increasing values, straight RGBA in
        [0, 1], linearly interpolated between them (a uniform table of the points is
        taken as it is; other spacings are resampled to :attr:`POINT_ROWS` rows).
        Raises ValueError naming what is wrong."""
        if not isinstance(obj, dict) or "points" not in obj:
            raise ValueError('a transfer function is {"unit_um": U, "points": [[value, r, g, b, a], ...]}')
        unit = obj.get("unit_um", 1.0)
        try:
            pts = np.asarray(obj["points"], dtype=np.float64)
            unit = float(unit)
        except (TypeError, ValueError):
            raise ValueError("transfer function points must be rows of 5 numbers "
                             "[value, r, g, b, a] and unit_um a number") from None
        if pts.ndim != 2 or pts.shape[1] != 5 or pts.shape[0] < 2:
            raise ValueError(f"transfer function points must be at least 2 rows of 5 numbers "
                             f"[value, r, g, b, a], got shape {pts.shape}")
        if not np.all(np.isfinite(pts)):
            raise ValueError("transfer function points must be finite numbers")
        v = pts[:, 0]
        if np.any(np.diff(v) <= 0):
            raise ValueError("transfer function point values must increase strictly")
        rows = pts[:, 1:]
        step = np.diff(v)
        if np.allclose(step, step[0], rtol=1e-9, atol=0):
            table = rows
        else:
            grid = np.linspace(v[0], v[-1], cls.POINT_ROWS)
            table = np.stack([np.interp(grid, v, rows[:, c]) for c in range(4)], axis=1)
        return cls(table, float(v[0]), float(v[-1]), unit)
