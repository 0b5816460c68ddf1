"""The online quality monitor of an acquisition, and probe-motion correction.

Per slice, off the capture path (:class:`QualityMonitor`, a worker thread behind a
bounded queue), :func:`slice_metrics` measures

* ``shift_px`` / ``shift_um``: the in-plane shift against the previous slice
  (:func:`estimate_shift`, :func:`skimage.registration.phase_cross_correlation`), and
  ``shift_match``, how well the two slices agree once aligned (a diagnostic);
* ``focus``: band-pass Laplacian energy relative to the mean signal squared;
* ``noise_sigma``: the noise standard deviation (Donoho's wavelet estimator, the one
  :func:`skimage.restoration.estimate_sigma` uses);
* ``snr``: the signal's own standard deviation over that noise;
* ``saturated``: the fraction of pixels at the top of the bit depth;
* ``mean``: the mean signal;

and :class:`Thresholds` turns them into warnings (``motion``, ``focus``, ``saturated``,
``snr``).  Definitions, defaults and the measured numbers:
``docs/quality.md``.

Shift sign convention
---------------------
Shifts are ``(dy, dx)`` in pixels (rows, columns) and name the **displacement of the
content** of ``moving`` relative to ``reference``: if ``moving`` shows the reference's
content moved down by 2 pixels, :func:`estimate_shift` returns ``(2.0, 0.0)``.  So
``apply_shift(moving, -shift)`` registers ``moving`` onto ``reference``, and
:func:`inject_motion` moves slice ``k`` of a stack by ``+truth[k]``.  (This is the
negative of what ``phase_cross_correlation`` returns: *its* shift is the one that
registers ``moving``.)  :class:`MotionCorrector` adds successive shifts into the
displacement of each slice against slice 0; ``apply_shift(slice, -cumulative)``
registers the slice onto slice 0.
"""

from __future__ import annotations

import dataclasses
import math
import queue
import statistics
import threading
import time
from typing import Any, Callable, Sequence

import numpy as np
from scipy import ndimage

__all__ = ["estimate_shift", "slice_metrics", "noise_sigma", "focus_measure", "snr_of",
           "Thresholds", "check", "QualityMonitor", "MotionCorrector", "apply_shift",
           "inject_motion", "parse_motion", "WARNING_KINDS", "SUMMARY_METRICS",
           "DEFAULT_UPSAMPLE", "FOCUS_SMOOTH_PX", "SHIFT_SMOOTH_PX"]

#: Sub-pixel resolution of :func:`estimate_shift`: 1/DEFAULT_UPSAMPLE pixel.
DEFAULT_UPSAMPLE = 20
#: Gaussian low-pass applied before the cross-correlation, in pixels of the registered
#: (decimated) image: successive slices share their structure, not their speckle and
#: shot noise, which are new in every slice.
SHIFT_SMOOTH_PX = 1.0
#: Gaussian sigma (pixels) of the focus measure's band-pass (suppresses pixel noise,
#: whose Laplacian energy would otherwise dominate).
FOCUS_SMOOTH_PX = 1.0
#: Slices at least this many pixels on their shorter side are registered at half
#: resolution (Gaussian low-pass, then every second pixel): as accurate on the phantom,
#: about 2x faster.
DOWNSAMPLE_FROM_PX = 512
#: The warning kinds :meth:`Thresholds.check` can give, in the order it checks them.
WARNING_KINDS = ("motion", "focus", "saturated", "snr")
#: The per-slice metrics :meth:`QualityMonitor.summary` gives min/median/max of.
SUMMARY_METRICS = ("shift_abs_um", "shift_match", "focus", "noise_sigma", "snr", "saturated",
                   "mean", "ms_total")

#: Quantisation noise of integer counts, 1/sqrt(12): the least noise the SNR assumes.
_QUANT_SIGMA = 1.0 / math.sqrt(12.0)


# --------------------------------------------------------------------------
# shift
# --------------------------------------------------------------------------
def _check_image(a, name: str) -> np.ndarray:
    a = np.asarray(a)
    if a.ndim != 2 or min(a.shape) < 2:
        raise ValueError(f"{name} must be a 2-D image (y, x) of at least 2x2 pixels, "
                         f"got shape {a.shape}")
    if a.dtype.kind not in "uif":
        raise ValueError(f"{name} must hold real numbers, got dtype {a.dtype}")
    return a


def _register_prep(a: np.ndarray, ds: int, smooth: float, saturation) -> np.ndarray | None:
    """The image cross-correlated: saturated pixels set to the mean of the others, a
    Gaussian low-pass of ``smooth * ds`` pixels (the anti-aliasing filter of the
    decimation too), every ``ds``-th pixel, the mean subtracted.  None when nothing is
    left to correlate (a flat image)."""
    f = a.astype(np.float32)
    if saturation is not None:
        bad = f >= np.float32(saturation)
        if bad.any():
            good = f[~bad]
            f[bad] = good.mean(dtype=np.float64) if good.size else 0.0
    if smooth > 0:
        f = ndimage.gaussian_filter(f, smooth * ds)
    if ds > 1:
        f = np.ascontiguousarray(f[::ds, ::ds])
    level = f.mean(dtype=np.float64)
    f -= np.float32(level)
    if float(np.abs(f).max()) <= 1e-6 * (abs(level) + 1.0):
        return None         # flat (to rounding): nothing to correlate
    return f


def estimate_shift(reference, moving, *, upsample: int = DEFAULT_UPSAMPLE,
                   downsample: int | None = None, smooth: float = SHIFT_SMOOTH_PX,
                   saturation: float | None = None, return_match: bool = False):
    """In-plane shift of `moving` against `reference`, to 1/`upsample` pixel.

    Cross-correlation (:func:`skimage.registration.phase_cross_correlation` with
    ``normalization=None``, sub-pixel by its upsampled DFT) of the two images after a
    Gaussian low-pass of ``smooth * downsample`` pixels, keeping every
    ``downsample``-th pixel, and subtracting the mean.  No window: measured on the
    phantom, a Hann or Tukey window costs accuracy between successive slices (it
    discards the border area, and successive slices share only part of their
    structure), and the periodic border's discontinuity is negligible against the
    tissue's texture (``docs/quality.md``).  Phase normalisation (whitening) is not used either: it
    weighs the speckle and shot noise, which change from slice to slice, as much as the
    structure that persists.

    Parameters
    ----------
    reference, moving : array_like
        2-D images ``(y, x)`` of the same shape (any real dtype; detector counts).
    upsample : int, optional
        Sub-pixel resolution: the shift is found to 1/upsample pixel (default 20).
    downsample : int, optional
        Decimation of the images registered (1: full resolution).  Default: 2 when
        the shorter side has at least 512 pixels, else 1.
    smooth : float, optional
        Gaussian sigma in pixels of the registered (decimated) image, i.e.
        ``smooth * downsample`` full-resolution pixels; 0: none (and no anti-aliasing).
    saturation : float, optional
        Pixels at or above this value carry no structure (clipped): they are replaced
        by the mean of the others before correlating, so a saturated patch does not
        pull the shift towards itself.  Default: no masking.
    return_match : bool, optional
        Also return the match: the normalised cross-correlation of the two prepared
        images at the shift found, ``sqrt(1 - error**2)`` of skimage's error, in
        [0, 1] (1: identical up to the shift and a gain; near 0: nothing in common,
        the shift is meaningless).

    Returns
    -------
    tuple of float
        ``(dy, dx)``: the displacement of the content of `moving` relative to
        `reference` (``apply_shift(moving, (-dy, -dx))`` registers it onto
        `reference`); ``((dy, dx), match)`` with `return_match`.  A flat image (no
        structure) gives ``(0.0, 0.0)`` with match 0.

    Raises
    ------
    ValueError
        If the images are not 2-D, differ in shape, or an option is out of range.
    """
    ref = _check_image(reference, "reference")
    mov = _check_image(moving, "moving")
    if ref.shape != mov.shape:
        raise ValueError(f"reference and moving differ in shape: {ref.shape} vs {mov.shape}")
    up = int(upsample)
    if up < 1 or up != upsample:
        raise ValueError(f"upsample must be an integer >= 1, got {upsample!r}")
    if downsample is None:
        ds = 2 if min(ref.shape) >= DOWNSAMPLE_FROM_PX else 1
    else:
        ds = int(downsample)
        if ds < 1 or ds != downsample or min(ref.shape) // ds < 8:
            raise ValueError(f"downsample must be an integer >= 1 leaving at least 8 pixels "
                             f"per side, got {downsample!r} for shape {ref.shape}")
    smooth = float(smooth)
    if not (math.isfinite(smooth) and smooth >= 0):
        raise ValueError(f"smooth must be a finite number >= 0, got {smooth!r}")
    a = _register_prep(ref, ds, smooth, saturation)
    b = _register_prep(mov, ds, smooth, saturation)
    if a is None or b is None:
        shift, match = (0.0, 0.0), 0.0
    else:
        from skimage.registration import phase_cross_correlation

        s, err, _ = phase_cross_correlation(a, b, upsample_factor=up * ds, normalization=None)
        # skimage's shift registers `moving`; the content's displacement is its negative
        # (float32 from skimage: rounded to 1e-6 px, far below the resolution)
        shift = (round(-float(s[0]) * ds, 6) + 0.0, round(-float(s[1]) * ds, 6) + 0.0)
        match = float(math.sqrt(max(0.0, 1.0 - float(err) ** 2)))
    return (shift, match) if return_match else shift


# --------------------------------------------------------------------------
# per-slice metrics
# --------------------------------------------------------------------------
def noise_sigma(image) -> float:
    """Noise standard deviation of `image`: :func:`skimage.restoration.estimate_sigma`.

    Donoho & Johnstone's robust estimator, ``median(|d|) / 0.6745`` over the finest
    diagonal detail coefficients ``d`` of a one-level Daubechies-2 wavelet transform
    (PyWavelets); the median makes it robust to structure: most diagonal details of a
    natural image are noise.

    Parameters
    ----------
    image : array_like
        2-D image (detector counts).

    Returns
    -------
    float
        Sigma in the image's units (0.0 for a flat image, which has no detail).
    """
    from skimage.restoration import estimate_sigma

    a = _check_image(image, "image").astype(np.float64)
    if a.size == 0 or not np.any(a != a.flat[0]):
        return 0.0
    return float(estimate_sigma(a))


def focus_measure(image, *, smooth: float = FOCUS_SMOOTH_PX, mean: float | None = None) -> float:
    """Sharpness of `image`: ``var(laplace(gaussian(image, smooth))) / mean(image)**2``.

    The Laplacian's energy is the classic focus measure (it falls as blur removes fine
    detail); the Gaussian of `smooth` pixels first keeps it from measuring shot noise
    instead (white noise puts most of its Laplacian energy at the pixel scale); the
    division by the squared mean makes it independent of the gain (laser power,
    attenuation with depth, detector gain): ``focus(c * image) == focus(image)``.
    0.0 for an image whose mean is not positive.
    """
    a = _check_image(image, "image").astype(np.float32, copy=False)
    m = float(a.mean(dtype=np.float64)) if mean is None else float(mean)
    if not m > 0:
        return 0.0
    lap = ndimage.laplace(ndimage.gaussian_filter(a, float(smooth)) if smooth else a)
    return float(lap.var(dtype=np.float64) / (m * m))


def snr_of(image, sigma: float) -> float:
    """Signal-to-noise ratio: ``sqrt(max(var(image) - s**2, 0)) / s`` with
    ``s = max(sigma, 1/sqrt(12))``.

    The signal is the image's own variation beyond the noise (its standard deviation
    with the noise variance taken out), so a frame of noise alone -- no tissue, a lifted
    probe, a dead laser -- gives about 0, whatever its offset; ``1/sqrt(12)`` is the
    quantisation noise of integer counts, the least noise a slice has.
    """
    a = _check_image(image, "image")
    s = max(float(sigma), _QUANT_SIGMA)
    v = float(a.var(dtype=np.float64))
    return float(math.sqrt(max(v - s * s, 0.0)) / s)


def _pixel_um(pixel_um) -> tuple[float, float]:
    try:
        p = tuple(float(v) for v in pixel_um)
    except TypeError:
        p = (float(pixel_um),) * 2
    if len(p) != 2 or not all(math.isfinite(v) and v > 0 for v in p):
        raise ValueError(f"pixel_um must be two positive numbers (y, x) in µm, got {pixel_um!r}")
    return p


def _check_bits(bits) -> int:
    b = int(bits)
    if b != bits or not 1 <= b <= 32:
        raise ValueError(f"bits must be an integer in 1..32, got {bits!r}")
    return b


def _shift_pair(shift) -> tuple[float, float]:
    try:
        dy, dx = (float(v) for v in shift)
    except (TypeError, ValueError):
        raise ValueError(f"a shift is two numbers (dy, dx) in pixels, got {shift!r}") from None
    if not (math.isfinite(dy) and math.isfinite(dx)):
        raise ValueError(f"a shift must be finite, got {shift!r}")
    return dy + 0.0, dx + 0.0


def slice_metrics(slice_yx, *, bits: int, pixel_um=(0.5, 0.5), previous=None,
                  known_shift=None, upsample: int = DEFAULT_UPSAMPLE) -> dict:
    """Quality metrics of one slice (a JSON-ready dict of floats).

    Parameters
    ----------
    slice_yx : array_like
        The slice ``(y, x)``, detector counts (uint8/uint16, or floats in counts).
    bits : int
        Detector bit depth: full scale is ``2**bits - 1``.
    pixel_um : tuple of float, optional
        Pixel size ``(y, x)`` in µm (for ``shift_um``).
    previous : array_like, optional
        The slice before it (same shape): the shift is measured against it.  None: the
        first slice, no shift.
    known_shift : tuple of float, optional
        The shift ``(dy, dx)`` against `previous`, already known (e.g. computed for
        motion correction): used instead of estimating it again (``shift_match`` is then
        None).
    upsample : int, optional
        Sub-pixel resolution of :func:`estimate_shift`.

    Returns
    -------
    dict
        ``shift_px`` ``[dy, dx]`` (the displacement of this slice's content against the
        previous slice, :func:`estimate_shift`'s convention), ``shift_um`` (the same in
        µm), ``shift_abs_um`` (its length), ``shift_match`` (0..1, see
        :func:`estimate_shift`) -- all None without `previous` and `known_shift` --;
        ``focus`` (:func:`focus_measure`), ``noise_sigma`` (:func:`noise_sigma`, counts),
        ``snr`` (:func:`snr_of`), ``saturated`` (fraction of pixels ``>= 2**bits - 1``),
        ``mean`` (counts), and ``ms``: the time of each metric and the ``total``.
    """
    t_all = time.perf_counter()
    img = _check_image(slice_yx, "slice")
    bits = _check_bits(bits)
    py, px = _pixel_um(pixel_um)
    full = float(2 ** bits - 1)
    ms: dict[str, float] = {}
    out: dict[str, Any] = {"shift_px": None, "shift_um": None, "shift_abs_um": None,
                           "shift_match": None}
    t = time.perf_counter()
    shift = None
    if known_shift is not None:
        shift = _shift_pair(known_shift)
    elif previous is not None:
        prev = _check_image(previous, "previous")
        shift, match = estimate_shift(prev, img, upsample=upsample, saturation=full,
                                      return_match=True)
        out["shift_match"] = match
    if shift is not None:
        out["shift_px"] = [shift[0], shift[1]]
        out["shift_um"] = [shift[0] * py, shift[1] * px]
        out["shift_abs_um"] = float(math.hypot(shift[0] * py, shift[1] * px))
    ms["shift"] = (time.perf_counter() - t) * 1e3
    t = time.perf_counter()
    f = img.astype(np.float32)
    mean = float(f.mean(dtype=np.float64))
    ms["mean"] = (time.perf_counter() - t) * 1e3
    t = time.perf_counter()
    out["focus"] = focus_measure(f, mean=mean)
    ms["focus"] = (time.perf_counter() - t) * 1e3
    t = time.perf_counter()
    sigma = noise_sigma(img)
    ms["noise"] = (time.perf_counter() - t) * 1e3
    t = time.perf_counter()
    out["snr"] = snr_of(f, sigma)
    ms["snr"] = (time.perf_counter() - t) * 1e3
    t = time.perf_counter()
    out["saturated"] = float(np.count_nonzero(img >= full) / img.size)
    ms["saturated"] = (time.perf_counter() - t) * 1e3
    out["noise_sigma"] = sigma
    out["mean"] = mean
    ms["total"] = (time.perf_counter() - t_all) * 1e3
    out["ms"] = {k: round(v, 3) for k, v in ms.items()}
    return out


# --------------------------------------------------------------------------
# thresholds and warnings
# --------------------------------------------------------------------------
_PARSE_KEYS = {
    "shift": "max_shift_um", "max_shift_um": "max_shift_um", "motion": "max_shift_um",
    "focus": "focus_ratio", "focus_ratio": "focus_ratio",
    "focus_window": "focus_window", "window": "focus_window",
    "saturated": "max_saturated", "max_saturated": "max_saturated",
    "saturation": "max_saturated",
    "snr": "min_snr", "min_snr": "min_snr",
}
_KEYS_TEXT = "shift, focus, focus_window, saturated, snr"


@dataclasses.dataclass
class Thresholds:
    """When a slice's metrics give a warning (any field None: that check is off).

    Attributes
    ----------
    max_shift_um : float or None
        ``motion``: the shift against the previous slice is longer than this (µm).
        Default 3 µm (6 pixels of 0.5 µm; a few times the apparent in-plane drift of
        the clean phantom's structure between slices, 0.2 µm at 1024², 0.5 µm at 512²).
    focus_ratio : float or None
        ``focus``: the focus measure is below this fraction of the median focus of the
        previous ``focus_window`` slices (those not flagged for focus themselves, so a
        lasting loss keeps being flagged).  Default 0.5: the clean phantom never drops
        below 0.87 x; a Gaussian blur of 1 pixel already gives ~0.3 x.
    focus_window : int
        Slices the focus median looks back over (default 8).
    max_saturated : float or None
        ``saturated``: more than this fraction of the pixels at full scale
        (``>= 2**bits - 1``).  Default 0.005 (0.5 %; the clean phantom has at most
        0.07 %).
    min_snr : float or None
        ``snr``: the SNR (:func:`snr_of`) is below this.  Default 2 (the clean phantom
        is above 3.5; a frame of noise alone gives about 0).
    """

    max_shift_um: float | None = 3.0
    focus_ratio: float | None = 0.5
    focus_window: int = 8
    max_saturated: float | None = 0.005
    min_snr: float | None = 2.0

    def __post_init__(self):
        for name in ("max_shift_um", "focus_ratio", "max_saturated", "min_snr"):
            v = getattr(self, name)
            if v is None:
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
                raise ValueError(f"threshold {name} must be a number or None, got {v!r}")
            v = float(v)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"threshold {name} must be a finite number >= 0, got {v!r}")
            if name in ("max_saturated", "focus_ratio") and v > 1:
                raise ValueError(f"threshold {name} must be in 0..1, got {v!r}")
            setattr(self, name, v)
        w = self.focus_window
        if isinstance(w, bool) or int(w) != w or int(w) < 1:
            raise ValueError(f"threshold focus_window must be an integer >= 1, got {w!r}")
        self.focus_window = int(w)

    @classmethod
    def parse(cls, text: str | None) -> "Thresholds":
        """Thresholds from ``"shift=3,focus=0.5,saturated=0.01,snr=2"``.

        Keys: ``shift`` (µm), ``focus`` (ratio), ``focus_window`` (slices),
        ``saturated`` (fraction), ``snr`` (or the field names); a value
        ``off`` turns that check off.  Keys not given keep their defaults; empty text
        or None gives the defaults.

        Raises
        ------
        ValueError
            Naming the bad item: an unknown key, a missing ``=``, a repeated key or a
            value that is not a valid number for its key.
        """
        if text is None:
            return cls()
        if not isinstance(text, str):
            raise ValueError(f"thresholds must be text like 'shift=3,focus=0.5', got {text!r}")
        kw: dict[str, Any] = {}
        for item in (p.strip() for p in text.split(",")):
            if not item:
                continue
            key, eq, value = item.partition("=")
            key, value = key.strip().lower(), value.strip()
            if not eq or not key:
                raise ValueError(f"threshold {item!r}: expected KEY=VALUE (keys: {_KEYS_TEXT})")
            field = _PARSE_KEYS.get(key)
            if field is None:
                raise ValueError(f"unknown threshold {key!r} (keys: {_KEYS_TEXT})")
            if field in kw:
                raise ValueError(f"threshold {key!r} given twice")
            if value.lower() in ("off", "none"):
                if field == "focus_window":
                    raise ValueError(f"threshold {key}={value}: focus_window cannot be off")
                kw[field] = None
                continue
            try:
                num = float(value)
            except ValueError:
                raise ValueError(f"threshold {key}={value!r}: not a number") from None
            if field == "focus_window":
                if not (num.is_integer() and num >= 1):
                    raise ValueError(f"threshold {key}={value!r}: must be an integer >= 1")
                kw[field] = int(num)
                continue
            if not (math.isfinite(num) and num >= 0):
                raise ValueError(f"threshold {key}={value!r}: must be a finite number >= 0")
            if field in ("max_saturated", "focus_ratio") and num > 1:
                raise ValueError(f"threshold {key}={value!r}: must be in 0..1")
            kw[field] = num
        return cls(**kw)

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)

    def check(self, metrics: dict, history: Sequence[dict] = ()) -> list[dict]:
        """The warnings of one slice.

        Parameters
        ----------
        metrics : dict
            :func:`slice_metrics` of the slice, or a :class:`QualityMonitor` row; the
            keys ``index`` and ``previous_index``, when present, name the slices in the
            messages.
        history : sequence of dict
            The rows (or metrics) of the slices before it, oldest first; a row's
            ``warnings`` tell which were flagged for focus themselves.

        Returns
        -------
        list of dict
            One ``{"kind", "message", "value", "limit"}`` per warning, kinds in
            :data:`WARNING_KINDS` order.
        """
        out: list[dict] = []
        idx = metrics.get("index")
        prev_idx = metrics.get("previous_index")
        # what a person reads: slices counted from 1 (as lscem acquire's lines), with depth
        depth = metrics.get("depth_um")
        name = (f"slice {idx + 1}" if isinstance(idx, int) else "this slice") + (
            f" (z {depth:.1f} µm)" if isinstance(depth, (int, float)) else "")
        prev = (f"slice {prev_idx + 1}" if isinstance(prev_idx, int)
                else f"slice {idx}" if isinstance(idx, int) else "the previous slice")

        def warn(kind, message, value, limit):
            out.append({"kind": kind, "message": message, "value": value, "limit": limit})

        d = metrics.get("shift_abs_um")
        if d is None and metrics.get("shift_um") is not None:
            d = float(math.hypot(*metrics["shift_um"]))
        if self.max_shift_um is not None and d is not None and d > self.max_shift_um:
            warn("motion", f"{name} moved {d:.1f} µm against {prev} (limit "
                 f"{self.max_shift_um:g} µm)", d, self.max_shift_um)
        focus = metrics.get("focus")
        if self.focus_ratio is not None and focus is not None:
            ref = [h["focus"] for h in history
                   if h.get("focus") is not None
                   and not any(w.get("kind") == "focus" for w in h.get("warnings") or ())]
            ref = ref[-self.focus_window:]
            if ref:
                med = statistics.median(ref)
                if med > 0 and focus < self.focus_ratio * med:
                    warn("focus", f"{name} is out of focus: focus {focus:.3g} is "
                         f"{focus / med:.2f} x the median of the previous {len(ref)} slice(s) "
                         f"(limit {self.focus_ratio:g} x)", focus / med, self.focus_ratio)
        sat = metrics.get("saturated")
        if self.max_saturated is not None and sat is not None and sat > self.max_saturated:
            warn("saturated", f"{name}: {100 * sat:.2f} % of its pixels are saturated (limit "
                 f"{100 * self.max_saturated:g} %)", sat, self.max_saturated)
        snr = metrics.get("snr")
        if self.min_snr is not None and snr is not None and snr < self.min_snr:
            warn("snr", f"{name}: SNR {snr:.2f} is below {self.min_snr:g}", snr, self.min_snr)
        return out


def check(metrics: dict, history: Sequence[dict] = (), thresholds: Thresholds | None = None
          ) -> list[dict]:
    """:meth:`Thresholds.check` with `thresholds` (default: the defaults)."""
    return (thresholds or Thresholds()).check(metrics, history)


# --------------------------------------------------------------------------
# the monitor
# --------------------------------------------------------------------------
_STOP = object()


class QualityMonitor:
    """Quality metrics and warnings of every slice, on a worker thread.

    :meth:`submit` never blocks: it copies the slice and queues it with the slice
    submitted before it (the pair the shift is measured on); when the queue holds
    `maxsize` slices already, the slice's row is dropped (counted in :attr:`dropped`)
    -- but it still becomes the previous slice of the next one, so every shift is
    against the slice acquired just before, whatever was dropped.  The worker (a
    daemon thread) computes :func:`slice_metrics` and the warnings
    (:meth:`Thresholds.check` against the rows so far), appends the row to
    :attr:`rows` and calls ``on_row(row)``; an exception in ``on_row`` or in the
    metrics is recorded in :attr:`errors` and never stops the worker.

    A row: ``index``, ``depth_um``, ``previous_index`` (None for the first slice),
    the metrics of :func:`slice_metrics`, and ``warnings`` (list of dicts) -- or, if
    the metrics failed, ``error`` (text) and no metrics.

    Parameters
    ----------
    bits : int
        Detector bit depth (saturation at ``2**bits - 1``).
    pixel_um : tuple of float, optional
        Pixel size ``(y, x)``, µm.
    thresholds : Thresholds or str, optional
        Warning thresholds (a :meth:`Thresholds.parse` text is accepted); default the
        defaults.
    maxsize : int, optional
        Slices the queue holds (default 8).
    on_row : callable, optional
        ``on_row(row)``, called from the worker thread after each row.
    """

    def __init__(self, *, bits: int, pixel_um=(0.5, 0.5), thresholds=None, maxsize: int = 8,
                 on_row: Callable[[dict], Any] | None = None,
                 upsample: int = DEFAULT_UPSAMPLE):
        self.bits = _check_bits(bits)
        self.pixel_um = _pixel_um(pixel_um)
        if isinstance(thresholds, str):
            thresholds = Thresholds.parse(thresholds)
        if thresholds is not None and not isinstance(thresholds, Thresholds):
            raise ValueError(f"thresholds must be a Thresholds, its text or None, got "
                             f"{thresholds!r}")
        self.thresholds = thresholds or Thresholds()
        if int(maxsize) != maxsize or int(maxsize) < 1:
            raise ValueError(f"maxsize must be an integer >= 1, got {maxsize!r}")
        self.maxsize = int(maxsize)
        self.on_row = on_row
        self.upsample = int(upsample)
        self.dropped = 0
        self.dropped_indices: list[int] = []
        self.submitted = 0
        self.errors: list[str] = []
        self._rows: list[dict] = []
        self._lock = threading.Lock()
        self._queue: queue.Queue = queue.Queue(maxsize=self.maxsize)
        self._previous: tuple[int, np.ndarray] | None = None
        self._closed = False
        self._thread = threading.Thread(target=self._work, name="lscem-quality", daemon=True)
        self._thread.start()

    # caller side -----------------------------------------------------------
    def submit(self, index: int, depth_um: float, slice_yx, known_shift=None) -> bool:
        """Queue one slice; returns False if its row was dropped (queue full).

        Call it from one thread (the slices' order defines the pairs).

        Parameters
        ----------
        index : int
            The slice's index (its row's ``index``).
        depth_um : float
            Its depth, µm.
        slice_yx : array_like
            The slice (copied: the caller may reuse the buffer).
        known_shift : tuple of float, optional
            Its shift ``(dy, dx)`` against the slice submitted before it, if the caller
            has computed it already (e.g. for motion correction).
        """
        if self._closed:
            raise RuntimeError("the quality monitor is closed")
        data = np.array(slice_yx, copy=True)
        if data.ndim != 2:
            raise ValueError(f"a slice is 2-D (y, x), got shape {data.shape}")
        if known_shift is not None:
            known_shift = _shift_pair(known_shift)
        prev = self._previous
        self._previous = (int(index), data)
        item = (int(index), float(depth_um), data, prev, known_shift)
        with self._lock:
            self.submitted += 1
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            with self._lock:
                self.dropped += 1
                self.dropped_indices.append(int(index))
            return False
        return True

    def close(self, timeout: float | None = None) -> bool:
        """Let the worker finish every queued slice, then stop it.

        Returns True when it has (False: `timeout` seconds passed first; the worker
        goes on and stops after the queued slices).  Later :meth:`submit` calls raise.
        """
        t_end = None if timeout is None else time.monotonic() + float(timeout)
        if not self._closed:
            self._closed = True
            try:
                self._queue.put(_STOP, timeout=None if t_end is None
                                else max(0.0, t_end - time.monotonic()))
            except queue.Full:
                self._stop_later()
                return False
        self._thread.join(None if t_end is None else max(0.0, t_end - time.monotonic()))
        return not self._thread.is_alive()

    def _stop_later(self):
        def put():
            self._queue.put(_STOP)

        threading.Thread(target=put, name="lscem-quality-close", daemon=True).start()

    def __enter__(self) -> "QualityMonitor":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def rows(self) -> list[dict]:
        """The rows so far, in submission order (a copy)."""
        with self._lock:
            return list(self._rows)

    @property
    def closed(self) -> bool:
        return self._closed

    def summary(self) -> dict:
        """The session report's quality section (JSON-ready).

        ``thresholds``; ``rows`` (count), ``submitted``, ``dropped`` and
        ``dropped_indices``; ``errors``; ``warnings``: per kind in
        :data:`WARNING_KINDS`, ``count`` and the ``slices`` (indices) flagged;
        ``metrics``: min, median and max over the rows of each of
        :data:`SUMMARY_METRICS` (None where no row has it).
        """
        with self._lock:
            rows = list(self._rows)
            dropped, dropped_idx = self.dropped, list(self.dropped_indices)
            submitted, errors = self.submitted, list(self.errors)
        warnings = {k: {"count": 0, "slices": []} for k in WARNING_KINDS}
        for r in rows:
            for w in r.get("warnings") or ():
                e = warnings.setdefault(w["kind"], {"count": 0, "slices": []})
                e["count"] += 1
                if r["index"] not in e["slices"]:
                    e["slices"].append(r["index"])
        metrics = {}
        for name in SUMMARY_METRICS:
            if name == "ms_total":
                vals = [r["ms"]["total"] for r in rows if isinstance(r.get("ms"), dict)]
            else:
                vals = [r[name] for r in rows if r.get(name) is not None]
            metrics[name] = ({"min": float(min(vals)), "median": float(statistics.median(vals)),
                              "max": float(max(vals))} if vals else None)
        return {"thresholds": self.thresholds.as_dict(), "rows": len(rows),
                "submitted": submitted, "dropped": dropped, "dropped_indices": dropped_idx,
                "errors": errors, "warnings": warnings, "metrics": metrics}

    # worker side -----------------------------------------------------------
    def _work(self) -> None:
        while True:
            item = self._queue.get()
            if item is _STOP:
                return
            index, depth, data, prev, known = item
            row: dict[str, Any] = {"index": index, "depth_um": depth,
                                   "previous_index": None if prev is None else prev[0]}
            try:
                m = slice_metrics(data, bits=self.bits, pixel_um=self.pixel_um,
                                  previous=None if prev is None else prev[1],
                                  known_shift=known if prev is not None else None,
                                  upsample=self.upsample)
                row.update(m)
                row["warnings"] = self.thresholds.check(row, self._rows)
            except Exception as exc:  # noqa: BLE001 - one bad slice never stops the monitor
                row["error"] = f"{type(exc).__name__}: {exc}"
                row["warnings"] = []
                with self._lock:
                    self.errors.append(f"slice {index}: {row['error']}")
            with self._lock:
                self._rows.append(row)
            if self.on_row is not None:
                try:
                    self.on_row(row)
                except Exception as exc:  # noqa: BLE001 - a callback never stops the monitor
                    with self._lock:
                        self.errors.append(f"on_row (slice {index}): {type(exc).__name__}: {exc}")


# --------------------------------------------------------------------------
# motion correction and injection
# --------------------------------------------------------------------------
def apply_shift(slice_yx, shift, *, order: int = 3, mode: str = "nearest") -> np.ndarray:
    """Move the content of `slice_yx` by `shift` ``(dy, dx)`` pixels (sub-pixel).

    :func:`scipy.ndimage.shift` with a cubic spline (`order` 3); the pixels the move
    uncovers take the nearest edge pixel's value (`mode` ``"nearest"``: no invented
    dark or bright border that a MIP or MinIP would pick up; at most ``|shift|``
    pixels wide).  The result has the input's dtype and shape; integer slices are
    rounded, and every result is clipped to the input's own range, so the spline's
    overshoot never creates a new extreme (a 12-bit slice stays 12-bit).  To register
    a slice whose content moved by ``s`` (:func:`estimate_shift`), apply ``-s``.
    """
    a = _check_image(slice_yx, "slice")
    dy, dx = _shift_pair(shift)
    if dy == 0 and dx == 0:
        return a.copy()
    f = ndimage.shift(a.astype(np.float32), (dy, dx), order=int(order), mode=mode,
                      output=np.float32)
    lo, hi = a.min(), a.max()
    if a.dtype.kind in "ui":
        np.rint(f, out=f)
    np.clip(f, np.float32(lo), np.float32(hi), out=f)
    return f.astype(a.dtype)


class MotionCorrector:
    """Successive in-plane shifts added up into each slice's displacement against
    slice 0.

    ``add(shift)`` takes the shift of a slice against the one before it
    (:func:`estimate_shift`: the content's displacement; None or no call for slice 0)
    and returns the cumulative displacement ``(dy, dx)`` of that slice against slice 0;
    ``apply_shift(slice, -cumulative)`` (or :meth:`correct`) registers it onto slice 0.
    The recording keeps raw slices; the registered ones go to compositing.
    """

    def __init__(self):
        self.reset()

    def reset(self) -> None:
        self._cum = (0.0, 0.0)
        self.count = 0
        self.history: list[tuple[float, float]] = []

    @property
    def cumulative(self) -> tuple[float, float]:
        """The displacement of the last slice added against slice 0 (pixels)."""
        return self._cum

    def add(self, shift) -> tuple[float, float]:
        """Add the shift of the next slice against the one before it; returns its
        displacement against slice 0.  The first call's shift (slice 0's, against
        nothing) should be None or (0, 0)."""
        if shift is not None:
            dy, dx = _shift_pair(shift)
            self._cum = (self._cum[0] + dy, self._cum[1] + dx)
        self.count += 1
        self.history.append(self._cum)
        return self._cum

    def correct(self, slice_yx, shift, **kw) -> tuple[np.ndarray, tuple[float, float]]:
        """:meth:`add` the slice's shift, then register it onto slice 0:
        ``(apply_shift(slice_yx, -cumulative), cumulative)``."""
        cum = self.add(shift)
        return apply_shift(slice_yx, (-cum[0], -cum[1]), **kw), cum


def _drift_jitter(drift, jitter) -> tuple[tuple[float, float], float]:
    try:
        d = tuple(float(v) for v in drift)
    except (TypeError, ValueError):
        raise ValueError(f"drift must be two numbers (dy, dx) in pixels per slice, "
                         f"got {drift!r}") from None
    if len(d) != 2 or not all(math.isfinite(v) for v in d):
        raise ValueError(f"drift must be two finite numbers (dy, dx) in pixels per slice, "
                         f"got {drift!r}")
    try:
        j = float(jitter)
    except (TypeError, ValueError):
        raise ValueError(f"jitter must be a number >= 0 (pixels), got {jitter!r}") from None
    if not (math.isfinite(j) and j >= 0):
        raise ValueError(f"jitter must be a finite number >= 0 (pixels), got {jitter!r}")
    return (d[0] + 0.0, d[1] + 0.0), j


def inject_motion(stack, *, drift=(0.0, 0.0), jitter: float = 0.0, seed: int = 0,
                  order: int = 3, mode: str = "reflect") -> tuple[np.ndarray, np.ndarray]:
    """Probe motion replayed into a stack, with its truth.

    Slice ``k`` is moved (:func:`scipy.ndimage.shift`, cubic spline) by
    ``truth[k] = k * drift + j_k``, ``j_k`` a seeded normal random offset of standard
    deviation `jitter` per axis (``j_0 = 0``: slice 0 is the reference and stays put).
    Uncovered borders are filled by reflecting the slice (`mode` ``"reflect"``), so
    they keep the tissue's texture rather than a flat or dark band; integer slices are
    rounded and every slice clipped to its own range (dtype and bit depth kept).

    Parameters
    ----------
    stack : array_like
        ``(z, y, x)`` slices.
    drift : tuple of float, optional
        Steady displacement per slice ``(dy, dx)``, pixels.
    jitter : float, optional
        Standard deviation of the random per-slice offset, pixels (default 0).
    seed : int, optional
        Seed of the jitter.

    Returns
    -------
    moved : numpy.ndarray
        The moved stack (same shape and dtype).
    truth : numpy.ndarray
        ``(z, 2)`` float64: each slice's displacement against slice 0 in pixels, in
        :func:`estimate_shift`'s convention (``estimate_shift(moved[k-1], moved[k])``
        estimates ``truth[k] - truth[k-1]``; ``apply_shift(moved[k], -truth[k])``
        undoes it).
    """
    s = np.asarray(stack)
    if s.ndim != 3:
        raise ValueError(f"stack must be 3-D (z, y, x), got shape {s.shape}")
    d, j = _drift_jitter(drift, jitter)
    nz = s.shape[0]
    rng = np.random.default_rng(int(seed))
    jit = rng.normal(0.0, j, size=(nz, 2)) if j > 0 else np.zeros((nz, 2))
    truth = np.arange(nz, dtype=np.float64)[:, None] * np.array(d)[None, :] + jit
    if nz:
        truth[0] = 0.0
    out = np.empty_like(s)
    for k in range(nz):
        out[k] = apply_shift(s[k], truth[k], order=order, mode=mode)
    return out, truth


def parse_motion(text: str) -> tuple[tuple[float, float], float]:
    """``"DY,DX[,JITTER]"`` (pixels per slice, jitter std in pixels) ->
    ``((dy, dx), jitter)``, for :func:`inject_motion`'s ``drift`` and ``jitter``.

    Raises
    ------
    ValueError
        On anything else, naming what is wrong.
    """
    if not isinstance(text, str):
        raise ValueError(f"motion must be text 'DY,DX[,JITTER]', got {text!r}")
    parts = [p.strip() for p in text.split(",")]
    if len(parts) not in (2, 3) or not all(parts):
        raise ValueError(f"motion {text!r}: expected DY,DX or DY,DX,JITTER (pixels per slice, "
                         f"jitter std in pixels)")
    vals = []
    for name, p in zip(("DY", "DX", "JITTER"), parts):
        try:
            v = float(p)
        except ValueError:
            raise ValueError(f"motion {text!r}: {name} {p!r} is not a number") from None
        if not math.isfinite(v):
            raise ValueError(f"motion {text!r}: {name} must be finite, got {p!r}")
        vals.append(v)
    if len(vals) == 3 and vals[2] < 0:
        raise ValueError(f"motion {text!r}: JITTER must be >= 0, got {parts[2]!r}")
    return (vals[0] + 0.0, vals[1] + 0.0), (vals[2] + 0.0 if len(vals) == 3 else 0.0)
