"""Reading confocal slice stacks, parsing CLI arguments and writing PNG images.

:func:`read_stack` reads TIFF (plain, ImageJ hyperstack, OME-TIFF, Zeiss LSM)
and NumPy ``.npy`` files into a :class:`Stack`: a 3-D ``(z, y, x)`` array in
native byte order plus its voxel spacing ``(z, y, x)`` in micrometres when the
file records it; :func:`read_channels` reads up to four channels of it together
into a :class:`ChannelStack` ``(c, z, y, x)`` (docs/channels.md).  Every problem
with a file is reported as a :class:`StackError` that names the file.

TIFF parsing is left to :mod:`tifffile`; this module only picks the series
and channel, finds the voxel size in the format's metadata, and checks the
result.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import struct
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

# Recordings are read by lscem.recording; what it shares with this module (the error
# type, the pixel types, the spacing check, the tifffile log catcher) lives in
# lscem.stackbase, which both import -- so the import graph has no cycle -- and stays
# importable from here under its old names (lscem.io.StackError, lscem.io.check_spacing).
from .recording import is_recording, read_recording
from .stackbase import SUPPORTED_DTYPES, StackError, _catch_tifffile_log, check_spacing
from .stackbase import _LogCatcher  # noqa: F401 - old name, kept importable

__all__ = [
    "Stack",
    "ChannelStack",
    "StackError",
    "ParseError",
    "read_stack",
    "read_channels",
    "check_spacing",
    "parse_spacing",
    "parse_size",
    "write_png",
    "SUPPORTED_DTYPES",
]

_TIFF_MAGIC = (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+")
_NPY_MAGIC = b"\x93NUMPY"


class ParseError(argparse.ArgumentTypeError, ValueError):
    """A command-line value (spacing, size) is malformed.

    A :class:`ValueError`; also an :class:`argparse.ArgumentTypeError`, so
    ``argparse`` shows the message itself when the parser is used as an
    argument ``type``.
    """


@dataclass
class Stack:
    """A slice stack read from a file.

    Attributes
    ----------
    data : numpy.ndarray
        3-D array ``(z, y, x)``, C-contiguous, native byte order, dtype one
        of uint8, uint16, float32.  A single plane has ``z == 1``.
    spacing : tuple of float or None
        Voxel spacing ``(z, y, x)`` in micrometres, or None when the file
        does not record all three (then ``metadata["partial_spacing"]`` holds
        the known components, None for unknown ones).
    source : str
        The path that was read.
    metadata : dict
        What was found and done: ``format`` (``"npy"``, ``"tiff"``,
        ``"imagej"``, ``"ome"``, ``"lsm"``, ``"lscem-recording"``), ``axes``,
        ``shape`` and ``dtype`` as stored, ``channel`` and ``channels``,
        ``spacing_source``, ``partial_spacing`` and ``notes`` (list of
        human-readable remarks on conversions and choices).
    """

    data: np.ndarray
    spacing: tuple[float, float, float] | None
    source: str
    metadata: dict[str, Any] = field(default_factory=dict)

    @property
    def shape(self) -> tuple[int, int, int]:
        """Shape ``(z, y, x)`` of :attr:`data`."""
        return self.data.shape  # type: ignore[return-value]


# --------------------------------------------------------------------------
# spacing and CLI parsing
# --------------------------------------------------------------------------


def parse_spacing(text: str) -> tuple[float, float, float]:
    """Parse ``"z,y,x"`` (micrometres), e.g. ``"3,0.5,0.5"``, for ``--spacing``.

    Parameters
    ----------
    text : str
        Three comma-separated positive numbers; spaces are allowed.

    Returns
    -------
    tuple of float
        ``(z, y, x)`` in micrometres.

    Raises
    ------
    ParseError
        If the text is not three positive finite numbers.
    """
    parts = [p.strip() for p in str(text).split(",")]
    if len(parts) != 3 or not all(parts):
        raise ParseError(f"spacing must be 'z,y,x' in um (three comma-separated numbers), got {text!r}")
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise ParseError(f"spacing must be 'z,y,x' in um, got non-numbers in {text!r}") from None
    try:
        return check_spacing(values)
    except ValueError as exc:
        raise ParseError(f"{exc} (from {text!r})") from None


def parse_size(text: str) -> tuple[int, int]:
    """Parse an image size ``"WIDTHxHEIGHT"``, e.g. ``"512x512"``.

    Parameters
    ----------
    text : str
        Two positive integers separated by ``x``, ``X`` or ``×``.

    Returns
    -------
    tuple of int
        ``(width, height)`` in pixels.

    Raises
    ------
    ParseError
        If the text is malformed or a dimension is not a positive integer.
    """
    m = re.fullmatch(r"\s*(\S+?)\s*[xX\u00d7]\s*(\S+?)\s*", str(text))
    if not m:
        raise ParseError(f"size must be 'WIDTHxHEIGHT', e.g. '512x512', got {text!r}")
    try:
        width, height = int(m.group(1)), int(m.group(2))
    except ValueError:
        raise ParseError(f"size must be two integers 'WIDTHxHEIGHT', got {text!r}") from None
    if width < 1 or height < 1:
        raise ParseError(f"size must be positive, got {text!r}")
    return width, height


# --------------------------------------------------------------------------
# reading
# --------------------------------------------------------------------------

# micrometres per unit
_UNITS = {
    "um": 1.0,
    "micron": 1.0,
    "microns": 1.0,
    "micrometer": 1.0,
    "micrometre": 1.0,
    "micrometers": 1.0,
    "micrometres": 1.0,
    "nm": 1e-3,
    "nanometer": 1e-3,
    "nanometre": 1e-3,
    "mm": 1e3,
    "millimeter": 1e3,
    "millimetre": 1e3,
    "cm": 1e4,
    "m": 1e6,
    "meter": 1e6,
    "metre": 1e6,
    "a": 1e-4,  # angstrom (after normalisation)
}


def _unit_factor(unit: Any) -> float | None:
    """Micrometres per ``unit`` or None when not a known length unit."""
    if not isinstance(unit, str):
        return None
    u = unit.strip().lower()
    u = u.replace("\\u00b5", "u").replace("\u00b5", "u").replace("\u03bc", "u")
    u = u.replace("\u00c5", "a").replace("\u212b", "a")
    return _UNITS.get(u)


def _sniff(path: Path) -> str:
    with open(path, "rb") as f:
        head = f.read(8)
    if head.startswith(_NPY_MAGIC):
        return "npy"
    if head[:4] in _TIFF_MAGIC:
        return "tiff"
    if not head:
        raise StackError(f"{path}: file is empty")
    raise StackError(f"{path}: not a TIFF or .npy file (unrecognised first bytes {head[:8]!r})")


def _resolution_um(page, unit_factor: float | None) -> tuple[float | None, float | None]:
    """(y, x) pixel size in um from the resolution tags, given um per unit."""
    if unit_factor is None:
        return None, None
    out = []
    for name in ("YResolution", "XResolution"):
        tag = page.tags.get(name)
        if tag is None:
            out.append(None)
            continue
        value = tag.value
        try:
            num, den = value if isinstance(value, tuple) else (value, 1)
            res = float(num) / float(den)
        except (TypeError, ValueError, ZeroDivisionError):
            out.append(None)
            continue
        out.append(unit_factor / res if math.isfinite(res) and res > 0 else None)
    return out[0], out[1]


def _ome_spacing(xml: str) -> tuple[float | None, float | None, float | None]:
    root = ET.fromstring(xml)
    for el in root.iter():
        if el.tag.rsplit("}", 1)[-1] == "Pixels":
            values = []
            for ax in ("Z", "Y", "X"):
                raw = el.get(f"PhysicalSize{ax}")
                factor = _unit_factor(el.get(f"PhysicalSize{ax}Unit", "\u00b5m"))
                try:
                    v = float(raw) * factor if raw is not None and factor is not None else None
                except ValueError:
                    v = None
                values.append(v if v is not None and math.isfinite(v) and v > 0 else None)
            return values[0], values[1], values[2]
    return None, None, None


def _tiff_spacing(tif, page, meta: dict) -> tuple[tuple[float | None, float | None, float | None], str | None]:
    """Find (z, y, x) spacing in um in a TIFF's metadata and say where from."""
    if tif.is_lsm:
        lsm = tif.lsm_metadata or {}
        vals = []
        for ax in ("Z", "Y", "X"):
            v = lsm.get(f"VoxelSize{ax}")
            # metres in the file; values far below a nanometre are placeholders
            vals.append(float(v) * 1e6 if isinstance(v, (int, float)) and v > 1e-12 else None)
        if lsm.get("DimensionZ", 0) == 1 and vals[0] is not None:
            meta["notes"].append("LSM file has one plane; its z voxel size is kept")
        return (vals[0], vals[1], vals[2]), "lsm"
    if tif.is_ome:
        try:
            return _ome_spacing(tif.ome_metadata), "ome"
        except ET.ParseError:
            meta["notes"].append("OME-XML could not be parsed; no spacing from it")
    if tif.is_imagej:
        ij = tif.imagej_metadata or {}
        factor = _unit_factor(ij.get("unit"))
        y, x = _resolution_um(page, factor)
        z = None
        if factor is not None and isinstance(ij.get("spacing"), (int, float)) and ij["spacing"] > 0:
            z = float(ij["spacing"]) * factor
        if factor is None and ij.get("unit") is not None:
            meta["notes"].append(f"ImageJ unit {ij.get('unit')!r} is not a length unit; spacing unknown")
        return (z, y, x), "imagej"
    desc = page.description or ""
    if desc.startswith("{") and '"lscem_recording"' in desc:
        try:
            info = json.loads(desc)
            z, y, x = check_spacing(info["spacing"])
            meta["format"] = "lscem-recording"
            return (z, y, x), "lscem-recording"
        except (ValueError, KeyError, TypeError):
            pass
    # plain TIFF: only a centimetre resolution unit is physical (inch is usually DPI)
    unit = page.tags.get("ResolutionUnit")
    if unit is not None and int(unit.value) == 3:
        y, x = _resolution_um(page, 1e4)
        return (None, y, x), "tiff"
    return (None, None, None), None


def _check_extents(path: Path, series, size: int) -> None:
    """Raise StackError if the series' image data run past the end of the file."""
    if series.dataoffset is not None:
        if series.dataoffset + series.nbytes > size:
            raise StackError(
                f"{path}: truncated file: image data end at byte {series.dataoffset + series.nbytes}, "
                f"the file has {size} bytes"
            )
        return
    for page in series.pages:
        if page is None:
            raise StackError(f"{path}: corrupt file: a page of the image series cannot be read")
        for off, cnt in zip(page.dataoffsets, page.databytecounts):
            if off + cnt > size:
                raise StackError(f"{path}: truncated file: image data end at byte {off + cnt}, the file has {size} bytes")


def _read_tiff(path: Path, meta: dict) -> tuple[np.ndarray, str, tuple, str | None]:
    import tifffile

    size = path.stat().st_size
    if is_recording(path):
        # an acquisition recording (lscem.recording): its own reader gives every slice's depth
        # and timestamp, recovers a file cut short, and says so when it holds no slice yet
        return _read_recording(path, meta)
    if _first_ifd_offset(path) == 0:
        raise StackError(f"{path}: TIFF file holds no image (its header points at no page)")
    try:
        with _catch_tifffile_log() as log, tifffile.TiffFile(path) as tif:
            first = tif.pages.first.description or ""
            if first.startswith('{"lscem_recording"'):
                # a recording of format 1 (BigTIFF, JSON descriptions): tifffile's series
                # detection would take the JSON descriptions for its "shaped" format
                return _read_recording(path, meta)
            if not tif.series:
                raise StackError(f"{path}: TIFF file holds no image")
            series = tif.series[0]  # the image; LSM thumbnails are later series
            page = tif.pages.first
            if len(tif.series) > 1:
                meta["notes"].append(f"read the first of {len(tif.series)} image series")
            meta["format"] = (
                "lsm" if tif.is_lsm else "ome" if tif.is_ome else "imagej" if tif.is_imagej else "tiff"
            )
            meta["byteorder"] = "big" if tif.byteorder == ">" else "little"
            if getattr(page, "photometric", None) == 3:
                meta["notes"].append("palette-colour image: raw index values, colour map not applied")
            _check_extents(path, series, size)
            if tif.is_imagej:
                declared = (tif.imagej_metadata or {}).get("images")
                frames = math.prod(series.shape) // math.prod(page.shape)
                if isinstance(declared, int) and declared > 0 and frames != declared:
                    raise StackError(
                        f"{path}: truncated or corrupt ImageJ file: header declares {declared} images, "
                        f"the file holds {frames}"
                    )
            data = series.asarray()
            axes = series.axes
            spacing, source = _tiff_spacing(tif, page, meta)
            if log.messages:
                raise StackError(f"{path}: corrupt TIFF: {log.messages[0]}")
    except StackError:
        raise
    except (tifffile.TiffFileError, ValueError, struct.error, OSError, EOFError, IndexError, KeyError) as exc:
        raise StackError(f"{path}: corrupt or unsupported TIFF file: {exc}") from None
    except MemoryError:
        raise StackError(
            f"{path}: corrupt or unsupported TIFF file: its header asks for more memory than this machine has"
        ) from None
    except Exception as exc:  # tifffile lets others through on a corrupt file (ZeroDivisionError, RuntimeError)
        raise StackError(f"{path}: corrupt or unsupported TIFF file: {type(exc).__name__}: {exc}") from None
    return data, axes, spacing, source


def _first_ifd_offset(path: Path) -> int | None:
    """The header's offset of the first page (0: none), None if the header is cut short."""
    with open(path, "rb") as f:
        head = f.read(16)
    order = {b"II": "<", b"MM": ">"}.get(head[:2])
    if order is None or len(head) < 8:
        return None
    version = struct.unpack(order + "H", head[2:4])[0]
    if version == 42:
        return struct.unpack(order + "I", head[4:8])[0]
    if version == 43 and len(head) >= 16:  # BigTIFF
        return struct.unpack(order + "Q", head[8:16])[0]
    return None


def _read_recording(path: Path, meta: dict):
    stack, spacing, depths, timestamps = read_recording(path)
    meta["format"] = "lscem-recording"
    meta["depths_um"] = list(depths)
    meta["timestamps"] = list(timestamps)
    # a recording of C > 1 channels reads as (c, z, y, x)
    return stack, "ZYX" if stack.ndim == 3 else "CZYX", tuple(spacing), "lscem-recording"


def _read_npy(path: Path, meta: dict) -> tuple[np.ndarray, str]:
    try:
        data = np.load(path, allow_pickle=False)
    except ValueError as exc:
        raise StackError(f"{path}: unsupported or corrupt .npy file: {exc}") from None
    except (OSError, EOFError) as exc:
        raise StackError(f"{path}: corrupt .npy file: {exc}") from None
    except MemoryError:
        raise StackError(f"{path}: corrupt .npy file: its header asks for more memory than this machine has") from None
    except Exception as exc:  # NumPy's header parser lets others through (tokenize.TokenError, SyntaxError)
        raise StackError(f"{path}: corrupt .npy file: {type(exc).__name__}: {exc}") from None
    if not isinstance(data, np.ndarray):
        raise StackError(f"{path}: not a single .npy array")
    meta["format"] = "npy"
    meta["byteorder"] = "big" if data.dtype.byteorder == ">" else "little"
    axes = {0: "", 1: "X", 2: "YX", 3: "ZYX", 4: "ZCYX"}.get(data.ndim, "Q" * (data.ndim - 2) + "YX")
    return data, axes


def _select(path: Path, data: np.ndarray, axes: str, channel: int | None, meta: dict) -> np.ndarray:
    """Pick the channel and reduce to (z, y, x)."""
    if data.ndim < 2:
        raise StackError(f"{path}: array has {data.ndim} dimension(s) {data.shape}; need 2-D or 3-D")
    if data.ndim != len(axes):
        raise StackError(f"{path}: axes {axes!r} do not match the data shape {data.shape}")
    if data.size == 0:
        raise StackError(f"{path}: empty image {data.shape}")
    meta["axes"] = axes
    meta["shape"] = tuple(int(n) for n in data.shape)
    chan_axes = [i for i, a in enumerate(axes) if a in "CS" and data.shape[i] > 1]
    if meta.get("format") == "npy" and data.ndim == 4 and data.shape[1] > 1 and channel is None:
        raise StackError(
            f"{path}: 4-D array {data.shape}; pass channel= to pick one channel of a (z, c, y, x) array"
        )
    if len(chan_axes) > 1:
        raise StackError(f"{path}: has both channel and sample axes ({axes} {data.shape}); cannot pick a channel")
    nchan = data.shape[chan_axes[0]] if chan_axes else 1
    if channel is not None:
        if isinstance(channel, bool) or not isinstance(channel, (int, np.integer)):
            raise StackError(f"{path}: channel must be an integer, got {channel!r}")
        if not 0 <= int(channel) < nchan:
            raise StackError(f"{path}: channel {channel} out of range: the file has {nchan} channel(s)")
    c = 0 if channel is None else int(channel)
    meta["channel"] = c
    meta["channels"] = nchan
    if chan_axes:
        data = np.take(data, c, axis=chan_axes[0])
        axes = axes[: chan_axes[0]] + axes[chan_axes[0] + 1 :]
        meta["notes"].append(f"picked channel {c} of {nchan}" + (" (default)" if channel is None else ""))
    # drop length-1 axes other than y and x
    keep = [i for i, a in enumerate(axes) if a in "YX" or data.shape[i] > 1]
    if len(keep) != data.ndim:
        data = data.reshape([data.shape[i] for i in keep])
        axes = "".join(axes[i] for i in keep)
    if axes[-2:] != "YX" or axes.count("Y") != 1 or axes.count("X") != 1:
        raise StackError(f"{path}: unexpected axes {axes!r} {data.shape}; need (z, y, x) or (y, x)")
    if data.ndim == 2:
        data = data[None]
    elif data.ndim == 3:
        if axes[0] != "Z":
            meta["notes"].append(f"axis {axes[0]!r} ({data.shape[0]} planes) used as depth z")
    else:
        raise StackError(
            f"{path}: {data.ndim}-D after channel selection ({axes} {data.shape}); need 2-D or 3-D"
            + ("; pass channel=" if meta.get("format") == "npy" else "")
        )
    if data.size == 0:
        raise StackError(f"{path}: empty image {data.shape}")
    return data


def _convert_dtype(path: Path, data: np.ndarray, meta: dict) -> np.ndarray:
    """Convert to a supported dtype (native byte order) or raise StackError."""
    dt = data.dtype
    meta["dtype"] = str(dt.newbyteorder("=")) if dt.byteorder not in ("|", "=") else str(dt)
    native = dt.newbyteorder("=")
    if native in SUPPORTED_DTYPES:
        out = data.astype(native, copy=False)
    elif dt.kind == "b":
        out = data.astype(np.uint8)
        meta["notes"].append("bool converted to uint8 (0/1)")
    elif dt.kind == "f" and dt.itemsize in (2, 8):
        if not np.isfinite(data).all():
            raise StackError(f"{path}: float data contain NaN or Inf")
        with np.errstate(over="ignore"):
            out = data.astype(np.float32)
        if not np.isfinite(out).all():
            raise StackError(f"{path}: {dt} values overflow float32")
        meta["notes"].append(f"{native} converted to float32")
    elif dt.kind in "iu":
        lo, hi = int(data.min()), int(data.max())
        if lo < 0 or hi > 65535:
            raise StackError(
                f"{path}: unsupported dtype {native} with values {lo}..{hi} outside 0..65535; "
                "convert to uint8, uint16 or float32 first"
            )
        out = data.astype(np.uint16)
        meta["notes"].append(f"{native} converted losslessly to uint16 (values {lo}..{hi})")
    else:
        raise StackError(f"{path}: unsupported dtype {dt}; need uint8, uint16 or float32")
    if out.dtype.kind == "f" and not np.isfinite(out).all():
        raise StackError(f"{path}: float data contain NaN or Inf")
    return np.ascontiguousarray(out)


def read_stack(
    path: str | os.PathLike,
    *,
    channel: int | None = None,
    spacing: Sequence[float] | None = None,
) -> Stack:
    """Read a confocal slice stack from a TIFF or ``.npy`` file.

    Parameters
    ----------
    path : str or os.PathLike
        A TIFF file (plain, ImageJ hyperstack, OME-TIFF, Zeiss LSM, or an
        :mod:`lscem.recording` file) or a NumPy ``.npy`` file.  The format is
        recognised from the first bytes, not the name.
    channel : int, optional
        Channel to read from a multi-channel file (default 0, recorded in
        ``metadata["notes"]``).  For ``.npy`` files a 4-D array is taken as
        ``(z, c, y, x)`` and needs ``channel``; lower-dimensional arrays have one
        channel.
    spacing : sequence of float, optional
        Voxel spacing ``(z, y, x)`` in micrometres; overrides the file's own.

    Returns
    -------
    Stack
        ``data`` is 3-D ``(z, y, x)`` (a single plane gives ``(1, y, x)``) in
        native byte order, dtype uint8, uint16 or float32.  ``bool`` is
        converted to uint8, float16/float64 to float32, other integer types to
        uint16 when their values fit (each noted in ``metadata["notes"]``).
        Palette-colour images give their raw index values.

    Raises
    ------
    StackError
        Naming the file and the problem: missing or unreadable file, not a
        TIFF or ``.npy`` file, truncated or corrupt content, not 2-D or 3-D
        after channel selection, channel out of range, unsupported dtype
        (complex, structured, integers outside 0..65535, ...), NaN or Inf in
        float data, or an invalid ``spacing``.

    Notes
    -----
    Spacing comes from, in order: the ``spacing`` argument; LSM
    ``VoxelSizeX/Y/Z`` (metres); OME ``PhysicalSizeX/Y/Z`` (with units);
    ImageJ ``spacing`` (z) and X/YResolution in the ImageJ ``unit`` (micron,
    um, µm, nm, mm, ...); a recording's own JSON (:mod:`lscem.recording`); plain TIFF
    resolution in centimetres.  When not all three are known, ``spacing`` is
    None and ``metadata["partial_spacing"]`` holds what is known.
    """
    p, src, spacing, meta, data, axes, found, source = _open(path, spacing)
    data = _select(p, data, axes, channel, meta)
    data = _convert_dtype(p, data, meta)
    final = _resolve_spacing(spacing, found, source, meta)
    return Stack(data=data, spacing=final, source=src, metadata=meta)


# --------------------------------------------------------------------------
# multi-channel reading
# --------------------------------------------------------------------------


@dataclass
class ChannelStack:
    """Several channels of a stack, read together (:func:`read_channels`).

    Attributes
    ----------
    data : numpy.ndarray
        4-D array ``(c, z, y, x)``: ``data[k]`` is channel ``channels[k]`` of the file,
        exactly what ``read_stack(path, channel=channels[k]).data`` gives.  C-contiguous,
        native byte order, one dtype (uint8, uint16 or float32) for all channels.
    channels : tuple of int
        The file's channel indices, in the order of ``data`` (and of their colours).
    spacing : tuple of float or None
        Voxel spacing ``(z, y, x)`` in micrometres, as :attr:`Stack.spacing`.
    source : str
        The path that was read.
    metadata : dict
        As :attr:`Stack.metadata`, with ``channels`` the file's channel count,
        ``channel_axis`` the axis letter it came from (``"C"``, ``"S"`` or None: no
        channel axis), ``picked`` the indices read.
    """

    data: np.ndarray
    channels: tuple[int, ...]
    spacing: tuple[float, float, float] | None
    source: str
    metadata: dict[str, Any] = field(default_factory=dict)

    @property
    def shape(self) -> tuple[int, int, int, int]:
        """Shape ``(c, z, y, x)`` of :attr:`data`."""
        return self.data.shape  # type: ignore[return-value]

    @property
    def n_channels(self) -> int:
        """Channels read (C)."""
        return int(self.data.shape[0])

    def channel(self, k: int) -> Stack:
        """The ``k``-th channel read (``channels[k]`` of the file) as a one-channel
        :class:`Stack` (the data is a view)."""
        return Stack(data=self.data[k], spacing=self.spacing, source=self.source,
                     metadata={**self.metadata, "channel": self.channels[k]})


def read_channels(
    path: str | os.PathLike,
    channels: Sequence[int] | None = None,
    *,
    spacing: Sequence[float] | None = None,
) -> ChannelStack:
    """Read several channels of a stack as one ``(c, z, y, x)`` array.

    Parameters
    ----------
    path : str or os.PathLike
        What :func:`read_stack` reads: TIFF (plain, ImageJ hyperstack, OME-TIFF, Zeiss
        LSM, an :mod:`lscem.recording` recording) or ``.npy``.  The channel axis is the
        file's own (tifffile's series axes: ``C``, or ``S`` for samples such as RGB);
        a 4-D ``.npy`` array is ``(z, c, y, x)`` -- the convention :func:`read_stack`
        uses for ``channel=``, and ImageJ's hyperstack order -- and a 3-D one has a
        single channel.
    channels : sequence of int, optional
        Channel indices, 1 to :data:`lscem.channels.MAX_CHANNELS`, each once, in the
        order wanted.  Default: every channel of the file (at most 4).
    spacing : sequence of float, optional
        Voxel spacing ``(z, y, x)`` in micrometres; overrides the file's own.

    Returns
    -------
    ChannelStack
        ``data[k]`` equals ``read_stack(path, channel=channels[k]).data``.

    Raises
    ------
    StackError
        Naming the file and the problem: every error of :func:`read_stack`; more than
        4 channels asked for (or, with ``channels`` omitted, in the file), a repeated,
        negative or non-integer index, an index out of range, several channels asked
        of a file that has no channel axis, a file with both a channel and a sample
        axis.
    """
    from .channels import MAX_CHANNELS, ChannelError, check_channels

    src = str(path)
    picked = None
    if channels is not None:
        try:
            picked = check_channels(channels, source=src)
        except ChannelError as exc:
            raise StackError(str(exc)) from None
    p, src, spacing, meta, data, axes, found, source = _open(path, spacing)
    if data.ndim < 2:
        raise StackError(f"{p}: array has {data.ndim} dimension(s) {data.shape}; need 2-D or 3-D")
    if data.ndim != len(axes):
        raise StackError(f"{p}: axes {axes!r} do not match the data shape {data.shape}")
    chan_axes = [i for i, a in enumerate(axes) if a in "CS" and data.shape[i] > 1]
    if len(chan_axes) > 1:
        raise StackError(f"{p}: has both channel and sample axes ({axes} {data.shape}); cannot "
                         "pick channels")
    nchan = int(data.shape[chan_axes[0]]) if chan_axes else 1
    if picked is None:
        if nchan > MAX_CHANNELS:
            raise StackError(f"{p}: has {nchan} channels (axis {axes[chan_axes[0]]!r} of "
                             f"{axes} {data.shape}); at most {MAX_CHANNELS} are rendered "
                             f"together: pick them (--channels 0,1,...)")
        picked = tuple(range(nchan))
    elif len(picked) > 1 and nchan == 1:
        raise StackError(f"{p}: has no channel axis (axes {axes!r}, shape {data.shape}): it holds "
                         f"one channel, and {len(picked)} channels "
                         f"({','.join(map(str, picked))}) were asked for")
    try:
        check_channels(picked, nchan, source=str(p))
    except ChannelError as exc:
        raise StackError(str(exc)) from None
    planes = []
    for c in picked:
        m = {"notes": [], "format": meta.get("format")}
        planes.append(_select(p, data, axes, c, m))
        for k, v in m.items():
            if k != "notes":
                meta[k] = v
    meta["channel"] = picked[0]
    meta["channels"] = nchan
    meta["channel_axis"] = axes[chan_axes[0]] if chan_axes else None
    meta["picked"] = list(picked)
    if chan_axes:
        meta["notes"].append(f"read channel(s) {','.join(map(str, picked))} of {nchan}")
    out = _convert_dtype(p, np.stack(planes), meta)
    final = _resolve_spacing(spacing, found, source, meta)
    return ChannelStack(data=out, channels=tuple(picked), spacing=final, source=src, metadata=meta)


def _open(path, spacing):
    """Check the arguments, sniff and read a file: everything before channel selection."""
    p = Path(path)
    src = str(path)
    if spacing is not None:
        try:
            spacing = check_spacing(spacing)
        except ValueError as exc:
            raise StackError(f"{src}: invalid spacing argument: {exc}") from None
    if not p.exists():
        raise StackError(f"{src}: no such file")
    if p.is_dir():
        raise StackError(f"{src}: is a directory, not a stack file")
    meta: dict[str, Any] = {"notes": []}
    try:
        kind = _sniff(p)
    except OSError as exc:
        raise StackError(f"{src}: cannot read: {exc}") from None
    if kind == "npy":
        data, axes = _read_npy(p, meta)
        found, source = (None, None, None), None
    else:
        data, axes, found, source = _read_tiff(p, meta)
    return p, src, spacing, meta, data, axes, found, source


def _resolve_spacing(spacing, found, source, meta):
    """The final spacing (argument, else the file's when complete and valid); records
    ``spacing_source`` and ``partial_spacing`` in ``meta``."""
    partial = tuple(float(v) if v is not None else None for v in found)
    if spacing is not None:
        final = spacing
        meta["spacing_source"] = "argument"
    elif all(v is not None for v in partial):
        try:
            final = check_spacing(partial)  # type: ignore[arg-type]
            meta["spacing_source"] = source
        except ValueError:
            final = None
            meta["spacing_source"] = None
            meta["notes"].append(f"invalid spacing {partial} in file ignored")
    else:
        final = None
        meta["spacing_source"] = None
    meta["partial_spacing"] = partial
    return final


# --------------------------------------------------------------------------
# writing
# --------------------------------------------------------------------------


def _to_uint8(x: np.ndarray) -> np.ndarray:
    x = np.nan_to_num(x, nan=0.0, posinf=1.0, neginf=0.0)
    return np.rint(np.clip(x, 0.0, 1.0) * 255.0).astype(np.uint8)


def write_png(
    path: str | os.PathLike,
    image: np.ndarray,
    *,
    window: tuple[float, float] | None = None,
) -> Path:
    """Write a rendered image as an 8-bit PNG.

    Parameters
    ----------
    path : str or os.PathLike
        Output file; missing parent directories are created.
    image : numpy.ndarray
        Either a 2-D grey image (any real dtype, typically float32), or an
        ``(H, W, 4)`` premultiplied RGBA image in 0..1, or an ``(H, W, 3)``
        RGB image in 0..1.
    window : tuple of float, optional
        Grey images only: ``(lo, hi)`` mapped to 0..255 (clipped outside).
        Default: ``lo = 0`` and ``hi`` the 99.9th percentile of the finite
        values (falling back to their maximum, then to ``lo + 1``, so that
        ``hi > lo``).  Non-finite values become black.

    Returns
    -------
    pathlib.Path
        The path written.

    Raises
    ------
    ValueError
        If the image shape is not supported or ``window`` is invalid.

    Notes
    -----
    RGBA is composited over black: with premultiplied colour that is just
    the colour channels; the PNG is RGB without alpha.
    """
    import skimage.io

    img = np.asarray(image)
    if img.dtype.kind not in "biuf":
        raise ValueError(f"image dtype {img.dtype} is not real-valued")
    if img.ndim == 2:
        g = img.astype(np.float64)
        if window is None:
            finite = g[np.isfinite(g)]
            lo = 0.0
            hi = float(np.percentile(finite, 99.9)) if finite.size else 1.0
            if not hi > lo:
                hi = float(finite.max()) if finite.size else 1.0
            if not hi > lo:
                hi = lo + 1.0
        else:
            try:
                lo, hi = (float(w) for w in window)
            except (TypeError, ValueError):
                raise ValueError(f"window must be (lo, hi), got {window!r}") from None
            if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo):
                raise ValueError(f"window must be finite with hi > lo, got {window!r}")
        out = _to_uint8((g - lo) / (hi - lo))
    elif img.ndim == 3 and img.shape[2] in (3, 4):
        if window is not None:
            raise ValueError("window applies to grey images only")
        out = _to_uint8(img[..., :3].astype(np.float64))  # premultiplied over black
    else:
        raise ValueError(f"image must be (H, W) grey or (H, W, 4) RGBA, got shape {img.shape}")
    if out.shape[0] < 1 or out.shape[1] < 1:
        raise ValueError(f"image is empty: {img.shape}")
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    skimage.io.imsave(p, out, check_contrast=False)
    return p
