"""The one mapping of numbers to 8-bit picture levels, shared by every picture lscem
writes (lscem.outputs for renders and live images, lscem.pictures for the depth-coded,
side and montage pictures): a value v shows as ``rint(clip((v - lo) / (hi - lo), 0, 1)
* 255)``; NaN and -inf black, +inf white.  No imports from the rest of lscem, so both
writers can use it without importing each other.
"""

from __future__ import annotations

import numpy as np

__all__ = ["unit_levels", "to_u8"]


def unit_levels(x: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """``(x - lo) / (hi - lo)`` clipped to 0..1, float64; NaN and -inf 0, +inf 1."""
    v = (np.asarray(x, np.float64) - lo) / (hi - lo)
    return np.clip(np.nan_to_num(v, nan=0.0, posinf=1.0, neginf=0.0), 0.0, 1.0)


def to_u8(unit: np.ndarray) -> np.ndarray:
    """Levels in 0..1 (non-finite as in :func:`unit_levels`) to uint8."""
    x = np.nan_to_num(np.asarray(unit, np.float64), nan=0.0, posinf=1.0, neginf=0.0)
    return np.rint(np.clip(x, 0.0, 1.0) * 255.0).astype(np.uint8)
