"""Rendered images to files: the display picture and the raw numbers, one window rule.

What a render writes is chosen by the extension of the path (case-insensitive), checked
by :func:`check_output` before any work starts:

==============  ==========================================================================
``.png``        the 8-bit display image: grey modes through the display window, alpha the
                premultiplied RGBA over black; a ``lscem`` text chunk records mode, window
                and source.  Nearest also writes ``NAME-depth.png`` beside it (black: the
                shallowest hit, white: the deepest, as a picture; the numbers are in the
                float outputs)
``.tif/.tiff``  float32, ImageJ-readable: grey ``YX``; alpha the premultiplied RGBA as
                ``CYX`` (4 planes); nearest the value and the depth in µm as ``CYX`` (2
                planes, NaN where no sample reached the threshold)
``.npy``        float32: ``(H, W)``, ``(H, W, 4)`` (alpha), ``(2, H, W)`` (nearest: value,
                depth)
``/dev/null``   accepted: the render runs, nothing is written
==============  ==========================================================================

The float outputs hold ``Frame.image`` (and ``Frame.depth``) exactly.

The display window (:func:`default_window`) is one rule for every picture lscem makes --
``lscem render``'s PNG and the live images of ``lscem acquire`` alike: integer data map
0 .. the full scale of their bit depth (8 bits for uint8; 12 bits for uint16 data that
fit in 12 bits, as the endomicroscope's detector counts do, else 16), float data 0 (or
the minimum, if negative) .. the 99.9th percentile of the volume.  ``--window LO,HI``
overrides it.  A session fixes it at its start.

Every file is written to a temporary name beside it and renamed into place, so a viewer
never sees half a file; a failed write (a full disk) removes the temporary file.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import numpy as np

__all__ = ["OutputError", "IMAGE_EXTENSIONS", "check_output", "default_window", "channel_window", "bits_for",
           "bits_of", "float_window", "check_window", "check_writable_dir",
           "display_u8", "write_image", "write_png_u8", "atomic_write", "remove_temporaries",
           "write_channel_image"]

#: extension -> what it holds
IMAGE_EXTENSIONS = {".png": "8-bit display image", ".tif": "float32 image (ImageJ)",
                    ".tiff": "float32 image (ImageJ)", ".npy": "float32 array"}


class OutputError(ValueError):
    """An output path that cannot be written, named before any work is done."""


def _is_devnull(path: Path) -> bool:
    try:
        return os.path.samefile(path, os.devnull)
    except OSError:
        return str(path) == os.devnull


def _nearest_existing(path: Path) -> Path:
    p = path.absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def check_writable_dir(folder: Path, what: str) -> None:
    """Raise OutputError unless files can be created in ``folder`` (or in the nearest
    existing folder above it, where the rest would be created)."""
    base = _nearest_existing(folder)
    if not base.is_dir():
        raise OutputError(f"{what}: {base} is not a folder")
    try:
        fd, probe = tempfile.mkstemp(prefix=".lscem-write-test-", dir=base)
    except OSError as e:
        raise OutputError(f"{what}: cannot write in {base} ({e.strerror or e})") from None
    os.close(fd)
    os.unlink(probe)


def check_output(path, *, what: str = "-o") -> Path | None:
    """The output path, checked: a known extension, not a folder, in a place that can be
    written.  ``/dev/null`` gives None (render, write nothing).  Raises OutputError."""
    p = Path(path)
    if _is_devnull(p):
        return None
    if p.is_dir():
        raise OutputError(f"{what} {path}: is a folder; give a file name ending in "
                          f"{', '.join(IMAGE_EXTENSIONS)}")
    ext = p.suffix.lower()
    if ext not in IMAGE_EXTENSIONS:
        raise OutputError(f"{what} {path}: unknown output type {p.suffix or '(no extension)'!r}; "
                          f"use " + ", ".join(f"{e} ({k})" for e, k in IMAGE_EXTENSIONS.items()))
    check_writable_dir(p.parent, f"{what} {path}")
    return p


def bits_for(data: np.ndarray) -> int | None:
    """The bit depth of integer data (8; 12 for uint16 that fit 12 bits, else 16); None
    for float data."""
    d = np.asarray(data)
    if d.dtype.kind not in "ui":
        return None
    return bits_of(d.dtype, int(d.max()) if d.size else 0)


def bits_of(dtype, vmax) -> int | None:
    """:func:`bits_for` from the dtype and the largest value (how MPI ranks agree on it)."""
    dt = np.dtype(dtype)
    if dt == np.uint8:
        return 8
    if dt.kind in "ui":
        return 12 if vmax <= 4095 else 16
    return None


def float_window(sub: np.ndarray) -> tuple[float, float]:
    """``(min(0, vmin), p99.9)`` of a float volume's subsample (lscem.render.subsample)."""
    finite = sub[np.isfinite(sub)] if sub.size else sub
    if finite.size == 0:
        return 0.0, 1.0
    lo = min(0.0, float(finite.min()))
    hi = float(np.percentile(finite, 99.9))
    if not hi > lo:
        hi = float(finite.max()) if float(finite.max()) > lo else lo + 1.0
    return lo, hi


def default_window(data: np.ndarray, bits: int | None = None) -> tuple[float, float]:
    """The display window of a volume (module docstring): ``(0, 2**bits - 1)`` for integer
    data, :func:`float_window` of the ~2-million-voxel subsample for float data."""
    d = np.asarray(data)
    b = bits if bits is not None else bits_for(d)
    if b is not None:
        return 0.0, float((1 << int(b)) - 1)
    from .render import subsample

    return float_window(np.asarray(subsample(d), np.float64))


def channel_window(data: np.ndarray) -> tuple[float, float]:
    """The display window of one channel of a blend (``--channels`` without ``--window``):
    the 0.1th .. 99.9th percentile of its subsample (lscem.render.subsample), whatever its
    dtype, each channel its own, as Fiji's auto contrast and napari's composites start
    from each channel's own range.  The detector's full scale (:func:`default_window`)
    would leave a dim channel invisible beside a bright one in an additive blend (the
    real 2-channel confocal stack: one channel up to ~7500 of 65535), and a channel's
    background pedestal would tint the whole picture."""
    from .render import subsample

    sub = np.asarray(subsample(np.asarray(data)), np.float64)
    finite = sub[np.isfinite(sub)]
    if finite.size == 0:
        return 0.0, 1.0
    lo, hi = (float(v) for v in np.percentile(finite, (0.1, 99.9)))
    if not hi > lo:
        hi = float(finite.max()) if float(finite.max()) > lo else lo + 1.0
    return lo, hi


def check_window(window) -> tuple[float, float]:
    lo, hi = (float(v) for v in window)
    if not (np.isfinite(lo) and np.isfinite(hi) and hi > lo):
        raise OutputError(f"the display window needs finite LO < HI, got {lo:g},{hi:g}")
    return lo, hi


def display_u8(image: np.ndarray, window: tuple[float, float] | None) -> np.ndarray:
    """The 8-bit picture: grey through ``window`` (non-finite black), or premultiplied
    RGBA ``(H, W, 4)`` composited over black as RGB."""
    from .display import to_u8, unit_levels

    img = np.asarray(image, np.float64)
    if img.ndim == 3:
        return to_u8(img[..., :3])
    lo, hi = check_window(window)
    return to_u8(unit_levels(img, lo, hi))


def _read_umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


#: The process's umask, read once at import (reading it means setting it, which is not
#: thread-safe): written files get the permissions open() would give them.
_UMASK = _read_umask()


#: atomic_write's temporaries: ``.{stem}.XXXXXXXX.tmp{suffix}`` beside the file.
TEMPORARY_GLOB = ".*.tmp*"


def atomic_write(path: Path, write) -> Path:
    """Run ``write(tmp_path)`` and rename the result into place; the temporary file is
    removed whatever happens (a KeyboardInterrupt that lands inside this function's own
    clean-up can still leave one: :func:`remove_temporaries` sweeps a folder at the end)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = None
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}",
                                   dir=path.parent)
        os.close(fd)
        write(Path(tmp))
        os.chmod(tmp, 0o666 & ~_UMASK)   # mkstemp's 0600 -> what open() would give
        os.replace(tmp, path)
    finally:
        if tmp is not None and os.path.exists(tmp):
            os.unlink(tmp)
    return path


def remove_temporaries(folder) -> list[Path]:
    """Remove what :func:`atomic_write` left in ``folder`` (not below it) when a second
    interrupt ended a write mid-way; returns the files removed."""
    gone = []
    for p in Path(folder).glob(TEMPORARY_GLOB):
        if p.is_file() and ".tmp" in p.name:
            try:
                p.unlink()
                gone.append(p)
            except OSError:
                pass
    return gone


def write_png_u8(path, u8: np.ndarray, text: dict | None = None) -> Path:
    """An 8-bit grey or RGB PNG, atomically, with an optional ``lscem`` text chunk."""
    from PIL import Image, PngImagePlugin

    info = None
    if text:
        info = PngImagePlugin.PngInfo()
        info.add_text("lscem", json.dumps(text, sort_keys=True, default=float))
    return atomic_write(Path(path), lambda tmp: Image.fromarray(u8).save(tmp, format="PNG",
                                                                        pnginfo=info))


def _float_planes(mode: str, image: np.ndarray, depth: np.ndarray | None, tiff: bool):
    """(array, ImageJ axes) of the float outputs: nearest (2, H, W); alpha (4, H, W) for
    ImageJ (planes first), (H, W, 4) in .npy (as Frame.image); grey (H, W)."""
    img = np.asarray(image, np.float32)
    if mode == "nearest":
        d = np.asarray(depth, np.float32) if depth is not None else np.full_like(img, np.nan)
        return np.stack([img, d]), "CYX"
    if img.ndim == 3:
        return (np.ascontiguousarray(np.moveaxis(img, -1, 0)) if tiff else img), "CYX"
    return img, "YX"


def write_image(path, mode: str, image: np.ndarray, depth: np.ndarray | None = None, *,
                window: tuple[float, float] | None = None, meta: dict | None = None,
                z_um: np.ndarray | None = None, z_range_um=None) -> list[Path]:
    """Write a rendered image as its extension says (module docstring); returns the files
    written (none for /dev/null).  ``z_um`` (tissue depth in µm of each pixel's sample,
    NaN: none) and ``z_range_um`` (the colour scale) make MIP/minIP's depth-coded PNG."""
    p = check_output(path)
    if p is None:
        return []
    ext = p.suffix.lower()
    if ext == ".png":
        text = {"mode": mode, **(meta or {})}
        if np.asarray(image).ndim == 2:
            text["window"] = list(check_window(window))
        out = [write_png_u8(p, display_u8(image, window), text)]
        if mode in ("mip", "minip"):
            if z_um is not None:
                from .pictures import depth_coded, with_depth_legend

                pic = with_depth_legend(depth_coded(image, z_um, window, z_range_um), z_range_um)
                dpath = p.with_name(p.stem + "-depth.png")
                out.append(write_png_u8(dpath, pic, {**text, "depth_um_range": list(z_range_um),
                                                     "colour": "tissue depth of the sample"}))
        elif depth is not None:
            hit = np.isfinite(depth)
            hi = float(depth[hit].max()) if hit.any() else 0.0
            dwin = (0.0, hi if hi > 0 else 1.0)
            dpath = p.with_name(p.stem + "-depth.png")
            out.append(write_png_u8(dpath, display_u8(np.where(hit, depth, 0.0), dwin),
                                    {"mode": mode, "depth_um_window": list(dwin), **(meta or {})}))
        return out
    arr, axes = _float_planes(mode, image, depth, tiff=ext != ".npy")
    return [_write_floats(p, ext, arr, axes)]


def _write_floats(p: Path, ext: str, arr: np.ndarray, axes: str) -> Path:
    """``arr`` as ``.npy``, or as an ImageJ TIFF with ``axes``, written atomically."""
    if ext == ".npy":
        def _npy(tmp):
            with open(tmp, "wb") as fh:
                np.save(fh, arr)
        return atomic_write(p, _npy)
    import tifffile

    def _tif(tmp):
        tifffile.imwrite(tmp, arr, imagej=True, metadata={"axes": axes})
    return atomic_write(p, _tif)


def write_channel_image(path, mode: str, images: np.ndarray, rgb8: np.ndarray,
                        depths=None, *, meta: dict | None = None) -> list[Path]:
    """Write a multi-channel render (:class:`lscem.multichannel.ChannelFrame`) as its
    extension says; returns the files written (none for /dev/null).

    ``.png``: the blended 8-bit RGB picture ``rgb8`` (its ``lscem`` text chunk: mode,
    channels, colours, windows, ``meta``).  ``.tif`` / ``.npy``: the float32 outputs per
    channel -- ``(C, H, W)`` finished images in data units (ImageJ: ``CYX``); nearest
    ``(2, C, H, W)``, plane 0 the values and plane 1 the hit depths in µm along the ray
    (NaN: no hit; ImageJ: ``ZCYX``, two "slices" of C channels)."""
    p = check_output(path)
    if p is None:
        return []
    ext = p.suffix.lower()
    if ext == ".png":
        return [write_png_u8(p, np.ascontiguousarray(rgb8), {"mode": mode, **(meta or {})})]
    img = np.asarray(images, np.float32)
    axes = "CYX"
    arr = img
    if mode == "nearest":
        dep = np.stack([np.asarray(d, np.float32) if d is not None else np.full_like(i, np.nan)
                        for d, i in zip(depths or [None] * len(img), img)])
        arr, axes = np.stack([img, dep]), "ZCYX"
    return [_write_floats(p, ext, arr, axes)]
