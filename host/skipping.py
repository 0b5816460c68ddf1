"""Empty-space skipping: the per-block value-range table and its per-mode keys.

Block ``b`` of edge ``S`` cells (build parameter ``SKIP_BLOCK``) covers the voxels
``[b*S, b*S + S]`` along each axis (one voxel of overlap: the upper corners of its last
cells), so every trilinear sample taken inside it lies in the block's ``[min, max]``.
:func:`block_ranges` computes that table with separable NumPy reductions;
:func:`block_keys` turns it into the one float per block that kernels/include/skip.h
tests.  Skipping is exact: a skipped sample could not have changed the pixel.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["block_ranges", "block_keys", "table_shape"]


def table_shape(shape_zyx, block: int) -> tuple[int, int, int]:
    """Blocks along (z, y, x) for a volume of ``shape_zyx`` voxels."""
    return tuple(max(1, math.ceil((n - 1) / block)) for n in shape_zyx)


def _reduce_axis(a: np.ndarray, axis: int, block: int, op) -> np.ndarray:
    n = a.shape[axis]
    nb = max(1, math.ceil((n - 1) / block))
    need = nb * block + 1
    pad = [(0, 0)] * a.ndim
    pad[axis] = (0, max(0, need - n))
    a = np.pad(a, pad, mode="edge")
    main = np.take(a, np.arange(nb * block), axis=axis)
    shp = list(main.shape)
    shp[axis:axis + 1] = [nb, block]
    main = op.reduce(main.reshape(shp), axis=axis + 1)
    extra = np.take(a, np.arange(1, nb + 1) * block, axis=axis)   # voxel b*S + S
    return op(main, extra)


def block_ranges(data: np.ndarray, block: int) -> tuple[np.ndarray, np.ndarray]:
    """(min, max) per block, float32 arrays of :func:`table_shape`."""
    lo = hi = data
    for axis in range(3):
        lo = _reduce_axis(lo, axis, block, np.minimum)
        hi = _reduce_axis(hi, axis, block, np.maximum)
    return lo.astype(np.float32), hi.astype(np.float32)


def block_keys(mode: str, lo: np.ndarray, hi: np.ndarray, *, tf_table=None, tf_lo=0.0,
               tf_scale=1.0) -> np.ndarray:
    """The float key per block that skip.h tests for ``mode`` (C-contiguous, x fastest).

    For alpha, the key is the largest opacity the kernel's transfer-function lookup can
    return for a value in the block's range: the maximum alpha over the table rows from
    floor(u(min)) - 1 to ceil(u(max)) + 1 (linear interpolation never exceeds its end
    rows; the extra row each side covers float32 rounding of u, and is not needed where
    u is clamped to an end of the table).
    """
    if mode == "mip":
        key = hi
    elif mode == "minip":
        key = -lo
    elif mode == "nearest":
        key = hi
    elif mode == "average":
        key = np.maximum(np.abs(lo), np.abs(hi))
    elif mode == "alpha":
        a = np.asarray(tf_table, np.float64)[:, 3]
        size = a.shape[0]
        u0 = np.clip((lo.astype(np.float64) - tf_lo) * tf_scale, 0, 1) * (size - 1)
        u1 = np.clip((hi.astype(np.float64) - tf_lo) * tf_scale, 0, 1) * (size - 1)
        # one row of margin each side where u is inside (0, size-1): the kernel rounds u
        # in float32; a clamped u (0 or size-1) is exact on both sides
        inner0 = (u0 > 0) & (u0 < size - 1)
        inner1 = (u1 > 0) & (u1 < size - 1)
        i0 = np.clip(np.floor(u0).astype(np.int64) - inner0, 0, size - 1)
        i1 = np.clip(np.ceil(u1).astype(np.int64) + inner1, 0, size - 1)
        # max of a over rows [i0, i1]: one running maximum per distinct start row
        best = np.zeros(lo.shape)
        for start in np.unique(i0):
            sel = i0 == start
            seg = np.maximum.accumulate(a[start:])
            best[sel] = seg[i1[sel] - start]
        key = best
    else:
        raise ValueError(f"unknown mode {mode!r}")
    return np.ascontiguousarray(key, dtype=np.float32)
