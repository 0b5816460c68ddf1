"""What the stack reader (:mod:`lscem.io`) and the recording (:mod:`lscem.recording`) share.

A module of its own so that neither imports the other for it: :mod:`lscem.io` reads
recordings through :mod:`lscem.recording`, which needs the error type, the pixel types
and the spacing check below -- kept here, the import graph has no cycle.  Everything is
re-exported by :mod:`lscem.io` under its old names (``lscem.io.StackError``,
``lscem.io.check_spacing``, ...).
"""

from __future__ import annotations

import contextlib
import logging
import math
from collections.abc import Iterator, Sequence

import numpy as np

__all__ = ["SUPPORTED_DTYPES", "StackError", "check_spacing"]

#: Pixel types returned by :func:`lscem.io.read_stack` and written by a recording.
SUPPORTED_DTYPES = (np.dtype(np.uint8), np.dtype(np.uint16), np.dtype(np.float32))


class StackError(ValueError):
    """A stack file cannot be read or its content is unusable.

    The message names the file and the problem.
    """


def check_spacing(spacing: Sequence[float], *, what: str = "spacing") -> tuple[float, float, float]:
    """Validate a voxel spacing.

    Parameters
    ----------
    spacing : sequence of float
        Three numbers ``(z, y, x)`` in micrometres.
    what : str, optional
        Name used in the error message.

    Returns
    -------
    tuple of float
        The spacing as three Python floats.

    Raises
    ------
    ValueError
        Unless ``spacing`` is three positive finite numbers.
    """
    if isinstance(spacing, (str, bytes)):
        raise ValueError(f"{what} must be three numbers (z, y, x) in um, got the string {spacing!r}")
    try:
        values = tuple(float(s) for s in spacing)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be three numbers (z, y, x) in um, got {spacing!r}") from None
    if len(values) != 3:
        raise ValueError(f"{what} must be three numbers (z, y, x) in um, got {len(values)}: {spacing!r}")
    bad = [v for v in values if not (math.isfinite(v) and v > 0)]
    if bad:
        raise ValueError(f"{what} must be positive and finite (z, y, x) in um, got {spacing!r}")
    return values  # type: ignore[return-value]


class _LogCatcher(logging.Handler):
    """Collects tifffile's log records of level WARNING and above."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.messages: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.messages.append(record.getMessage())


@contextlib.contextmanager
def _catch_tifffile_log() -> Iterator[_LogCatcher]:
    """Capture (and keep from propagating) tifffile's warnings while reading."""
    log = logging.getLogger("tifffile")
    catcher = _LogCatcher()
    old = log.propagate
    log.addHandler(catcher)
    log.propagate = False
    try:
        yield catcher
    finally:
        log.removeHandler(catcher)
        log.propagate = old
