"""Colour blending of multi-channel renders: the rules, and float64 references.

Each channel c (of C = 1..4, :class:`lscem.channels.ChannelSettings`) has a colour
``k_c = (r, g, b)`` in [0, 1] and, in the grey modes, a display window
``(lo_c, hi_c)`` in data units.

Grey modes: mip, minip, average, nearest -- additive, clipped
-------------------------------------------------------------
Every channel is rendered on its own, as one channel is today (its own extremum,
average or first hit along each ray; nearest with the channel's own threshold), and
"finished" (:func:`lscem.render.finish`: the float32 image in data units, 0 where a
ray met no sample).  The pixel's colour is then, per RGB component j::

    w_c    = clip((I_c - lo_c) / (hi_c - lo_c), 0, 1)        (non-finite I_c -> 0)
    RGB_j  = clip( sum_c  w_c * k_c[j] ,  0, 1)

that is: each channel windowed to [0, 1] and multiplied by its colour, the products
added, the sum clipped to [0, 1].  This is Fiji's composite display ("Composite Sum":
each channel through its LUT, the RGB values added and saturated) and napari's
``additive`` blending of layers with a linear colormap from black to the colour.
A channel in grey (white) alone gives the grey picture of a 1-channel render.  The
8-bit picture is ``rint(255 * RGB)`` (:func:`to_rgb8`); Fiji adds 8-bit values, so it
may differ by one level where a channel's 8-bit rounding matters.

Alpha: per-sample merge, front to back
--------------------------------------
Along a ray, at each sample the kernel reads every channel's value ``v_c``, classifies
it through the channel's transfer function (``rgb_c, a_c = TF_c(v_c)``: straight
colour, opacity already corrected for the step, ``a' = 1 - (1 - a)^(dt/unit)``), and
merges the channels into one sample before compositing::

    e_c   = k_c * rgb_c                                (elementwise: the channel's emission)
    a_s   = 1 - prod_c (1 - a_c)                       (the sample's opacity)
    s_s   = sum_c a_c * e_c                            (its premultiplied colour: emissions added)

then composites the merged sample front to back, exactly as one channel does::

    C += (1 - A) * s_s          A += (1 - A) * a_s

with early ray termination when ``A >= ert`` (the sample that crosses it is
included).  With one channel in white this is today's single-channel compositing.
Opacity combines like independent absorbers (the light getting through is the product
of what each channel lets through), emission adds (two channels at one place shine
together); so ``C`` may exceed ``A`` -- and 1 -- where bright channels overlap: the
picture clips each component to [0, 1] (premultiplied over black, :func:`alpha_rgb`).
The result is one premultiplied RGBA image, not one per channel: per-channel alpha
images cannot be merged afterwards (occlusion between channels depends on the order
of their samples along the ray).  :func:`composite_rays` is the float64 reference of
this rule for the kernels' tests.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["window_unit", "blend_additive", "to_rgb8", "composite", "alpha_rgb",
           "merge_samples", "classify", "composite_rays"]

GREY_MODES = ("mip", "minip", "average", "nearest")


def _colours(colours, n: int) -> np.ndarray:
    k = np.asarray(colours, dtype=np.float64)
    if k.shape != (n, 3):
        raise ValueError(f"need one RGB colour per channel: ({n}, 3), got {k.shape}")
    if not np.all(np.isfinite(k)) or k.min() < 0 or k.max() > 1:
        raise ValueError("colours must be finite RGB values in [0, 1]")
    return k


def _windows(windows, n: int) -> np.ndarray:
    w = np.asarray(windows, dtype=np.float64)
    if w.shape != (n, 2):
        raise ValueError(f"need one window (lo, hi) per channel: ({n}, 2), got {w.shape}")
    if not np.all(np.isfinite(w)) or not np.all(w[:, 1] > w[:, 0]):
        raise ValueError(f"every window needs finite lo < hi, got {w.tolist()}")
    return w


def _images(images) -> np.ndarray:
    img = np.asarray(images)
    if img.ndim == 2:
        img = img[None]
    if img.ndim != 3 or img.shape[0] < 1 or img.dtype.kind not in "biuf":
        raise ValueError(f"images must be (C, H, W) real arrays, got {img.shape} {img.dtype}")
    return img


def window_unit(images, windows) -> np.ndarray:
    """Every channel through its window: ``clip((I_c - lo_c) / (hi_c - lo_c), 0, 1)`` as
    float64 ``(C, H, W)``, non-finite values 0."""
    img = _images(images)
    w = _windows(windows, img.shape[0])
    x = img.astype(np.float64)
    lo, hi = w[:, 0, None, None], w[:, 1, None, None]
    u = np.clip((x - lo) / (hi - lo), 0.0, 1.0)
    return np.where(np.isfinite(x), u, 0.0)


def blend_additive(images, colours, windows) -> np.ndarray:
    """The grey modes' colour picture (module docstring): ``(H, W, 3)`` float32 in [0, 1].

    Parameters
    ----------
    images : array (C, H, W)
        The finished image of every channel (data units), in channel order.
    colours : array (C, 3)
        RGB in [0, 1] per channel.
    windows : array (C, 2)
        ``(lo, hi)`` per channel, data units.
    """
    u = window_unit(images, windows)
    k = _colours(colours, u.shape[0])
    rgb = np.einsum("chw,cj->hwj", u, k)
    return np.clip(rgb, 0.0, 1.0).astype(np.float32)


def alpha_rgb(rgba) -> np.ndarray:
    """The picture of a (merged) premultiplied RGBA image: its colour over black, each
    component clipped to [0, 1]; ``(H, W, 3)`` float32."""
    a = np.asarray(rgba, dtype=np.float64)
    if a.ndim != 3 or a.shape[2] != 4:
        raise ValueError(f"an alpha image is (H, W, 4) premultiplied RGBA, got {a.shape}")
    c = np.nan_to_num(a[..., :3], nan=0.0, posinf=1.0, neginf=0.0)
    return np.clip(c, 0.0, 1.0).astype(np.float32)


def to_rgb8(rgb) -> np.ndarray:
    """``rint(255 * clip(rgb, 0, 1))`` as uint8 (non-finite: 0)."""
    x = np.nan_to_num(np.asarray(rgb, dtype=np.float64), nan=0.0, posinf=1.0, neginf=0.0)
    return np.rint(np.clip(x, 0.0, 1.0) * 255.0).astype(np.uint8)


def composite(mode: str, images, settings) -> tuple[np.ndarray, np.ndarray]:
    """The colour picture of a multi-channel render: ``(rgb float32, rgb uint8)``.

    Parameters
    ----------
    mode : str
        ``mip``, ``minip``, ``average``, ``nearest`` (``images`` is ``(C, H, W)``, one
        finished image per channel, blended additively) or ``alpha`` (``images`` is the
        kernel's one merged ``(H, W, 4)`` premultiplied RGBA image).
    settings : lscem.channels.ChannelSettings
        Colours and windows (every window must be set for the grey modes).
    """
    if mode == "alpha":
        rgb = alpha_rgb(images)
    elif mode in GREY_MODES:
        wins = settings.windows
        if any(w is None for w in wins):
            raise ValueError("every channel needs its display window for the colour picture")
        rgb = blend_additive(images, settings.colours, wins)
    else:
        raise ValueError(f"unknown mode {mode!r}")
    return rgb, to_rgb8(rgb)


# ----------------------------------------------------------------------------------
# alpha: the per-sample rule in float64 (the kernels' reference)
# ----------------------------------------------------------------------------------


def merge_samples(rgba, colours) -> np.ndarray:
    """Merge the channels of classified samples into one premultiplied sample.

    Parameters
    ----------
    rgba : array (C, ..., 4)
        Per channel, straight colour and step-corrected opacity of each sample.
    colours : array (C, 3)

    Returns
    -------
    numpy.ndarray (..., 4)
        ``(s_s, a_s)``: premultiplied colour ``sum_c a_c k_c rgb_c`` and opacity
        ``1 - prod_c (1 - a_c)`` (module docstring), float64.
    """
    x = np.asarray(rgba, dtype=np.float64)
    if x.ndim < 2 or x.shape[-1] != 4:
        raise ValueError(f"samples must be (C, ..., 4) RGBA, got {x.shape}")
    k = _colours(colours, x.shape[0])
    k = k.reshape((k.shape[0],) + (1,) * (x.ndim - 2) + (3,))
    a = x[..., 3]
    out = np.empty(x.shape[1:], np.float64)
    out[..., :3] = np.sum(a[..., None] * k * x[..., :3], axis=0)
    out[..., 3] = 1.0 - np.prod(1.0 - a, axis=0)
    return out


def classify(values, tf, dt: float, *, tf_size: int = 256) -> np.ndarray:
    """Sample values through a transfer function as the kernels do, in float64: the
    table resampled to ``tf_size`` rows over u, opacity corrected for ``dt`` µm, linear
    interpolation between rows (as :func:`lscem.reference.reference_render`);
    ``(..., 4)`` straight RGBA."""
    v = np.asarray(values, dtype=np.float64)
    u_rows = np.linspace(0.0, 1.0, tf_size)
    src = np.linspace(0.0, 1.0, tf.table.shape[0])
    table = np.stack([np.interp(u_rows, src, tf.table[:, c]) for c in range(4)], axis=1)
    table[:, 3] = 1.0 - (1.0 - table[:, 3]) ** (dt / tf.unit)
    u = np.clip((v - tf.lo) / (tf.hi - tf.lo), 0.0, 1.0) * (tf_size - 1)
    k = np.minimum(u.astype(np.int64), tf_size - 2)
    f = (u - k)[..., None]
    return table[k] + f * (table[k + 1] - table[k])


def composite_rays(samples, colours, *, tfs: Sequence | None = None, dt: float | None = None,
                   count=None, ert: float | None = None, tf_size: int = 256) -> np.ndarray:
    """Front-to-back compositing of multi-channel samples along rays (float64 reference).

    Parameters
    ----------
    samples : array
        Either ``(C, R, S)`` sample values (then ``tfs``, one TransferFunction per
        channel, and ``dt`` classify them, :func:`classify`) or ``(C, R, S, 4)``
        already classified straight RGBA with step-corrected opacity.  R rays, S
        samples each, front first.
    colours : array (C, 3)
    count : array (R,) of int, optional
        Samples each ray really has (the first ``count[r]``); default all S.
    ert : float, optional
        Early ray termination: a ray stops after the sample that takes A to ``ert``
        or above.

    Returns
    -------
    numpy.ndarray (R, 4)
        Premultiplied RGBA per ray (module docstring).
    """
    x = np.asarray(samples, dtype=np.float64)
    if x.ndim == 3:
        if tfs is None or dt is None:
            raise ValueError("sample values (C, R, S) need tfs (one per channel) and dt")
        if len(tfs) != x.shape[0]:
            raise ValueError(f"{len(tfs)} transfer functions for {x.shape[0]} channels")
        x = np.stack([classify(x[c], tfs[c], dt, tf_size=tf_size) for c in range(x.shape[0])])
    if x.ndim != 4 or x.shape[-1] != 4:
        raise ValueError(f"samples must be (C, R, S) values or (C, R, S, 4) RGBA, got {x.shape}")
    _, nr, ns, _ = x.shape
    n = np.full(nr, ns) if count is None else np.asarray(count, dtype=np.int64)
    merged = merge_samples(x, colours)                     # (R, S, 4)
    out = np.zeros((nr, 4))
    for r in range(nr):
        c = np.zeros(3)
        a = 0.0
        for i in range(int(n[r])):
            s = merged[r, i]
            w = 1.0 - a
            c = c + w * s[:3]
            a = a + w * s[3]
            if ert is not None and a >= ert:
                break
        out[r, :3], out[r, 3] = c, a
    return out
