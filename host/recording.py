"""Crash-safe recording of an acquisition, one slice at a time, to a TIFF file.

A :class:`Recording` appends every slice as its own page of a classic
(32-bit) little-endian TIFF that ImageJ/Fiji opens as a z-stack with its voxel
size, and that plain ``tifffile.imread`` returns as the ``(z, y, x)`` stack.
After each :meth:`Recording.append` returns, the file on disk holds every slice
appended so far, has been flushed and ``fsync``-ed, and its ImageJ slice count
equals its pages.  :func:`read_recording` reads it back with every slice's
depth and timestamp, and recovers files damaged otherwise (truncated by a copy).

Layout (``RECORDING_FORMAT`` 2)
-------------------------------
::

    0     header: "II", 42, offset of page 0's IFD (0 until a slice is complete)
    8     page 0's ImageDescription, reserved DESCRIPTION_SIZE bytes, NUL-padded:
          "ImageJ=1.11a\\nunit=micron\\nspacing=<z um>\\nloop=false\\nslices=<N>\\n"
    264   the recording's JSON (page 0's private tag RECORDING_TAG):
          {"lscem_recording": 2, "lscem_version", "spacing", "dtype", "slice_yx", "metadata"}
          then XResolution, YResolution (pixels per um; ResolutionUnit NONE, ImageJ's unit)
    ...   per slice k: IFD k, the slice's JSON (private tag SLICE_TAG,
          {"index", "depth_um", "timestamp"}, padded to SLICE_INFO_SIZE bytes), the pixels

Every page has the same shape, type and resolution tags; page 0 alone carries
the ImageDescription and the recording's JSON.  The description is ImageJ's own
form, so ImageJ takes the voxel size and the slice count from it; it has no
``images=`` line on purpose: ImageJ reads ``images=N`` as "N images stored
back to back after page 0's pixels, ignore the other pages", which an
append-only file whose pages each sit before their own pixels is not -- without
it ImageJ reads the IFD chain page by page, as for any multi-page TIFF.  The
metadata lives in private tags (65300, 65301: ASCII JSON), which ImageJ ignores
and tifffile neither takes for its own "shaped" JSON (that is looked for in
ImageDescription only) nor for ImageJ metadata.  Each IFD sits right before its
pixels and right after the previous page's pixels, which also keeps tifffile
from taking the pages for one contiguous block.

Crash safety
------------
Each :meth:`Recording.append` of slice k commits in ``fsync``-ed steps, each
either a write where no reader looks, or an in-place write of at most 12 bytes
into a structure that is valid before and after it:

1. the new page (IFD, JSON, pixels) is appended past the end of the file --
   nothing points at it yet, so a crash leaves ignorable trailing bytes (for
   slice 0, the reserved description gets its count ``slices=1`` in the same
   step: nothing points at it either);
2. (slice 2 on) the count in page 0's description is set to ``slices=1``:
   ImageJ's way of saying "a single plane", which tifffile takes as "count the
   pages" (and ImageJ too: it counts pages and applies ``slices=`` only when it
   matches them);
3. the 4-byte link to the new page is written in place (the header's
   first-IFD offset for slice 0, else the previous IFD's next-IFD offset): the
   page now belongs to the file;
4. (slice 1 on) the count ``slices=k+1`` is written in place -- a fixed-width
   field at the end of the description, so nothing else ever moves.

A process killed at any moment therefore leaves a valid TIFF holding every
completed slice, perhaps one more: once step 3 is done the slice is recorded,
even if ``append`` did not return.  Killed between steps 2 and 4, the file says
``slices=1`` whatever its pages: tifffile still reads every page as the
``(z, y, x)`` stack (its ``imagej_metadata`` says ``slices=1``), and ImageJ
opens every page as a z-stack with its voxel size.  Setting the count to 1
first is what makes that window harmless: a count that disagreed with the
pages by another amount would make tifffile log "failed to reshape" (and
ImageJ ignore the count).  :func:`read_recording` counts the pages, never the
description.

Size limit
----------
Classic TIFF addresses its content with 32-bit offsets, so a recording is
never longer than :data:`MAX_FILE_SIZE` (4 GiB - 1).  :attr:`Recording.max_slices`
is computed when it is opened (every page after the first has the same size),
and the slice that would not fit is refused with a :class:`RecordingError`
before anything is written: e.g. 2047 slices of 1024 x 1024 uint16 (2 MiB
each), 8187 of 512 x 512 uint16.
"""

from __future__ import annotations

import datetime as _dt
import json
import logging
import math
import os
import struct
from collections.abc import Mapping
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from ._version import __version__
from .stackbase import SUPPORTED_DTYPES, StackError, _catch_tifffile_log, check_spacing

__all__ = ["Recording", "RecordingError", "read_recording", "is_recording", "RECORDING_FORMAT",
           "RECORDING_FORMAT_CHANNELS", "RECORDING_TAG", "SLICE_TAG", "read_slice_info",
           "recording_channels", "MAX_FILE_SIZE", "MAX_CHANNELS"]

#: Value of the ``lscem_recording`` key in the recording's JSON (format 1: BigTIFF
#: with a JSON ImageDescription on every page, still read by :func:`read_recording`).
RECORDING_FORMAT = 2
#: Value of ``lscem_recording`` in a recording of C > 1 channels (format 2 plus the
#: ``channels`` key and C pages per slice): readers of format 2 alone refuse it rather
#: than take its pages for slices.
RECORDING_FORMAT_CHANNELS = 3
#: Most channels per slice.
MAX_CHANNELS = 4

#: Private TIFF tag of page 0: the recording's JSON (ASCII).
RECORDING_TAG = 65300
#: Private TIFF tag of every page: that slice's JSON (ASCII).
SLICE_TAG = 65301

#: Bytes reserved for page 0's ImageDescription, so that its count can grow in place.
DESCRIPTION_SIZE = 256
#: Bytes of every slice's JSON (padded with spaces), so that every page has one size.
SLICE_INFO_SIZE = 128
#: The same for a recording of several channels (its JSON has ``"channel"`` too).
SLICE_INFO_SIZE_CHANNELS = 160
#: Largest recording: classic TIFF addresses its content with 32-bit offsets.
MAX_FILE_SIZE = 2**32 - 1

_IMAGEJ_VERSION = "1.11a"  # what tifffile writes: ImageJ reads the description of any version
_DESCRIPTION_OFFSET = 8
_RECORDING_OFFSET = _DESCRIPTION_OFFSET + DESCRIPTION_SIZE
_MAGIC = b'{"lscem_recording": '
_COUNT_KEY = "slices="
_COUNT_WIDTH = 12  # bytes of the count's field: up to 10 digits, a newline, NULs
_TAIL_KEY = "channels="
_TAIL_WIDTH = 32  # channels=C\nslices=N\n (a multi-channel recording's last lines), NULs

# TIFF field types
_SHORT, _LONG, _RATIONAL, _ASCII = 3, 4, 5, 2

_log = logging.getLogger(__name__)


class RecordingError(StackError):
    """A recording cannot be written or read; the message names the file."""


def _timestamp(value: Any) -> float:
    if isinstance(value, _dt.datetime):
        if value.tzinfo is None:
            raise ValueError("timestamp datetime must be timezone-aware")
        return value.timestamp()
    if isinstance(value, bool):
        raise ValueError(f"timestamp must be a number of seconds or a datetime, got {value!r}")
    t = float(value)
    if not math.isfinite(t):
        raise ValueError(f"timestamp must be finite, got {value!r}")
    return t


def _rational(value: float) -> tuple[int, int]:
    """``value`` as a TIFF RATIONAL (two uint32), as close as they allow."""
    for bound in (2**32 - 1, 2**24, 2**16, 2**8, 1):
        f = Fraction(value).limit_denominator(bound)
        if 0 < f.numerator <= 2**32 - 1:
            return f.numerator, f.denominator
    raise ValueError(f"{value!r} cannot be stored as a TIFF rational")


def _entry(tag: int, typ: int, count: int, value: int | bytes) -> bytes:
    """One 12-byte IFD entry: an inline value (bytes, or a LONG) or an offset (int)."""
    if isinstance(value, bytes):
        return struct.pack("<HHI", tag, typ, count) + value.ljust(4, b"\0")
    return struct.pack("<HHII", tag, typ, count, value)


def _short(v: int) -> bytes:
    return struct.pack("<H", v)


def _ifd_size(ntags: int) -> int:
    return 2 + 12 * ntags + 4


class Recording:
    """Append acquired slices to a TIFF file, crash-safely.

    Parameters
    ----------
    path : str or os.PathLike
        Output TIFF file.  Parent directories are created.
    shape_yx : tuple of int
        Shape ``(y, x)`` of every slice.
    dtype : data-type
        Pixel type of every slice: uint8, uint16 or float32.
    spacing : sequence of float
        Voxel spacing ``(z, y, x)`` in micrometres (z is the nominal slice
        step -- ImageJ's voxel depth; each slice's actual depth is recorded
        separately).
    metadata : mapping, optional
        JSON-serialisable information about the acquisition (device,
        settings, ...), stored once, in page 0's private tag.
    overwrite : bool, optional
        Replace an existing file.  Default False: refuse, so that a finished
        or crashed recording is never truncated by accident.

    Attributes
    ----------
    count : int
        Slices recorded so far.
    max_slices : int
        Slices that fit into the 4 GiB of a classic TIFF (e.g. 2047 of
        1024 x 1024 uint16); :meth:`append` refuses the next one.

    Raises
    ------
    RecordingError
        If an argument is invalid, a single slice does not fit into 4 GiB, or
        the file exists (without ``overwrite``) or cannot be created.

    Examples
    --------
    >>> with Recording("run.tif", shape_yx=(512, 512), dtype="uint16",
    ...                spacing=(3.0, 0.5, 0.5)) as rec:          # doctest: +SKIP
    ...     for k, img in enumerate(frames):
    ...         rec.append(img, depth_um=3.0 * k, timestamp=time.time())
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        shape_yx: tuple[int, int],
        dtype,
        spacing,
        metadata: Mapping[str, Any] | None = None,
        overwrite: bool = False,
        channels: int = 1,
    ) -> None:
        self.path = Path(path)
        src = str(path)
        try:
            shape = tuple(int(n) for n in shape_yx)
        except (TypeError, ValueError):
            raise RecordingError(f"{src}: shape_yx must be two positive integers, got {shape_yx!r}") from None
        if len(shape) != 2 or min(shape) < 1:
            raise RecordingError(f"{src}: shape_yx must be two positive integers, got {shape_yx!r}")
        try:
            dt = np.dtype(dtype)
        except TypeError:
            raise RecordingError(f"{src}: invalid dtype {dtype!r}") from None
        if dt.newbyteorder("=") not in SUPPORTED_DTYPES:
            raise RecordingError(f"{src}: dtype must be uint8, uint16 or float32, got {dt}")
        try:
            self.spacing = check_spacing(spacing)
        except ValueError as exc:
            raise RecordingError(f"{src}: {exc}") from None
        if isinstance(channels, bool) or not isinstance(channels, (int, np.integer)) \
                or not 1 <= int(channels) <= MAX_CHANNELS:
            raise RecordingError(f"{src}: channels must be an integer 1..{MAX_CHANNELS}, "
                                 f"got {channels!r}")
        #: Channels per slice (C); 1 writes exactly the single-channel format.
        self.channels = int(channels)
        self._info_size = SLICE_INFO_SIZE if self.channels == 1 else SLICE_INFO_SIZE_CHANNELS
        meta = dict(metadata or {})
        head: dict[str, Any] = {"lscem_recording": RECORDING_FORMAT}
        if self.channels > 1:
            head = {"lscem_recording": RECORDING_FORMAT_CHANNELS, "channels": self.channels}
        try:
            info = json.dumps(
                {**head, "lscem_version": __version__,
                 "spacing": list(self.spacing), "dtype": str(dt.newbyteorder("=")),
                 "slice_yx": list(shape), "metadata": meta},
                allow_nan=False,  # ensure_ascii (the default): a TIFF ASCII value
            )
        except (TypeError, ValueError) as exc:
            raise RecordingError(f"{src}: metadata must be JSON-serialisable: {exc}") from None
        try:
            xres, yres = _rational(1.0 / self.spacing[2]), _rational(1.0 / self.spacing[1])
        except (ValueError, ZeroDivisionError, OverflowError) as exc:
            raise RecordingError(f"{src}: pixel size cannot be written: {exc}") from None
        self.shape_yx: tuple[int, int] = shape  # type: ignore[assignment]
        self.dtype = dt.newbyteorder("=")
        self.metadata = meta

        # -- the layout (fixed once and for all: every page has the same size)
        h, w = shape
        self._slice_bytes = h * w * self.dtype.itemsize
        preamble = bytearray(struct.pack("<2sHI", b"II", 42, 0))
        desc = self._description_text(0).encode("ascii")
        preamble += desc.ljust(DESCRIPTION_SIZE, b"\0")
        self._count_offset = _DESCRIPTION_OFFSET + desc.index(b"\n" + _COUNT_KEY.encode()) + 1 + len(_COUNT_KEY)
        assert self._count_offset + _COUNT_WIDTH <= _DESCRIPTION_OFFSET + DESCRIPTION_SIZE
        if self.channels > 1:
            self._tail_offset = _DESCRIPTION_OFFSET + desc.index(b"\n" + _TAIL_KEY.encode()) + 1
            assert self._tail_offset + _TAIL_WIDTH <= _DESCRIPTION_OFFSET + DESCRIPTION_SIZE
        rec = info.encode("ascii") + b"\0"
        self._recording_value = (_RECORDING_OFFSET, len(rec))
        preamble += rec
        preamble += b"\0" * (-len(preamble) % 4)
        self._resolution_offset = len(preamble)
        preamble += struct.pack("<4I", *xres, *yres)
        self._preamble = bytes(preamble)
        # where a page's pixels start relative to its IFD: aligned to the sample size (so
        # that readers may memory-map them) and ending on an even offset (where the next
        # IFD starts, right after them)
        self._align = max(2, self.dtype.itemsize)
        self._ntags0, self._ntags = 17, 15
        first = len(self._preamble)
        self._page0_bytes = self._page_size(first, first=True)
        later = first + self._page0_bytes
        self._page_bytes = self._page_size(later, first=False)
        assert self._page_size(later + self._page_bytes, first=False) == self._page_bytes
        # slice 0: page 0 and C - 1 pages; every later slice C pages of one size
        nc = self.channels
        block0 = self._page0_bytes + (nc - 1) * self._page_bytes
        if first + block0 > MAX_FILE_SIZE:
            what = f"{nc}-channel " if nc > 1 else ""
            raise RecordingError(
                f"{src}: a single {h}x{w} {self.dtype} {what}slice ({self._slice_bytes * nc} bytes) "
                f"does not fit into a TIFF recording (at most {MAX_FILE_SIZE} bytes: classic TIFF, "
                "as ImageJ needs)")
        self.max_slices = 1 + (MAX_FILE_SIZE - first - block0) // (nc * self._page_bytes)

        self.count = 0
        self._end = first  # committed size of the file
        self._link_offset = 4  # where the next page's offset goes: the header, then the last IFD
        self._broken: str | None = None
        self._closed = False
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._file = open(self.path, "w+b" if overwrite else "x+b")  # noqa: SIM115
        except FileExistsError:
            raise RecordingError(f"{src}: file exists; pass overwrite=True to replace it") from None
        except OSError as exc:
            raise RecordingError(f"{src}: cannot create: {exc}") from None
        try:
            # the header (no page yet), the reserved description, the recording's JSON
            self._write_at(0, self._preamble)
            self._sync()
            _sync_dir(self.path.parent)
        except OSError as exc:
            self._file.close()
            raise RecordingError(f"{src}: cannot write: {exc}") from None
        except BaseException:
            self._file.close()
            raise

    # -- context manager ---------------------------------------------------
    def __enter__(self) -> Recording:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._closed else "open"
        return f"Recording({str(self.path)!r}, {self.count} slices, {self.shape_yx}, {self.dtype}, {state})"

    # -- layout ------------------------------------------------------------
    def _description_text(self, count: int) -> str:
        # the count last: patching it rewrites nothing else
        if self.channels > 1:
            # an ImageJ hyperstack (channels=C, slices=N, pages in czt order); the last
            # lines, channels= and slices=, are one fixed-width field (_write_tail)
            return (f"ImageJ={_IMAGEJ_VERSION}\nhyperstack=true\nmode=composite\nunit=micron\n"
                    f"spacing={self.spacing[0]!r}\nloop=false\n"
                    f"{_TAIL_KEY}{self.channels}\n{_COUNT_KEY}{count}\n")
        return (f"ImageJ={_IMAGEJ_VERSION}\nunit=micron\nspacing={self.spacing[0]!r}\nloop=false\n"
                f"{_COUNT_KEY}{count}\n")

    def _data_offset(self, ifd_at: int, first: bool) -> int:
        pos = ifd_at + _ifd_size(self._ntags0 if first else self._ntags) + self._info_size
        if self._slice_bytes % 2:  # (uint8 only) start odd so that the next IFD starts even
            return pos + (1 - pos % 2)
        return pos + (-pos % self._align)

    def _page_size(self, ifd_at: int, first: bool) -> int:
        return self._data_offset(ifd_at, first) + self._slice_bytes - ifd_at

    def _page(self, k: int, ifd_at: int, info: bytes, pixels: bytes, *, first: bool | None = None,
              next_ifd: int = 0) -> bytes:
        """Page k at file offset ``ifd_at``: IFD (next-IFD offset ``next_ifd``, 0: none yet),
        slice JSON, pixels.  ``first``: page 0 of the file (default: ``k == 0``)."""
        first = k == 0 if first is None else first
        h, w = self.shape_yx
        ntags = self._ntags0 if first else self._ntags
        info_at = ifd_at + _ifd_size(ntags)
        data_at = self._data_offset(ifd_at, first)
        res = self._resolution_offset
        entries = [
            _entry(254, _LONG, 1, 0),                                  # NewSubfileType
            _entry(256, _LONG, 1, w),                                  # ImageWidth
            _entry(257, _LONG, 1, h),                                  # ImageLength
            _entry(258, _SHORT, 1, _short(8 * self.dtype.itemsize)),   # BitsPerSample
            _entry(259, _SHORT, 1, _short(1)),                         # Compression: none
            _entry(262, _SHORT, 1, _short(1)),                         # Photometric: BlackIsZero
        ]
        if first:
            entries.append(_entry(270, _ASCII, DESCRIPTION_SIZE, _DESCRIPTION_OFFSET))  # ImageDescription
        entries += [
            _entry(273, _LONG, 1, data_at),                            # StripOffsets
            _entry(277, _SHORT, 1, _short(1)),                         # SamplesPerPixel
            _entry(278, _LONG, 1, h),                                  # RowsPerStrip
            _entry(279, _LONG, 1, self._slice_bytes),                  # StripByteCounts
            _entry(282, _RATIONAL, 1, res),                            # XResolution (px/um)
            _entry(283, _RATIONAL, 1, res + 8),                        # YResolution (px/um)
            _entry(296, _SHORT, 1, _short(1)),                         # ResolutionUnit: none (ImageJ's unit)
            _entry(339, _SHORT, 1, _short(3 if self.dtype.kind == "f" else 1)),  # SampleFormat
        ]
        if first:
            entries.append(_entry(RECORDING_TAG, _ASCII, self._recording_value[1], self._recording_value[0]))
        entries.append(_entry(SLICE_TAG, _ASCII, self._info_size, info_at))
        assert len(entries) == ntags
        ifd = struct.pack("<H", ntags) + b"".join(entries) + struct.pack("<I", next_ifd)
        block = bytearray(ifd + info)
        block += b"\0" * (data_at - ifd_at - len(block))
        block += pixels
        return bytes(block)

    # -- disk --------------------------------------------------------------
    def _write_count(self, n: int) -> None:
        # a fixed-width field at the end of the description: digits, newline, NULs
        self._write_at(self._count_offset, f"{n}\n".encode("ascii").ljust(_COUNT_WIDTH, b"\0"))

    def _write_tail(self, channels: int, n: int) -> None:
        # a multi-channel recording's last two lines, one fixed-width field in place
        text = f"{_TAIL_KEY}{channels}\n{_COUNT_KEY}{n}\n".encode("ascii")
        self._write_at(self._tail_offset, text.ljust(_TAIL_WIDTH, b"\0"))

    def _write_at(self, offset: int, data: bytes) -> None:
        f = self._file
        f.seek(offset)
        f.write(data)

    def _sync(self) -> None:
        self._file.flush()
        os.fsync(self._file.fileno())

    # -- appending -----------------------------------------------------------
    def append(self, slice2d: np.ndarray, *, depth_um: float, timestamp,
               extra: dict | None = None) -> int:
        """Append one slice and make it durable on disk.

        Parameters
        ----------
        slice2d : numpy.ndarray
            Array of shape ``shape_yx`` and the recording's dtype (byte order
            may differ); for a recording of C > 1 channels, ``(C, y, x)``: every
            channel of the slice, written as C pages that become part of the file
            together.
        depth_um : float
            Depth of the slice below the tissue surface, in micrometres.
        timestamp : float or datetime.datetime
            Acquisition time: seconds (e.g. :func:`time.time`) or a
            timezone-aware datetime (stored as POSIX seconds).
        extra : dict, optional
            More fields of the slice's JSON (e.g. ``{"shift_px": [dy, dx]}``, the
            motion correction applied to it; :func:`read_slice_info` returns them).
            Its JSON must fit the slice's fixed-size description with the standard
            fields (about 40 characters are left).

        Returns
        -------
        int
            Number of slices recorded so far.

        Raises
        ------
        RecordingError
            If the slice's shape or dtype is wrong, depth or timestamp is not
            finite, the recording is closed, or the slice would take the file
            past 4 GiB (:attr:`max_slices`); nothing is written then.  If
            writing itself fails, the file keeps the earlier slices (and
            perhaps this one) and the recording refuses further appends.
        """
        src = str(self.path)
        if self._closed:
            raise RecordingError(f"{src}: recording is closed")
        if self._broken:
            raise RecordingError(f"{src}: recording stopped after an earlier write error: {self._broken}")
        arr = np.asarray(slice2d)
        need = self.shape_yx if self.channels == 1 else (self.channels, *self.shape_yx)
        if arr.shape != need:
            what = f" ({self.channels} channels)" if self.channels > 1 else ""
            raise RecordingError(f"{src}: slice has shape {arr.shape}, the recording needs {need}{what}")
        if arr.dtype.newbyteorder("=") != self.dtype:
            raise RecordingError(f"{src}: slice has dtype {arr.dtype}, the recording needs {self.dtype}")
        try:
            depth = float(depth_um)
            if not math.isfinite(depth):
                raise ValueError
        except (TypeError, ValueError):
            raise RecordingError(f"{src}: depth_um must be a finite number, got {depth_um!r}") from None
        try:
            ts = _timestamp(timestamp)
        except (TypeError, ValueError) as exc:
            raise RecordingError(f"{src}: invalid timestamp: {exc}") from None
        k = self.count
        if k >= self.max_slices:
            h, w = self.shape_yx
            raise RecordingError(
                f"{src}: slice {k} would take the recording past 4 GiB, the most a classic TIFF "
                f"(ImageJ's format) holds: {self.max_slices} slices of {h}x{w} {self.dtype} fit; "
                "record the rest into a new file")
        fields = {"index": k, "depth_um": depth, "timestamp": ts}
        if self.channels > 1:
            fields = {"index": k, "channel": 0, "depth_um": depth, "timestamp": ts}
        clash = set(extra or {}) & set(fields)
        if clash:
            raise RecordingError(f"{src}: extra slice fields {sorted(clash)} would replace the standard ones")
        try:
            info = json.dumps({**fields, **(extra or {})}, allow_nan=False).encode("ascii")
        except (TypeError, ValueError) as exc:
            raise RecordingError(f"{src}: extra slice fields are not finite JSON: {exc}") from None
        # floats and an index this size never need more (a float's repr is at most 24
        # characters); extra fields must fit what is left
        size = self._info_size
        if len(info) >= size:
            raise RecordingError(f"{src}: the slice's JSON ({len(info)} bytes) does not fit its "
                                 f"{size - 1}-byte description: {info[:60]!r}...")
        if self.channels > 1:
            return self._append_channels(k, arr, {**fields, **(extra or {})})
        info = info.ljust(SLICE_INFO_SIZE - 1, b" ") + b"\0"
        pixels = np.ascontiguousarray(arr, dtype=self.dtype.newbyteorder("<")).tobytes()
        at = self._end
        block = self._page(k, at, info, pixels)
        try:
            # 1. the page past the end of the file, unreferenced (slice 0: the count too)
            self._write_at(at, block)
            if k == 0:
                self._write_count(1)
            self._sync()
            # 2. (slice 2 on) the count to 1, which tifffile reads as "count the pages"
            if k >= 2:
                self._write_count(1)
                self._sync()
            # 3. the link: the page now belongs to the file
            self._write_at(self._link_offset, struct.pack("<I", at))
            self._sync()
            # 4. ImageJ's count, in place
            if k >= 1:
                self._write_count(k + 1)
                self._sync()
        except BaseException as exc:
            # the file is valid whichever step was cut short, but this object no longer knows
            # which: a further page written here could overwrite a linked one
            self._broken = f"{type(exc).__name__}: {exc}"
            if isinstance(exc, (OSError, ValueError)):
                raise RecordingError(f"{src}: writing slice {k} failed: {exc}") from exc
            raise
        self._link_offset = at + _ifd_size(self._ntags0 if k == 0 else self._ntags) - 4
        self._end = at + len(block)
        self.count = k + 1
        return self.count

    def _append_channels(self, k: int, arr: np.ndarray, fields: dict) -> int:
        """Slice k of a C-channel recording: C pages (channel 0 first) chained to each other
        in one block, linked to the file by one 4-byte write (the steps of the module
        docstring, with the tail ``channels=C, slices=N`` in place of the count)."""
        src = str(self.path)
        nc = self.channels
        le = self.dtype.newbyteorder("<")
        at = self._end
        pos = at
        block = bytearray()
        last_ifd = at
        for c in range(nc):
            first = k == 0 and c == 0
            size = self._page_size(pos, first)
            info = json.dumps({**fields, "channel": c}, allow_nan=False).encode("ascii")
            info = info.ljust(self._info_size - 1, b" ") + b"\0"
            pixels = np.ascontiguousarray(arr[c], dtype=le).tobytes()
            nxt = pos + size if c < nc - 1 else 0
            page = self._page(k, pos, info, pixels, first=first, next_ifd=nxt)
            assert len(page) == size
            block += page
            last_ifd = pos
            pos += size
        try:
            # 1. the C pages past the end of the file, unreferenced (slice 0: the tail too)
            self._write_at(at, bytes(block))
            if k == 0:
                self._write_tail(nc, 1)
            self._sync()
            # 2. (slice 1 on) channels=1, slices=1: "count the pages" (a plain stack) for
            #    tifffile and ImageJ, true before the link and after it
            if k >= 1:
                self._write_tail(1, 1)
                self._sync()
            # 3. the link: the slice's pages now belong to the file
            self._write_at(self._link_offset, struct.pack("<I", at))
            self._sync()
            # 4. the hyperstack's dimensions, in place
            if k >= 1:
                self._write_tail(nc, k + 1)
                self._sync()
        except BaseException as exc:
            self._broken = f"{type(exc).__name__}: {exc}"
            if isinstance(exc, (OSError, ValueError)):
                raise RecordingError(f"{src}: writing slice {k} failed: {exc}") from exc
            raise
        self._link_offset = last_ifd + _ifd_size(self._ntags) - 4  # (never page 0: C > 1)
        self._end = at + len(block)
        self.count = k + 1
        return self.count

    def close(self) -> None:
        """Close the file (idempotent).  Every appended slice is already on disk."""
        if self._closed:
            return
        self._closed = True
        self._file.close()


def _sync_dir(folder: Path) -> None:
    """fsync a folder, so that a new file's name survives a power loss too."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return  # not possible everywhere (e.g. Windows); the file's content is synced anyway
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


# --------------------------------------------------------------------------
# reading
# --------------------------------------------------------------------------


def _head(path: Path) -> bytes:
    with open(path, "rb") as f:
        return f.read(_RECORDING_OFFSET + len(_MAGIC))


def is_recording(path: str | os.PathLike) -> bool:
    """True if ``path`` starts like a recording of the current format (even one with no slice).

    Looks at the first bytes only: the header, page 0's reserved ImageJ
    description and the start of the recording's JSON, all written when the
    recording is created.
    """
    try:
        head = _head(Path(path))
    except OSError:
        return False
    return (head[:4] == b"II*\0" and head[_DESCRIPTION_OFFSET:_DESCRIPTION_OFFSET + 7] == b"ImageJ="
            and head[_RECORDING_OFFSET:] == _MAGIC)


def _preamble_info(path: Path, src: str) -> tuple[dict[str, Any], int]:
    """The recording's JSON and the offset of page 0 (0: no slice yet) of a format-2 file."""
    with open(path, "rb") as f:
        head = f.read(8)
        f.seek(_RECORDING_OFFSET)
        raw = b""
        while b"\0" not in raw:
            chunk = f.read(65536)
            if not chunk:
                raise RecordingError(f"{src}: damaged recording: the recording's description is cut short")
            raw += chunk
    first = struct.unpack("<I", head[4:8])[0]
    try:
        info = json.loads(raw[: raw.index(b"\0")].decode("ascii"))
    except (ValueError, UnicodeDecodeError) as exc:
        raise RecordingError(f"{src}: damaged recording: unreadable recording description: {exc}") from None
    if not isinstance(info, dict) or info.get("lscem_recording") not in (RECORDING_FORMAT,
                                                                         RECORDING_FORMAT_CHANNELS):
        raise RecordingError(f"{src}: not an lscem recording of format {RECORDING_FORMAT} or "
                             f"{RECORDING_FORMAT_CHANNELS}")
    if info["lscem_recording"] == RECORDING_FORMAT_CHANNELS:
        nc = info.get("channels")
        if isinstance(nc, bool) or not isinstance(nc, int) or not 2 <= nc <= MAX_CHANNELS:
            raise RecordingError(f"{src}: damaged recording: channel count {nc!r} (a recording of "
                                 f"format {RECORDING_FORMAT_CHANNELS} has 2..{MAX_CHANNELS})")
    return info, first


def _page_complete(page, size: int) -> bool:
    offsets = getattr(page, "dataoffsets", ())
    counts = getattr(page, "databytecounts", ())
    if not offsets or len(offsets) != len(counts):
        return False
    return all(o > 0 and c > 0 and o + c <= size for o, c in zip(offsets, counts))


def _slice_info(page, fmt: int) -> dict[str, Any] | None:
    """The slice's JSON of a page (format 2: SLICE_TAG; format 1: the description)."""
    try:
        if fmt == 1:
            text = page.description
        else:
            tag = page.tags.get(SLICE_TAG)
            text = None if tag is None else tag.value
        info = json.loads(text)
    except (ValueError, TypeError):
        return None
    return info if isinstance(info, dict) else None


def read_recording(
    path: str | os.PathLike,
) -> tuple[np.ndarray, tuple[float, float, float], list[float], list[float]]:
    """Read a recording written by :class:`Recording`, recovering damaged files.

    Parameters
    ----------
    path : str or os.PathLike
        The recording's TIFF file: complete, left behind by a killed process,
        or truncated anywhere.  Recordings of format 1 (BigTIFF, JSON
        descriptions, written by earlier versions) are read too.

    Returns
    -------
    stack : numpy.ndarray
        ``(z, y, x)`` array of every complete slice, in recording order; for a
        recording of C > 1 channels (:func:`recording_channels`), ``(c, z, y, x)``.
    spacing : tuple of float
        Voxel spacing ``(z, y, x)`` in micrometres.
    depths : list of float
        Depth of each slice in micrometres.
    timestamps : list of float
        Timestamp of each slice (seconds).

    Raises
    ------
    RecordingError
        If the file is missing, not a recording, holds no slice yet (a
        recording opened and closed, or killed, before its first slice was
        complete), or holds no complete slice.

    Notes
    -----
    Pages are read in IFD-chain order up to the first page that is
    incomplete (data or tags beyond the end of the file, unreadable tags, a
    slice description that is not this page's); that page and anything after
    it are dropped, with a log message (in a multi-channel recording, a slice
    with fewer than C complete pages is dropped whole).  The count in page 0's
    ImageJ description is not used: it may be one short after a crash.
    """
    stack, spacing, depths, stamps, _ = _read(path)
    return stack, spacing, depths, stamps


def recording_channels(path: str | os.PathLike) -> int:
    """Channels per slice of a recording (1 for formats 1 and 2), from its first bytes."""
    p = Path(path)
    if not is_recording(p):
        if not p.is_file():
            raise RecordingError(f"{path}: no such file")
        return 1
    info, _ = _preamble_info(p, str(path))
    return int(info.get("channels", 1)) if info["lscem_recording"] == RECORDING_FORMAT_CHANNELS else 1


def read_slice_info(path: str | os.PathLike) -> list[dict[str, Any]]:
    """Each complete slice's JSON of a recording (as :func:`read_recording` reads the
    slices): ``index``, ``depth_um``, ``timestamp`` and any ``extra`` fields given to
    :meth:`Recording.append` (a motion-corrected session's ``shift_px``)."""
    return _read(path)[4]


def _read(path):
    import tifffile

    p = Path(path)
    src = str(path)
    if not p.is_file():
        raise RecordingError(f"{src}: no such file")
    size = p.stat().st_size
    fmt = RECORDING_FORMAT if is_recording(p) else 1
    rec: dict[str, Any] | None = None
    nc = 1
    if fmt == RECORDING_FORMAT:
        rec, first = _preamble_info(p, src)
        fmt = rec["lscem_recording"]
        if fmt == RECORDING_FORMAT_CHANNELS:
            nc = int(rec["channels"])
        if first == 0:
            raise RecordingError(
                f"{src}: the recording holds no slice yet (it was created, but its first slice was "
                "never completed)")
    slices: list[np.ndarray] = []
    depths: list[float] = []
    stamps: list[float] = []
    infos: list[dict[str, Any]] = []
    reason = None
    try:
        with _catch_tifffile_log() as log, tifffile.TiffFile(p) as tif:
            pages = tif.pages
            k = 0
            while True:
                try:
                    page = pages[k] if k < len(pages) else None
                except Exception as exc:  # noqa: BLE001 - any damage ends the recovery
                    reason = f"page {k} unreadable: {exc}"
                    break
                if page is None:
                    break
                info = _slice_info(page, fmt)
                if rec is None:  # format 1: the recording's own fields are on every page
                    if info is None or info.get("lscem_recording") != 1:
                        raise RecordingError(f"{src}: not an lscem recording (page 0 has no recording description)")
                    rec = info
                if info is None or (fmt == 1 and info.get("lscem_recording") != 1):
                    reason = f"page {k} has no valid slice description"
                    break
                if (
                    info.get("index") != k // nc
                    or (nc > 1 and info.get("channel") != k % nc)
                    or (fmt == 1 and (info.get("slice_yx") != rec.get("slice_yx")
                                      or info.get("dtype") != rec.get("dtype")))
                    or list(page.shape) != list(rec.get("slice_yx", ()))
                    or str(page.dtype) != rec.get("dtype")
                ):
                    reason = f"page {k} does not match the recording"
                    break
                if not _page_complete(page, size):
                    reason = f"page {k} is incomplete (file ends at byte {size})"
                    break
                try:
                    data = page.asarray()
                    depth, stamp = float(info["depth_um"]), float(info["timestamp"])
                except Exception as exc:  # noqa: BLE001
                    reason = f"page {k} unreadable: {exc}"
                    break
                slices.append(data)
                depths.append(depth)
                stamps.append(stamp)
                infos.append(info)
                k += 1
            if log.messages and reason is None and k < len(pages):
                reason = log.messages[0]
    except RecordingError:
        raise
    except Exception as exc:  # noqa: BLE001 - tifffile raises many types on damaged files
        if not slices:
            raise RecordingError(f"{src}: no complete slice could be read: {exc}") from None
        reason = str(exc)
    if nc > 1 and len(slices) % nc:
        part = len(slices) % nc
        reason = f"slice {len(slices) // nc} has {part} of its {nc} channel pages" + (
            f" ({reason})" if reason else "")
        del slices[-part:], depths[-part:], stamps[-part:], infos[-part:]
    if not slices:
        raise RecordingError(f"{src}: recording holds no complete slice" + (f" ({reason})" if reason else ""))
    assert rec is not None
    try:
        spacing = check_spacing(rec["spacing"])
    except (KeyError, ValueError) as exc:
        raise RecordingError(f"{src}: invalid spacing in recording: {exc}") from None
    if reason:
        _log.warning("%s: recovered %d complete slice(s); stopped at %s", src, len(slices) // nc,
                     reason)
    stack = np.stack(slices)
    if nc > 1:
        # pages in ImageJ's czt order: (z, c) -> (c, z, y, x)
        stack = np.ascontiguousarray(stack.reshape(-1, nc, *stack.shape[1:]).transpose(1, 0, 2, 3))
        depths, stamps = depths[::nc], stamps[::nc]
        infos = [{k: v for k, v in i.items() if k != "channel"} for i in infos[::nc]]
    if not stack.dtype.isnative:
        stack = stack.astype(stack.dtype.newbyteorder("="))
    return stack, spacing, depths, stamps, infos
