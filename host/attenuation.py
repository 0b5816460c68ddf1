"""Depth-attenuation compensation: the signal-against-depth fit and per-slice gains.

LSCEM signal falls off with depth roughly as ``I(z) = i0 * exp(-mu * z)`` (scattering
and absorption on the way in and out), so deep slices are dark unless compensated.
This module is the *one* implementation of

* the per-slice signal level (:func:`depth_profile`),
* the fit of that level against depth (:func:`fit_attenuation`): the same numbers a
  quality monitor reports, whether or not compensation is on, and
* the compensation itself: a causal :class:`Compensator` for an acquisition (one gain
  per slice as it arrives, fixed once given) and :func:`compensate_stack` for a whole
  stack offline (non-causal: one fit over every slice).

Model and units
---------------
Depths are in µm, ``mu`` in 1/µm.  Depth ``z`` is measured from the *first* slice (its
depth is the reference, so slice 0 always has gain 1; with the session's default
``zero_depth`` this is the relay depth itself).  The gain of a slice at depth ``z`` is
``exp(mu * z)``, capped at ``max_gain``.

Modes
-----
``"off"``
    Gain 1 for every slice (the default: the data stay the measurement, and renders of
    different sessions stay comparable).  Levels are still measured and fitted, so the
    report tells the attenuation anyway.
``"auto"``
    ``mu`` from :func:`fit_attenuation` over the slices so far (from the brightest one
    on, see :class:`Compensator`), clamped to ``mu >= 0`` (never dims) and the gain to
    ``max_gain`` (default :data:`DEFAULT_MAX_GAIN`).
a number ``MU >= 0``
    A fixed ``mu`` in 1/µm: gain exactly ``exp(MU * z)`` (up to :data:`FIXED_GAIN_LIMIT`).
"""

from __future__ import annotations

import dataclasses
import math
import threading
from typing import Sequence

import numpy as np

__all__ = ["Fit", "Compensator", "depth_profile", "background_level", "fit_attenuation",
           "apply", "compensate_stack", "parse_mode", "DEFAULT_MAX_GAIN", "DEFAULT_MIN_SLICES",
           "BACKGROUND_PERCENTILE", "FIXED_GAIN_LIMIT", "PROFILE_BIN"]

#: Percentile of a slice's pixels taken as its background (dark level, offset).
BACKGROUND_PERCENTILE = 5.0
#: Largest gain ``auto`` gives: a gain multiplies the noise as much as the signal, and
#: ``exp(mu z)`` of an over-estimated ``mu`` grows without bound.  8 (three stops) covers
#: the phantom's ``exp(-z / 110 µm)`` to 229 µm.
DEFAULT_MAX_GAIN = 8.0
#: Slices with a usable level ``auto`` needs before it fits (gain 1 until then).
DEFAULT_MIN_SLICES = 4
#: Largest gain of a fixed ``mu`` (against overflow: beyond it every non-zero count of
#: a 16-bit slice saturates anyway).
FIXED_GAIN_LIMIT = 1e6
#: Block size (pixels, both axes) a slice is averaged in before its level is taken
#: (:func:`depth_profile`): cuts the noise floor of the level by that factor.
PROFILE_BIN = 4


# --------------------------------------------------------------------------
# the signal level of one slice
# --------------------------------------------------------------------------
def _binned(a: np.ndarray, b: int) -> np.ndarray:
    """Block means of ``b x b`` pixels over the last two axes (float; the rows and
    columns left over are dropped; an axis shorter than ``b`` is not binned)."""
    if a.ndim < 2:
        return a.astype(np.float64).ravel()
    by = b if a.shape[-2] >= b else 1
    bx = b if a.shape[-1] >= b else 1
    h, w = (a.shape[-2] // by) * by, (a.shape[-1] // bx) * bx
    f = a[..., :h, :w].astype(np.float32 if a.dtype.itemsize <= 2 or a.dtype == np.float32
                              else np.float64)
    if by == bx == 1:
        return f
    f = f.reshape(a.shape[:-2] + (h // by, by, w // bx, bx))
    return f.mean(axis=(-3, -1), dtype=np.float64)


def background_level(slice_, percentile: float = BACKGROUND_PERCENTILE,
                     bin_px: int = PROFILE_BIN) -> float:
    """The slice's background: the `percentile` th percentile of its finite
    ``bin_px x bin_px`` block means (see :func:`depth_profile`).  NaN when no block is
    finite."""
    a = np.asarray(slice_)
    f = _binned(a, int(bin_px)).ravel()
    f = f[np.isfinite(f)] if f.dtype.kind == "f" and a.dtype.kind == "f" else f
    if f.size == 0:
        return math.nan
    return float(np.percentile(f, percentile))


def depth_profile(slice_, percentile: float = BACKGROUND_PERCENTILE,
                  bin_px: int = PROFILE_BIN) -> float:
    """A robust signal level of one slice: the mean excess over its background.

    The slice is averaged in blocks of ``bin_px x bin_px`` pixels (default 4); with
    ``m`` the block means and ``b`` their 5th percentile (:func:`background_level`),
    ``level = mean(max(m - b, 0))``.

    Why this statistic: under the model ``x = b0 + s * exp(-mu z) + noise`` (a
    depth-independent dark level/offset ``b0`` plus structure ``s`` attenuated with
    depth) the excess over the background scales with ``exp(-mu z)`` whatever fraction
    of the field the structure covers, so ``log(level)`` is linear in depth with slope
    ``-mu``.  The mean uses every pixel (far less noisy than a high percentile, which
    also saturates first); the percentile ignores hot and saturated pixels; the clamp
    at 0 keeps blocks below the background from cancelling signal.  Noise leaves a
    floor: the background blocks' excess over their own 5th percentile, about 1.6
    noise standard deviations of a block mean, which biases deep (dim) levels up and
    ``mu`` down -- the block means cut it by ``bin_px`` (in the synthetic test, 4x4
    blocks take the mean error of mu from -12 % to -3 %).  Saturated pixels under-state
    shallow levels, which also errs on the weak side.

    Parameters
    ----------
    slice_ : array_like
        One slice ``(y, x)``, integer or float.
    percentile : float
        Background percentile (default :data:`BACKGROUND_PERCENTILE`).
    bin_px : int
        Block size in pixels (default :data:`PROFILE_BIN`; 1: no binning).

    Returns
    -------
    float
        The level, >= 0 (0 for a uniform slice; NaN when no block is finite).
    """
    a = np.asarray(slice_)
    f = _binned(a, int(bin_px))
    if f.dtype.kind == "f" and a.dtype.kind == "f":
        f = f[np.isfinite(f)]
    f = f.ravel()
    if f.size == 0:
        return math.nan
    bg = f.dtype.type(np.percentile(f, percentile))
    f = f - bg
    np.maximum(f, 0, out=f)
    return float(f.mean(dtype=np.float64))


# --------------------------------------------------------------------------
# the fit
# --------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Fit:
    """A fit of ``log(level) = log(i0) - mu * z`` (see :func:`fit_attenuation`).

    Attributes
    ----------
    ok : bool
        False when the fit was refused (then ``reason`` says why and the numbers are
        None).
    mu_per_um : float or None
        Attenuation coefficient in 1/µm (as fitted: may be negative).
    i0 : float or None
        Level at depth 0 (the depths as given).
    r2 : float or None
        Weighted coefficient of determination of the log fit (None when every level is
        the same).
    n : int
        Slices used.
    excluded : int
        Slices left out (non-positive or non-finite level or depth).
    mu_stderr : float or None
        Standard error of ``mu`` (None with 2 slices: no residual degrees of freedom).
    depth_range_um : (float, float) or None
        Shallowest and deepest depth used.
    reason : str or None
        Why the fit was refused.
    """

    ok: bool
    mu_per_um: float | None = None
    i0: float | None = None
    r2: float | None = None
    n: int = 0
    excluded: int = 0
    mu_stderr: float | None = None
    depth_range_um: tuple[float, float] | None = None
    reason: str | None = None

    @property
    def attenuation_length_um(self) -> float | None:
        """``1 / mu`` in µm (None unless ``mu > 0``)."""
        return 1.0 / self.mu_per_um if self.ok and self.mu_per_um and self.mu_per_um > 0 \
            else None

    def as_dict(self) -> dict:
        """Plain JSON types."""
        d = dataclasses.asdict(self)
        d["depth_range_um"] = list(self.depth_range_um) if self.depth_range_um else None
        d["attenuation_length_um"] = self.attenuation_length_um
        return d


def fit_attenuation(depths_um: Sequence[float], levels: Sequence[float],
                    weights: Sequence[float] | None = None, *, min_slices: int = 2) -> Fit:
    """Weighted least squares of ``log(level)`` against depth.

    Model: ``log(level_k) = log(i0) - mu * z_k``.  Levels that are not positive and
    finite (and depths that are not finite) cannot enter a log fit: they are left out
    and counted in :attr:`Fit.excluded`.

    Parameters
    ----------
    depths_um : sequence of float
        Depth of each slice in µm.
    levels : sequence of float
        Its signal level (:func:`depth_profile`).
    weights : sequence of float, optional
        Weight of each slice.  Default: the level itself (divided by the largest):
        a level is a mean of photon counts, whose variance grows with the level (shot
        noise), so ``var(log level) ~ 1 / level``.
    min_slices : int
        Fewest usable slices (>= 2) the fit accepts.

    Returns
    -------
    Fit
        ``ok=False`` with a ``reason`` when fewer than `min_slices` usable slices are
        left, or when they all lie at one depth.

    Raises
    ------
    ValueError
        When `depths_um`, `levels` (and `weights`) differ in length.
    """
    z = np.asarray(depths_um, np.float64).ravel()
    y = np.asarray(levels, np.float64).ravel()
    if z.shape != y.shape:
        raise ValueError(f"{z.size} depths but {y.size} levels")
    if weights is not None:
        w = np.asarray(weights, np.float64).ravel()
        if w.shape != z.shape:
            raise ValueError(f"{z.size} depths but {w.size} weights")
    min_slices = max(2, int(min_slices))
    good = np.isfinite(z) & np.isfinite(y) & (y > 0)
    if weights is not None:
        good &= np.isfinite(w) & (w > 0)
    n, excluded = int(good.sum()), int(z.size - good.sum())
    if n < min_slices:
        why = f"{n} usable slice(s), the fit needs {min_slices}"
        if excluded:
            why += f" ({excluded} with a non-positive or non-finite level or depth)"
        return Fit(False, n=n, excluded=excluded, reason=why)
    z, y = z[good], y[good]
    w = (y / y.max()) if weights is None else w[good]
    if np.ptp(z) == 0:
        return Fit(False, n=n, excluded=excluded,
                   reason=f"all {n} usable slices lie at one depth ({z[0]:g} µm)")
    ly = np.log(y)
    sw = w.sum()
    zm, lm = (w * z).sum() / sw, (w * ly).sum() / sw
    sxx = (w * (z - zm) ** 2).sum()
    slope = (w * (z - zm) * (ly - lm)).sum() / sxx
    icpt = lm - slope * zm
    res = ly - (icpt + slope * z)
    ss_res = float((w * res ** 2).sum())
    ss_tot = float((w * (ly - lm) ** 2).sum())
    r2 = 1.0 - ss_res / ss_tot if ss_tot > 0 else None
    stderr = None
    if n > 2:
        # weights as relative precisions: residual variance estimated from the data
        stderr = math.sqrt(ss_res / (n - 2) / sxx)
    return Fit(True, mu_per_um=float(-slope), i0=float(math.exp(icpt)), r2=r2, n=n,
               excluded=excluded, mu_stderr=stderr,
               depth_range_um=(float(z.min()), float(z.max())))


# --------------------------------------------------------------------------
# applying a gain
# --------------------------------------------------------------------------
def apply(slice_, gain: float, max_value: float | None = None) -> np.ndarray:
    """The slice multiplied by `gain`, in its dtype.

    Integer slices: ``rint(x * gain)`` (round half to even), clipped to
    ``[dtype min, max_value]`` (default the dtype's maximum; a session passes its bit
    depth's, ``2**bits - 1``, so a 12-bit slice stays 12-bit), in the slice's dtype.
    Float slices: ``x * gain`` as float32 (not clipped unless `max_value` is given).
    A gain of exactly 1 returns the slice itself (not a copy); otherwise a new array:
    the input is never modified.

    Parameters
    ----------
    slice_ : numpy.ndarray
    gain : float
        Finite and >= 0.
    max_value : float, optional
        Clip ceiling.

    Returns
    -------
    numpy.ndarray
    """
    a = np.asarray(slice_)
    g = float(gain)
    if not (math.isfinite(g) and g >= 0):
        raise ValueError(f"a gain must be finite and >= 0, got {gain!r}")
    if g == 1.0 and (max_value is None or a.dtype.kind != "f"):
        if a.dtype.kind in "iu" and max_value is not None and a.size and a.max() > max_value:
            return np.minimum(a, a.dtype.type(max_value))
        return a
    if a.dtype.kind in "iu":
        info = np.iinfo(a.dtype)
        hi = float(info.max) if max_value is None else min(float(max_value), float(info.max))
        out = a.astype(np.float64 if a.dtype.itemsize > 2 else np.float32) * g
        np.rint(out, out=out)
        np.clip(out, float(info.min), hi, out=out)
        return out.astype(a.dtype)
    out = a.astype(np.float32) * np.float32(g)
    if max_value is not None:
        np.minimum(out, np.float32(max_value), out=out)
    return out


# --------------------------------------------------------------------------
# modes
# --------------------------------------------------------------------------
def parse_mode(mode) -> str | float:
    """``"off"``, ``"auto"`` or a fixed ``mu`` (a finite float >= 0, in 1/µm).

    Accepts those, None (``"off"``) and numeric strings.  Raises ValueError otherwise.
    """
    if mode is None:
        return "off"
    if isinstance(mode, str):
        m = mode.strip().lower()
        if m in ("off", "auto"):
            return m
        try:
            mode = float(m)
        except ValueError:
            raise ValueError(f"attenuation must be 'auto', 'off' or a number >= 0 (mu in "
                             f"1/µm), got {mode!r}") from None
    if isinstance(mode, bool) or not isinstance(mode, (int, float, np.integer, np.floating)):
        raise ValueError(f"attenuation must be 'auto', 'off' or a number >= 0 (mu in 1/µm), "
                         f"got {mode!r}")
    v = float(mode)
    if not (math.isfinite(v) and v >= 0):
        raise ValueError(f"attenuation mu must be a finite number >= 0 (1/µm), got {mode!r}")
    return v


def _gain(mu: float, dz: float, cap: float) -> float:
    e = mu * max(0.0, dz)
    return cap if e >= math.log(cap) else math.exp(e)


class Compensator:
    """Causal per-slice gains for an acquisition: one call per slice as it arrives.

    :meth:`gain_for` measures the slice's level (:func:`depth_profile`), then gives its
    gain; a gain once given never changes (later slices refine the fit; earlier slices
    keep theirs, as the volume and the live image already hold them).

    ``auto``: the fit (:func:`fit_attenuation`) uses every slice so far, this one
    included (with `from_peak`: only those from the brightest level so far on).  Until
    it holds `min_slices` usable slices the gain is 1 (the first few slices are shallow:
    their gain would be near 1 anyway).  A negative ``mu`` is clamped to 0 (auto never
    dims) and the gain to `max_gain`.  The fit is over all slices by default because
    tissue strata make the level non-monotonic (the phantom's basal layer at ~80 µm is
    brighter than the layers above it): restarting the fit at each new maximum makes the
    gains jump.  Dark slices above the tissue surface pull ``mu`` down (to 0 at worst):
    start at the surface, or give a fixed ``mu``.

    Parameters
    ----------
    mode : {"off", "auto"} or float
        See the module docstring (:func:`parse_mode`).
    max_gain : float, optional
        Gain cap; default :data:`DEFAULT_MAX_GAIN` for auto, :data:`FIXED_GAIN_LIMIT`
        for a fixed ``mu``.  Must be >= 1.
    min_slices : int
        Usable slices auto needs before it fits (>= 2; default :data:`DEFAULT_MIN_SLICES`).
    max_value : float, optional
        Clip ceiling of :meth:`apply` (a session: ``2**bits - 1``).
    from_peak : bool
        Auto fits from the brightest slice so far, or (default) from the first.
    """

    def __init__(self, mode="off", *, max_gain: float | None = None,
                 min_slices: int = DEFAULT_MIN_SLICES, max_value: float | None = None,
                 from_peak: bool = False):
        self.mode = parse_mode(mode)
        if max_gain is None:
            max_gain = DEFAULT_MAX_GAIN if self.mode == "auto" else FIXED_GAIN_LIMIT
        if not (math.isfinite(float(max_gain)) and float(max_gain) >= 1.0):
            raise ValueError(f"max_gain must be a finite number >= 1, got {max_gain!r}")
        if int(min_slices) < 2:
            raise ValueError(f"min_slices must be >= 2, got {min_slices!r}")
        self.max_gain = float(max_gain)
        self.min_slices = int(min_slices)
        self.max_value = max_value
        self.from_peak = bool(from_peak)
        self._lock = threading.Lock()
        self.indices: list[int] = []
        self.depths_um: list[float] = []
        self.levels: list[float] = []
        self.gains: list[float] = []
        self.mu_used: list[float | None] = []   # the mu each gain came from (None: gain 1)
        self.capped: list[int] = []
        self.reference_um: float | None = None

    @property
    def label(self) -> str:
        """``"off"``, ``"auto"`` or ``"fixed"``."""
        return self.mode if isinstance(self.mode, str) else "fixed"

    def _fit_range(self) -> tuple[list[float], list[float]]:
        z, y = self.depths_um, self.levels
        start = 0
        if self.from_peak:
            good = [(v, -i) for i, v in enumerate(y) if math.isfinite(v) and v > 0]
            if good:
                start = -max(good)[1]           # the first of equal maxima
        return z[start:], y[start:]

    def fit(self) -> Fit:
        """The fit over every slice so far (from the brightest on with ``from_peak``):
        what auto's next gain uses, and what the report shows in every mode."""
        with self._lock:
            z, y = self._fit_range()
            return fit_attenuation(z, y, min_slices=2)

    def gain_for(self, k: int, depth_um: float, slice_) -> float:
        """Measure slice `k` at `depth_um` and give its gain (fixed from now on).

        Parameters
        ----------
        k : int
            Slice index (recorded; slices are expected in order, once each).
        depth_um : float
            Its depth in µm (the first slice's depth is the reference, ``z = 0``).
        slice_ : numpy.ndarray
            The raw slice.

        Returns
        -------
        float
            The gain, in ``[1, max_gain]`` (exactly 1 in ``off`` mode).
        """
        level = depth_profile(slice_)
        with self._lock:
            if self.reference_um is None:
                self.reference_um = float(depth_um)
            dz = float(depth_um) - self.reference_um
            self.indices.append(int(k))
            self.depths_um.append(float(depth_um))
            self.levels.append(level)
            mu = None
            if self.mode == "off":
                g = 1.0
            elif self.mode == "auto":
                z, y = self._fit_range()
                f = fit_attenuation(z, y, min_slices=self.min_slices)
                if f.ok:
                    mu = max(0.0, f.mu_per_um)
                    g = _gain(mu, dz, self.max_gain)
                else:
                    g = 1.0
            else:
                mu = float(self.mode)
                g = _gain(mu, dz, self.max_gain)
            if g >= self.max_gain and mu:
                self.capped.append(int(k))
            self.gains.append(g)
            self.mu_used.append(mu)
            return g

    def apply(self, slice_, gain: float) -> np.ndarray:
        """:func:`apply` with this compensator's ``max_value``."""
        return apply(slice_, gain, self.max_value)

    def as_dict(self) -> dict:
        """For the report: mode, the parameters, per-slice depths, levels, gains and the
        mu each used, and the fit over every slice so far."""
        fit = self.fit()
        with self._lock:
            used = [m for m in self.mu_used if m is not None]
            return {
                "mode": self.label,
                "mu_per_um": (float(self.mode) if self.label == "fixed"
                              else (used[-1] if used else None)),
                "causal": True,
                "max_gain": self.max_gain,
                "min_slices": self.min_slices if self.mode == "auto" else None,
                "from_peak": self.from_peak,
                "clip_max": self.max_value,
                "reference_depth_um": self.reference_um,
                "background_percentile": BACKGROUND_PERCENTILE,
                "profile_bin_px": PROFILE_BIN,
                "slices": list(self.indices),
                "depths_um": list(self.depths_um),
                "levels": [v if math.isfinite(v) else None for v in self.levels],
                "gains": list(self.gains),
                "mu_used": list(self.mu_used),
                "capped": list(self.capped),
                "fit": fit.as_dict(),
            }


def compensate_stack(data, depths_um, mode, *, max_gain: float | None = None,
                     max_value: float | None = None, from_peak: bool = False):
    """Compensate a whole stack offline (non-causal: one fit over every slice).

    Parameters
    ----------
    data : numpy.ndarray
        ``(z, y, x)``.
    depths_um : sequence of float or float
        Depth of each slice in µm, or the z step (slice k at ``k * step``).
    mode : {"off", "auto"} or float
        As for :class:`Compensator`; ``auto`` fits every slice (only those from the
        brightest on with `from_peak`) and gives each ``min(exp(max(mu, 0) * z), max_gain)``.
    max_gain, max_value, from_peak
        As for :class:`Compensator`.

    Returns
    -------
    (numpy.ndarray, dict)
        The compensated stack (``data`` itself when every gain is 1) and the report
        (as :meth:`Compensator.as_dict`, with ``causal`` False).
    """
    data = np.asarray(data)
    nz = data.shape[0]
    if np.ndim(depths_um) == 0:
        depths = [k * float(depths_um) for k in range(nz)]
    else:
        depths = [float(d) for d in depths_um]
        if len(depths) != nz:
            raise ValueError(f"{nz} slices but {len(depths)} depths")
    mode = parse_mode(mode)
    comp = Compensator("off", max_value=max_value, from_peak=from_peak)
    for k in range(nz):
        comp.gain_for(k, depths[k], data[k])          # measures every level
    comp.mode = mode
    if max_gain is None:
        max_gain = DEFAULT_MAX_GAIN if mode == "auto" else FIXED_GAIN_LIMIT
    if not (math.isfinite(float(max_gain)) and float(max_gain) >= 1.0):
        raise ValueError(f"max_gain must be a finite number >= 1, got {max_gain!r}")
    comp.max_gain = float(max_gain)
    fit = comp.fit()
    mu = None
    if mode == "auto":
        mu = max(0.0, fit.mu_per_um) if fit.ok else None
    elif mode != "off":
        mu = float(mode)
    ref = depths[0] if depths else 0.0
    gains = [1.0 if mu is None else _gain(mu, d - ref, comp.max_gain) for d in depths]
    comp.gains = gains
    comp.mu_used = [mu] * nz
    comp.capped = [k for k, g in enumerate(gains) if mu and g >= comp.max_gain]
    rep = comp.as_dict()
    rep["causal"] = False
    rep["min_slices"] = None
    if mode == "auto" and not fit.ok:
        rep["note"] = f"no fit ({fit.reason}): gains 1"
    if all(g == 1.0 for g in gains) and max_value is None:
        return data, rep
    out = np.empty_like(data) if data.dtype.kind != "f" else np.empty(data.shape, np.float32)
    for k in range(nz):
        out[k] = apply(data[k], gains[k], max_value)
    return out, rep
