"""Synthetic partial images for checking and timing the compositing layer.

Shared by ``tests/test_cluster.py``, the scripts it runs under ``mpiexec`` and
``bench/bench_composite.py``, so that what is timed is what was validated. Every rank can
build every rank's image from the seed, so the root can check the composite against
:func:`lscem.cluster.compositing.composite_reference` without receiving them.
"""

from __future__ import annotations

import numpy as np

from .compositing import get_operator

__all__ = ["random_partials"]


def random_partials(
    nranks: int, shape: tuple, op, seed: int, *, empty_fraction: float = 0.25
) -> list[np.ndarray]:
    """Random float32 partial images with empty pixels and ties, one per rank.

    Parameters
    ----------
    nranks : int
        Number of images.
    shape : tuple of int
        ``(H, W)`` or ``(H, W, C)``; C defaults to 4.
    op : str or Operator
        Operator the images are meant for:

        - ``over``: premultiplied RGBA, alpha uniform in [0, 1] with some exactly 0
          (empty, colour 0) and some exactly 1 (opaque).
        - ``max`` / ``min``: value in channel 0 drawn from 8 levels (so ranks tie), empty
          ``-inf`` / ``+inf``; channels 1.. random (they show which fragment won).
        - ``sum``: channel 1 a count 0..4, channel 0 a sum of that many samples in [0, 1).
        - ``nearest``: value random, depth in channel 1 drawn from 8 levels (ties),
          empty depth ``+inf``.
    seed : int
        Seed of :func:`numpy.random.default_rng`.
    empty_fraction : float, optional
        Fraction of empty pixels per image.

    Returns
    -------
    list of ndarray
        ``nranks`` C-contiguous float32 arrays.
    """
    op = get_operator(op)
    if len(shape) == 2:
        shape = (*shape, 4)
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(nranks):
        img = rng.random(shape, dtype=np.float32)
        empty = rng.random(shape[:2]) < empty_fraction
        if op.name == "over":
            a = img[..., 3]
            a[rng.random(shape[:2]) < 0.1] = 1.0
            a[empty] = 0.0
            img[..., :3] *= a[..., None]
        elif op.name in ("max", "min"):
            img[..., 0] = rng.integers(0, 8, shape[:2]) / 8.0
            img[..., 0][empty] = op.empty[0]
        elif op.name == "sum":
            n = rng.integers(0, 5, shape[:2]).astype(np.float32)
            n[empty] = 0.0
            img[..., 1] = n
            img[..., 0] *= n
        elif op.name == "nearest":
            img[..., 1] = rng.integers(0, 8, shape[:2]) / 8.0
            img[..., 1][empty] = np.inf
        out.append(np.ascontiguousarray(img))
    return out
