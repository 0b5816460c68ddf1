"""What lscem shows a person beyond a grey image: depth in colour, a side view, a montage.

A MIP alone says how bright the brightest structure on each ray is, not where it lies;
an endomicroscopist scanning down through epithelium wants both.  The pictures here are
8-bit RGB built from a render's image and its depth map (``Frame.depth``: the depth along
the ray of the maximum, minimum or first hit) on the host, with NumPy and Pillow:

:func:`depth_coded`
    colour = the tissue depth (µm below slice 0) of the sample that made the pixel,
    through :data:`DEPTH_STOPS` (warm at the surface, cool deep down); brightness = the
    image through the display window.  The depth scale is fixed by the caller (a session
    fixes it to its whole planned depth), so a colour means the same depth in every frame.
:func:`with_depth_legend`
    the picture with a colour bar and its µm ticks in a strip below it (the image pixels
    are not touched).
:func:`side_view`
    an x-z section: the MIP over a thin slab of rows (``half_um`` either side of a row)
    of every slice acquired so far, rows of slices to come black, each slice stretched to
    its z spacing in pixels of the x spacing (aspect-correct); it grows downwards as
    slices arrive.
:func:`montage`
    panels side by side on one canvas, each with a caption.

Sizes and colours are choices for the display, documented where they are set.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["DEPTH_STOPS", "depth_colors", "depth_coded", "with_depth_legend", "side_view",
           "with_depth_axis", "montage", "caption_font"]

#: Colour stops of the depth code, (fraction of the depth range, (r, g, b) in 0..1): red
#: at the surface through yellow, green and cyan to blue at the deepest.  Colours between
#: stops are interpolated and scaled to a largest channel of 1, so a pixel's brightness
#: (its largest channel) is the image's, whatever its depth.
DEPTH_STOPS: tuple = (
    (0.00, (1.00, 0.30, 0.20)),
    (0.25, (1.00, 0.85, 0.15)),
    (0.50, (0.35, 1.00, 0.35)),
    (0.75, (0.15, 0.85, 1.00)),
    (1.00, (0.50, 0.45, 1.00)),
)


def depth_colors(frac: np.ndarray) -> np.ndarray:
    """RGB (..., 3) float32 in 0..1 of depth fractions in 0..1 (clipped; NaN: black)."""
    f = np.asarray(frac, np.float64)
    xs = np.array([s[0] for s in DEPTH_STOPS])
    cs = np.array([s[1] for s in DEPTH_STOPS])
    fin = np.isfinite(f)
    fc = np.clip(np.where(fin, f, 0.0), 0.0, 1.0)
    out = np.stack([np.interp(fc, xs, cs[:, c]) for c in range(3)], axis=-1)
    out /= out.max(axis=-1, keepdims=True)      # between stops too: brightest channel 1
    out[~fin] = 0.0
    return out.astype(np.float32)


def _check_window(window) -> tuple[float, float]:
    lo, hi = (float(v) for v in window)
    if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo):
        raise ValueError(f"the display window needs finite LO < HI, got {lo:g},{hi:g}")
    return lo, hi


def _check_range(z_range_um) -> tuple[float, float]:
    z0, z1 = (float(z) for z in z_range_um)
    if not (math.isfinite(z0) and math.isfinite(z1) and z1 > z0):
        raise ValueError(f"depth range must be two finite numbers lo < hi in µm, got {z_range_um!r}")
    return z0, z1


def depth_coded(image: np.ndarray, z_um: np.ndarray, window, z_range_um) -> np.ndarray:
    """The depth-coded picture, (H, W, 3) uint8.

    Parameters
    ----------
    image : (H, W) array
        The render's grey image (a MIP, say).
    z_um : (H, W) array
        Tissue depth in µm of the sample behind each pixel (NaN: none; black).
    window : (lo, hi)
        Display window of ``image`` (lscem.outputs.default_window).
    z_range_um : (lo, hi)
        Depths mapped to the first and the last colour of :data:`DEPTH_STOPS`.
    """
    from .display import unit_levels

    img = np.asarray(image, np.float64)
    z = np.asarray(z_um, np.float64)
    if img.ndim != 2 or z.shape != img.shape:
        raise ValueError(f"image and depth must be two images of one shape, got {img.shape} "
                         f"and {z.shape}")
    lo, hi = _check_window(window)
    z0, z1 = _check_range(z_range_um)
    v = unit_levels(img, lo, hi)
    rgb = depth_colors((z - z0) / (z1 - z0)) * v[..., None]
    return np.rint(rgb * 255.0).astype(np.uint8)


def caption_font(size: int):
    """Pillow's bundled font at ``size`` pixels (its bitmap font where FreeType is absent)."""
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=max(8, int(size)))
    except (TypeError, OSError, ImportError):          # Pillow without FreeType
        return ImageFont.load_default()


def _ticks(z0: float, z1: float, n: int = 5) -> list[float]:
    """Round tick values in [z0, z1] (1, 2, 5 x 10^k apart), about n of them."""
    span = z1 - z0
    raw = span / max(1, n - 1)
    mag = 10 ** math.floor(math.log10(raw))
    step = min((m * mag for m in (1, 2, 5, 10)), key=lambda s: abs(s - raw))
    first = math.ceil(z0 / step - 1e-9) * step
    out = []
    t = first
    while t <= z1 + 1e-9 * span:
        out.append(round(t, 10))
        t += step
    return out


def with_depth_legend(rgb: np.ndarray, z_range_um, title: str = "depth below surface (um)"
                      ) -> np.ndarray:
    """``rgb`` (H, W, 3) uint8 with a strip below it: the depth code's colour bar over
    ``z_range_um`` with ticks and ``title``.  Returns a new (H + strip, W, 3) array."""
    from PIL import Image, ImageDraw

    rgb = np.asarray(rgb, np.uint8)
    h, w = rgb.shape[:2]
    z0, z1 = _check_range(z_range_um)
    fs = int(np.clip(round(w / 40), 10, 22))           # text height: readable at any width
    bar_h = max(6, fs // 2 + 2)
    strip = fs * 3 + bar_h + 6
    canvas = Image.new("RGB", (w, h + strip), (0, 0, 0))
    canvas.paste(Image.fromarray(rgb, "RGB"), (0, 0))
    draw = ImageDraw.Draw(canvas)
    font = caption_font(fs)
    x0, x1 = int(0.08 * w), int(0.92 * w)
    y_bar = h + fs + 6
    cols = depth_colors(np.linspace(0.0, 1.0, max(2, x1 - x0)))
    bar = np.repeat((cols * 255).astype(np.uint8)[None], bar_h, axis=0)
    canvas.paste(Image.fromarray(bar, "RGB"), (x0, y_bar))
    draw.text((w // 2, h + 3), title, fill=(230, 230, 230), font=font, anchor="mt")
    for t in _ticks(z0, z1):
        x = x0 + (t - z0) / (z1 - z0) * (x1 - x0 - 1)
        draw.line([(x, y_bar + bar_h), (x, y_bar + bar_h + 3)], fill=(230, 230, 230))
        draw.text((x, y_bar + bar_h + 4), f"{t:g}", fill=(230, 230, 230), font=font, anchor="mt")
    return np.asarray(canvas)


def side_view(data: np.ndarray, nz: int, spacing, window, *, total: int | None = None,
              row: int | None = None, half_um: float = 5.0) -> np.ndarray:
    """The x-z section of the first ``nz`` slices of ``data`` (z, y, x), (Z, W) uint8.

    Each output row block is one slice: the maximum over the rows ``row`` +- ``half_um``
    (default the middle row), through ``window``; a slice takes ``dz / dx`` pixel rows
    (rounded, at least 1) so the section is aspect-correct.  ``total`` slices are laid
    out (default ``nz``); those not yet acquired are black, so the picture keeps its size
    and fills downwards as a session goes on.
    """
    from .display import to_u8, unit_levels

    dz, dy, dx = (float(s) for s in spacing)
    total = int(total if total is not None else nz)
    nz = int(nz)
    if not 0 <= nz <= min(total, data.shape[0]):
        raise ValueError(f"side view of {nz} slices from a stack of {data.shape[0]} "
                         f"({total} planned)")
    ny, nx = data.shape[1:]
    row = ny // 2 if row is None else int(row)
    if not 0 <= row < ny:
        raise ValueError(f"side-view row {row} outside 0..{ny - 1}")
    half = max(0, int(round(half_um / dy)))
    r0, r1 = max(0, row - half), min(ny, row + half + 1)
    rep = max(1, int(round(dz / dx)))
    out = np.zeros((total * rep, nx), np.uint8)
    if nz:
        sec = np.asarray(data[:nz, r0:r1, :]).max(axis=1)           # (nz, x)
        lo, hi = _check_window(window)
        out[: nz * rep] = np.repeat(to_u8(unit_levels(sec, lo, hi)), rep, axis=0)
    return out


#: A side view shorter than this is enlarged (whole pixels) before its axis is drawn.
SIDE_MIN_ROWS = 160


def with_depth_axis(section: np.ndarray, dz_um: float, rows_per_slice: int, nz: int
                    ) -> np.ndarray:
    """A side view (:func:`side_view`) with a depth axis: a margin on the left with ticks
    in µm at the slices' centres, and a marker at the newest of the ``nz`` slices.
    Returns (Z, margin + W) uint8 grey.

    A section under :data:`SIDE_MIN_ROWS` rows (a thin or small stack: 25 slices of 147
    pixels make 50 rows) is first enlarged by a whole factor, each pixel a block, so that
    the labels are drawn at a size the picture can carry, not scaled up with it later
    (the montage); ticks closer than a label's height are left out."""
    from PIL import Image, ImageDraw

    sec = np.asarray(section, np.uint8)
    k = max(1, -(-SIDE_MIN_ROWS // max(1, sec.shape[0])))
    k = min(k, max(1, 2048 // max(1, sec.shape[1])))         # and at most 2048 wide
    if k > 1:
        sec = np.repeat(np.repeat(sec, k, axis=0), k, axis=1)
        rows_per_slice *= k
    h, w = sec.shape
    total = h // max(1, rows_per_slice)
    fs = int(np.clip(round(w / 60), 10, 18))
    margin = fs * 4
    canvas = Image.new("L", (margin + w, h + fs + 4), 0)
    canvas.paste(Image.fromarray(sec, "L"), (margin, fs + 4))
    draw = ImageDraw.Draw(canvas)
    font = caption_font(fs)
    draw.text((margin, 1), "depth (um)", fill=220, font=font)
    z_end = max(dz_um, (total - 1) * dz_um)
    last_y = None
    for t in _ticks(0.0, z_end):
        y = fs + 4 + (t / dz_um + 0.5) * rows_per_slice
        if last_y is not None and y - last_y < fs + 2:
            continue                                  # would overlap the label above
        last_y = y
        draw.line([(margin - 5, y), (margin - 1, y)], fill=220)
        draw.text((margin - 7, y), f"{t:g}", fill=220, font=font, anchor="rm")
    if nz:
        y = fs + 4 + (nz - 0.5) * rows_per_slice
        draw.polygon([(margin - 1, y), (margin - 6, y - 4), (margin - 6, y + 4)], fill=255)
    return np.asarray(canvas)


def montage(rows, *, height: int = 360, gap: int = 8, title: str | None = None
            ) -> np.ndarray:
    """Rows of captioned panels ``[[(picture, caption), ...], ...]`` (grey or RGB uint8)
    on black, (H, W, 3) uint8: the first row's panels scaled to ``height`` (aspect kept)
    side by side; each later row scaled to the first row's width."""
    from PIL import Image, ImageDraw

    def load(pic):
        a = np.asarray(pic, np.uint8)
        return Image.fromarray(a, "L" if a.ndim == 2 else "RGB").convert("RGB")

    rows = [[(load(p), c) for p, c in row] for row in rows if row]
    if not rows:
        raise ValueError("montage of no panels")
    fs = max(12, height // 22)
    font = caption_font(fs)

    def scaled(row, h):
        return [(im.resize((max(1, round(im.width * h / im.height)), max(1, round(h))),
                           Image.Resampling.LANCZOS), c) for im, c in row]

    laid = [scaled(rows[0], height)]
    width = sum(im.width for im, _ in laid[0]) + gap * (len(laid[0]) - 1)
    for row in rows[1:]:
        aspect = sum(im.width / im.height for im, _ in row)     # width per unit height
        h = (width - gap * (len(row) - 1)) / aspect
        laid.append(scaled(row, h))
    cap_h = fs + 8
    top = (fs + 10) if title else 0
    total_h = top + sum(cap_h + max(im.height for im, _ in row) + gap for row in laid)
    canvas = Image.new("RGB", (width + 2 * gap, total_h + gap), (0, 0, 0))
    draw = ImageDraw.Draw(canvas)
    if title:
        draw.text((gap, 4), title, fill=(240, 240, 240), font=font)
    y = top + gap
    for row in laid:
        x = gap
        for im, cap in row:
            draw.text((x + im.width // 2, y + cap_h - 3), cap, fill=(230, 230, 230), font=font,
                      anchor="md")
            canvas.paste(im, (x, y + cap_h))
            x += im.width + gap
        y += cap_h + max(im.height for im, _ in row) + gap
    return np.asarray(canvas)
