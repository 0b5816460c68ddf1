"""Crash-safe recording of an acquisition, one slice at a time, to a TIFF file.

A :class:`Recording` appends every slice as its own TIFF page (written by
:class:`tifffile.TiffWriter`) with a JSON ImageDescription holding the slice's
depth, timestamp, the voxel spacing and the recording's metadata.  After each
:meth:`Recording.append` returns, the file on disk is a valid TIFF holding
every slice appended so far, and has been flushed and ``fsync``-ed.

Crash safety does not rely on the order in which tifffile writes its bytes:
tifffile writes into an in-memory journal (:class:`_Journal`), and each page is
committed in two steps, each followed by ``fsync``:

1. all new bytes (the page's IFD, tag values and pixel data) are appended
   past the current end of file -- nothing points at them yet, so a crash
   here leaves only ignorable trailing bytes;
2. the few bytes that link the new page into the IFD chain (the previous
   page's next-IFD offset, or the header's first-IFD offset) are written in
   place.

A process killed at any moment therefore leaves a file that plain
``tifffile.imread`` reads, holding every completed slice.
:func:`read_recording` additionally recovers files damaged otherwise (for
example truncated mid-page by a copy): it returns all complete pages.
"""

from __future__ import annotations

import datetime as _dt
import io
import json
import logging
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from .io import SUPPORTED_DTYPES, StackError, _catch_tifffile_log, check_spacing

__all__ = ["Recording", "RecordingError", "read_recording", "RECORDING_FORMAT"]

#: Value of the ``lscem_recording`` key in every page's JSON description.
RECORDING_FORMAT = 1

_log = logging.getLogger(__name__)


class RecordingError(StackError):
    """A recording cannot be written or read; the message names the file."""


class _Journal(io.RawIOBase):
    """A write-only, seekable stream that buffers writes until :meth:`commit`.

    ``tifffile`` writes a page as a mix of appends and small in-place patches
    (the link from the previous IFD).  :meth:`commit` applies the appended
    bytes first and the patches last, each followed by ``fsync``, so the file
    on disk is a valid TIFF before and after every page.
    """

    def __init__(self, f, name: str) -> None:
        super().__init__()
        self._f = f
        self.name = name
        self._size = os.fstat(f.fileno()).st_size  # committed size on disk
        self._pos = self._size
        self._end = self._size  # logical size including pending writes
        self._pending: list[tuple[int, bytes]] = []

    # -- stream interface used by tifffile -------------------------------
    def writable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def readable(self) -> bool:
        return False

    def write(self, b) -> int:
        data = bytes(b)
        if data:
            self._pending.append((self._pos, data))
            self._pos += len(data)
            self._end = max(self._end, self._pos)
        return len(data)

    def seek(self, offset: int, whence: int = io.SEEK_SET) -> int:
        if whence == io.SEEK_SET:
            pos = offset
        elif whence == io.SEEK_CUR:
            pos = self._pos + offset
        elif whence == io.SEEK_END:
            pos = self._end + offset
        else:
            raise ValueError(f"invalid whence {whence}")
        if pos < 0:
            raise ValueError("negative seek position")
        self._pos = pos
        return pos

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:  # commits are explicit
        return None

    # -- journal ----------------------------------------------------------
    @property
    def committed_size(self) -> int:
        return self._size

    def discard(self) -> None:
        """Forget pending writes (the file on disk is untouched)."""
        self._pending.clear()
        self._pos = self._end = self._size

    def commit(self) -> None:
        """Write pending bytes to disk: appended data first, then patches."""
        if not self._pending:
            return
        start = self._size
        tail = bytearray(max(0, self._end - start))  # holes (seeks past the end) are zeros
        patches: list[tuple[int, bytes]] = []
        for off, data in self._pending:
            if off >= start:
                tail[off - start : off - start + len(data)] = data
            elif off + len(data) <= start:
                patches.append((off, data))
            else:  # straddles the old end of file
                k = start - off
                patches.append((off, data[:k]))
                tail[0 : len(data) - k] = data[k:]
        f = self._f
        if tail:
            f.seek(start)
            f.write(tail)
            f.flush()
            os.fsync(f.fileno())
        if patches:
            for off, data in patches:
                f.seek(off)
                f.write(data)
            f.flush()
            os.fsync(f.fileno())
        self._size = self._end
        self._pending.clear()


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
        step; each slice's actual depth is recorded separately).
    metadata : mapping, optional
        JSON-serialisable information about the acquisition (device,
        settings, ...), stored with the first slice.
    overwrite : bool, optional
        Replace an existing file.  Default False: refuse, so that a finished
        or crashed recording is never truncated by accident.
    bigtiff : bool, optional
        Write BigTIFF (default True), so that recordings may exceed 4 GiB.

    Raises
    ------
    RecordingError
        If an argument is invalid or the file exists (without ``overwrite``)
        or cannot be created.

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
        bigtiff: bool = True,
    ) -> None:
        import tifffile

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
        meta = dict(metadata or {})
        try:
            json.dumps(meta, allow_nan=False)
        except (TypeError, ValueError) as exc:
            raise RecordingError(f"{src}: metadata must be JSON-serialisable: {exc}") from None
        self.shape_yx: tuple[int, int] = shape  # type: ignore[assignment]
        self.dtype = dt.newbyteorder("=")
        self.metadata = meta
        self.count = 0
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
            self._journal = _Journal(self._file, str(self.path))
            self._writer = tifffile.TiffWriter(self._journal, bigtiff=bigtiff)
            self._journal.commit()  # the header alone (no page yet)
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

    def _description(self, depth_um: float, timestamp: float) -> str:
        info: dict[str, Any] = {
            "lscem_recording": RECORDING_FORMAT,
            "index": self.count,
            "depth_um": depth_um,
            "timestamp": timestamp,
            "spacing": list(self.spacing),
            "dtype": str(self.dtype),
            "slice_yx": list(self.shape_yx),
        }
        if self.count == 0:
            info["metadata"] = self.metadata
        return json.dumps(info, allow_nan=False)

    def append(self, slice2d: np.ndarray, *, depth_um: float, timestamp) -> int:
        """Append one slice and make it durable on disk.

        Parameters
        ----------
        slice2d : numpy.ndarray
            Array of shape ``shape_yx`` and the recording's dtype (byte order
            may differ).
        depth_um : float
            Depth of the slice below the tissue surface, in micrometres.
        timestamp : float or datetime.datetime
            Acquisition time: seconds (e.g. :func:`time.time`) or a
            timezone-aware datetime (stored as POSIX seconds).

        Returns
        -------
        int
            Number of slices recorded so far.

        Raises
        ------
        RecordingError
            If the slice's shape or dtype is wrong, depth or timestamp is not
            finite, or the recording is closed; nothing is written then.  If
            writing itself fails, the file keeps the earlier slices and the
            recording refuses further appends.
        """
        src = str(self.path)
        if self._closed:
            raise RecordingError(f"{src}: recording is closed")
        if self._broken:
            raise RecordingError(f"{src}: recording stopped after an earlier write error: {self._broken}")
        arr = np.asarray(slice2d)
        if arr.shape != self.shape_yx:
            raise RecordingError(f"{src}: slice has shape {arr.shape}, the recording needs {self.shape_yx}")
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
        arr = np.ascontiguousarray(arr, dtype=self.dtype)
        dy, dx = self.spacing[1], self.spacing[2]
        try:
            self._writer.write(
                arr,
                photometric="minisblack",
                contiguous=False,
                metadata=None,
                description=self._description(depth, ts),
                # TIFF resolution in pixels per centimetre
                resolution=(1e4 / dx, 1e4 / dy),
                resolutionunit="CENTIMETER",
            )
            self._journal.commit()
        except Exception as exc:
            self._journal.discard()
            self._broken = f"{type(exc).__name__}: {exc}"
            raise RecordingError(f"{src}: writing slice {self.count} failed: {exc}") from exc
        self.count += 1
        return self.count

    def close(self) -> None:
        """Finish the file (idempotent).  Every appended slice is already on disk."""
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.close()
            if not self._broken:
                self._journal.commit()
            else:
                self._journal.discard()
        finally:
            self._file.close()


def _page_complete(page, size: int) -> bool:
    offsets = getattr(page, "dataoffsets", ())
    counts = getattr(page, "databytecounts", ())
    if not offsets or len(offsets) != len(counts):
        return False
    return all(o > 0 and c > 0 and o + c <= size for o, c in zip(offsets, counts))


def read_recording(
    path: str | os.PathLike,
) -> tuple[np.ndarray, tuple[float, float, float], list[float], list[float]]:
    """Read a recording written by :class:`Recording`, recovering damaged files.

    Parameters
    ----------
    path : str or os.PathLike
        The recording's TIFF file: complete, left behind by a killed process,
        or truncated anywhere.

    Returns
    -------
    stack : numpy.ndarray
        ``(z, y, x)`` array of every complete slice, in recording order.
    spacing : tuple of float
        Voxel spacing ``(z, y, x)`` in micrometres.
    depths : list of float
        Depth of each slice in micrometres.
    timestamps : list of float
        Timestamp of each slice (seconds).

    Raises
    ------
    RecordingError
        If the file is missing, not a recording, or holds no complete slice.

    Notes
    -----
    Pages are read in IFD-chain order up to the first page that is
    incomplete (data or description beyond the end of the file, unreadable
    tags, a description that is not this page's JSON); that page and anything
    after it are dropped, with a log message.
    """
    import tifffile

    p = Path(path)
    src = str(path)
    if not p.is_file():
        raise RecordingError(f"{src}: no such file")
    size = p.stat().st_size
    slices: list[np.ndarray] = []
    depths: list[float] = []
    stamps: list[float] = []
    spacing = None
    first: dict[str, Any] | None = None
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
                try:
                    info = json.loads(page.description)
                except (ValueError, TypeError):
                    info = None
                if not isinstance(info, dict) or info.get("lscem_recording") != RECORDING_FORMAT:
                    if k == 0:
                        raise RecordingError(f"{src}: not an lscem recording (page 0 has no recording description)")
                    reason = f"page {k} has no valid recording description"
                    break
                if first is None:
                    first = info
                    try:
                        spacing = check_spacing(info["spacing"])
                    except (KeyError, ValueError) as exc:
                        raise RecordingError(f"{src}: invalid spacing in recording: {exc}") from None
                if (
                    info.get("index") != k
                    or info.get("slice_yx") != first.get("slice_yx")
                    or info.get("dtype") != first.get("dtype")
                    or tuple(page.shape) != tuple(first.get("slice_yx", ()))
                    or str(page.dtype) != first.get("dtype")
                ):
                    reason = f"page {k} does not match the recording"
                    break
                if not _page_complete(page, size):
                    reason = f"page {k} is incomplete (file ends at byte {size})"
                    break
                try:
                    data = page.asarray()
                except Exception as exc:  # noqa: BLE001
                    reason = f"page {k} pixel data unreadable: {exc}"
                    break
                slices.append(data)
                depths.append(float(info["depth_um"]))
                stamps.append(float(info["timestamp"]))
                k += 1
            if log.messages and reason is None and k < len(pages):
                reason = log.messages[0]
    except RecordingError:
        raise
    except Exception as exc:  # noqa: BLE001 - tifffile raises many types on damaged files
        if not slices:
            raise RecordingError(f"{src}: no complete slice could be read: {exc}") from None
        reason = str(exc)
    if not slices:
        raise RecordingError(f"{src}: recording holds no complete slice" + (f" ({reason})" if reason else ""))
    if reason:
        _log.warning("%s: recovered %d complete slice(s); stopped at %s", src, len(slices), reason)
    stack = np.stack(slices)
    if not stack.dtype.isnative:
        stack = stack.astype(stack.dtype.newbyteorder("="))
    assert spacing is not None
    return stack, spacing, depths, stamps
