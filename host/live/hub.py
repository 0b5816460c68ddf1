"""The live page's state: what the producers (an acquisition's threads) last published.

A :class:`LiveHub` holds the latest state of each kind -- the live image, its depth-coded
twin, the session's overview, the progress, the per-slice quality rows, the final report
-- and tells whoever listens (the :class:`lscem.live.LiveServer`) that something changed.
Publishing never blocks: it copies the (small) metadata, swaps the new state in under a
lock held for a few assignments, and calls the listeners, which only mark the change and
wake their event loop thread-safely.  Nothing here does I/O or waits on a client.

No imports from the rest of lscem and none of aiohttp, so a producer can build and feed a
hub whether or not anything serves it.
"""

from __future__ import annotations

import math
import threading
import time
from typing import Any, Callable

__all__ = ["LiveHub", "IMAGE_KINDS", "jsonable", "png_bytes"]

#: The image slots a hub keeps (each the latest PNG of its kind).
IMAGE_KINDS = ("live", "coded", "overview")

#: Most quality rows a hub keeps (one per slice; far more than any session has).
MAX_QUALITY_ROWS = 20000

#: Most viewer changes a hub keeps for the report (oldest dropped, counted).
MAX_VIEWER_CHANGES = 10000

#: PNG signature: published images are checked to be PNGs (the page and /img/* say so).
_PNG = b"\x89PNG\r\n\x1a\n"


def jsonable(value: Any, _depth: int = 0) -> Any:
    """A JSON-safe copy of ``value``: dicts (string keys), lists, str, bool, int, float;
    NumPy scalars and arrays through ``tolist``/``item``; NaN and infinities as None
    (JSON has neither, and a browser's JSON.parse rejects them); anything else as its
    ``str``.  Nesting deeper than 32 levels is cut (as a string)."""
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, int):
        return int(value)
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if _depth > 32:
        return str(value)
    if isinstance(value, dict):
        return {str(k): jsonable(v, _depth + 1) for k, v in value.items()}
    if isinstance(value, (list, tuple, set, frozenset)):
        return [jsonable(v, _depth + 1) for v in value]
    tolist = getattr(value, "tolist", None)          # numpy arrays and scalars
    if callable(tolist):
        try:
            return jsonable(tolist(), _depth + 1)
        except Exception:                             # noqa: BLE001 - a str is fine
            pass
    if hasattr(value, "__fspath__"):
        return str(value)
    return str(value)


def png_bytes(u8, compress_level: int = 1) -> bytes:
    """An 8-bit grey (H, W) or RGB (H, W, 3) array as PNG bytes, in memory, for
    :meth:`LiveHub.live` and the others.  ``compress_level`` 1 (the default) is fast
    and a little larger than the file writers' default of 6; that suits a picture made
    once per slice for a page on this machine or the local network."""
    import numpy as np
    from PIL import Image

    a = np.asarray(u8)
    if a.dtype != np.uint8 or not (a.ndim == 2 or (a.ndim == 3 and a.shape[2] in (3, 4))):
        raise ValueError(f"png_bytes needs uint8 (H, W), (H, W, 3) or (H, W, 4), got "
                         f"{a.dtype} {a.shape}")
    import io

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(a)).save(buf, format="PNG",
                                                  compress_level=int(compress_level))
    return buf.getvalue()


class _Image:
    __slots__ = ("png", "nz", "info", "version", "time")

    def __init__(self, png: bytes, nz: int, info: dict, version: int):
        self.png, self.nz, self.info, self.version = png, nz, info, version
        self.time = time.time()

    def meta(self) -> dict:
        return {"version": self.version, "nz": self.nz, "info": self.info,
                "bytes": len(self.png)}


def _check_png(png, what: str) -> bytes:
    if isinstance(png, (bytearray, memoryview)):
        png = bytes(png)
    if not isinstance(png, bytes) or not png.startswith(_PNG):
        raise TypeError(f"LiveHub.{what}: png must be the bytes of a PNG file, got "
                        f"{type(png).__name__}")
    return png


def _check_nz(nz, what: str) -> int:
    try:
        v = int(nz)
    except (TypeError, ValueError):
        raise TypeError(f"LiveHub.{what}: nz must be an integer, got {nz!r}") from None
    if v < 0:
        raise ValueError(f"LiveHub.{what}: nz must be >= 0, got {v}")
    return v


class LiveHub:
    """The latest state of a session for the live page (see the module docstring).

    Parameters
    ----------
    title : str
        The page's title, e.g. ``"lscem acquire: phantom"``.
    info : dict, optional
        Static facts shown on the page (slices planned, ``step_um``, mode, window, view,
        source, device, ...).  Keys the page itself uses: ``slices`` (planned count, for
        the progress bar), ``modes`` (the overview modes a page may ask for),
        ``thresholds`` (quality thresholds: ``{metric: number or {"min": a, "max": b}}``
        with the metrics ``shift_um``, ``focus``, ``snr``, ``saturated``, ``mean``, or
        ``lscem.quality.Thresholds.as_dict()``: ``max_shift_um``, ``min_snr``, ...) and
        ``overview_view`` (the overview's default request: rotate, zoom, mode, window,
        tf).  Everything else is listed as given.

    Producers call :meth:`live`, :meth:`coded`, :meth:`overview`, :meth:`progress`,
    :meth:`quality` and :meth:`report` from any thread; each returns at once.
    """

    def __init__(self, title: str = "lscem", info: dict | None = None):
        self.title = str(title)
        self.info = jsonable(dict(info or {}))
        self._lock = threading.Lock()
        self._images: dict[str, _Image | None] = {k: None for k in IMAGE_KINDS}
        self._versions = {k: 0 for k in IMAGE_KINDS}
        self._progress: dict = {}
        self._progress_version = 0
        self._quality: dict[int, dict] = {}           # index -> row, in arrival order
        self._quality_dropped = 0
        self._report: dict | None = None
        self._report_version = 0
        self._changes: list[dict] = []
        self._changes_dropped = 0
        self._listeners: list[Callable[[str, Any], None]] = []
        self._t0 = time.monotonic()
        self.publish_errors = 0                       # listener failures (never raised)

    # ------------------------------------------------------------------ listeners
    def subscribe(self, fn: Callable[[str, Any], None]) -> None:
        """Call ``fn(kind, payload)`` after every change (from the producer's thread:
        ``fn`` must not block).  ``kind`` is one of the image kinds, ``"progress"``,
        ``"quality"`` (payload: the row), ``"report"``, ``"info"``."""
        with self._lock:
            if fn not in self._listeners:
                self._listeners.append(fn)

    def unsubscribe(self, fn) -> None:
        with self._lock:
            if fn in self._listeners:
                self._listeners.remove(fn)

    def _notify(self, kind: str, payload=None) -> None:
        for fn in list(self._listeners):
            try:
                fn(kind, payload)
            except Exception:                         # noqa: BLE001 - never into a producer
                self.publish_errors += 1

    # ------------------------------------------------------------------ producers
    def _image(self, kind: str, png, nz, info) -> int:
        png = _check_png(png, kind)
        nz = _check_nz(nz, kind)
        info = jsonable(dict(info or {}))
        with self._lock:
            self._versions[kind] += 1
            v = self._versions[kind]
            self._images[kind] = _Image(png, nz, info, v)
        self._notify(kind)
        return v

    def live(self, png: bytes, nz: int, info: dict | None = None) -> int:
        """The live accumulative image after ``nz`` slices (PNG bytes, grey or RGB);
        ``info`` e.g. ``{"depth_um": z}``.  Returns the image's version (1, 2, ...)."""
        return self._image("live", png, nz, info)

    def coded(self, png: bytes, nz: int, info: dict | None = None) -> int:
        """The depth-coded live picture after ``nz`` slices (optional)."""
        return self._image("coded", png, nz, info)

    def overview(self, png: bytes, nz: int, info: dict | None = None) -> int:
        """The session's own overview render of ``nz`` slices."""
        return self._image("overview", png, nz, info)

    def set_info(self, info: dict) -> None:
        """Replace the static facts (a session that starts serving before its source is
        loaded tells them once known); the server recomputes the overview's default view
        and modes from it and sends every page a fresh state."""
        info = jsonable(dict(info or {}))
        with self._lock:
            self.info = info
        self._notify("info")

    def progress(self, info: dict) -> None:
        """Progress, merged key by key into what was published before: ``slice``, ``of``,
        ``depth_um``, ``relay``, ``faults`` (a list), ``retries``, ``state``
        (``"acquiring"``, ``"done"``, ``"error"``), anything else shown as given."""
        info = jsonable(dict(info or {}))
        with self._lock:
            self._progress = {**self._progress, **info}
            self._progress_version += 1
        self._notify("progress")

    def quality(self, row: dict) -> None:
        """One per-slice quality row: ``index``, ``depth_um``, ``shift_um`` ([dy, dx] or
        None), ``focus``, ``snr``, ``saturated`` (fraction), ``mean``, ``warnings``
        (``[{"kind": .., "message": ..}]``).  A row with an index already published
        replaces that one."""
        row = jsonable(dict(row or {}))
        try:
            idx = int(row.get("index"))
        except (TypeError, ValueError):
            idx = None
        with self._lock:
            if idx is None:
                idx = (max(self._quality) + 1) if self._quality else 0
            row["index"] = idx
            self._quality.pop(idx, None)
            self._quality[idx] = row
            while len(self._quality) > MAX_QUALITY_ROWS:
                self._quality.pop(next(iter(self._quality)))
                self._quality_dropped += 1
        self._notify("quality", row)

    def report(self, report: dict) -> None:
        """The final session report (JSON-serialisable dict)."""
        report = jsonable(dict(report or {}))
        with self._lock:
            self._report = report
            self._report_version += 1
        self._notify("report")

    # ------------------------------------------------------------------ viewer changes
    def record_view(self, change: dict) -> dict:
        """Record one overview change a page asked for (the server calls this for every
        accepted view request); adds ``time`` (Unix s) and ``t_s`` (s since the hub was
        made).  Returns the recorded entry."""
        entry = {"time": round(time.time(), 3), "t_s": round(time.monotonic() - self._t0, 3),
                 **jsonable(dict(change))}
        with self._lock:
            self._changes.append(entry)
            if len(self._changes) > MAX_VIEWER_CHANGES:
                del self._changes[0]
                self._changes_dropped += 1
        return entry

    def viewer_changes(self) -> list[dict]:
        """Every overview change a page asked for (time, t_s, rotate, zoom, mode, window,
        tf, seq), oldest first -- for the session report.  At most
        :data:`MAX_VIEWER_CHANGES` (the oldest give way; :attr:`viewer_changes_dropped`
        counts them)."""
        with self._lock:
            return [dict(c) for c in self._changes]

    @property
    def viewer_changes_dropped(self) -> int:
        return self._changes_dropped

    # ------------------------------------------------------------------ readers
    def image(self, kind: str) -> tuple[bytes, dict] | None:
        """``(png, meta)`` of the latest image of ``kind``, or None before the first."""
        with self._lock:
            im = self._images.get(kind)
        return None if im is None else (im.png, im.meta())

    def image_meta(self, kind: str) -> dict | None:
        with self._lock:
            im = self._images.get(kind)
        return None if im is None else im.meta()

    def snapshot(self) -> dict:
        """Everything a page needs on connect (a consistent copy)."""
        with self._lock:
            return {
                "title": self.title,
                "info": self.info,
                "progress": dict(self._progress),
                "quality": list(self._quality.values()),
                "quality_dropped": self._quality_dropped,
                "images": {k: (None if im is None else im.meta())
                           for k, im in self._images.items()},
                "report": self._report,
            }

    def latest_progress(self) -> dict:
        with self._lock:
            return dict(self._progress)

    def latest_report(self) -> dict | None:
        with self._lock:
            return self._report

    def quality_rows(self) -> list[dict]:
        with self._lock:
            return list(self._quality.values())
