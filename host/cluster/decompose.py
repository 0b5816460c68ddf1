"""Split a slice stack into z slabs for sort-last rendering, and order them for a view.

A stack of ``nz`` slices has ``nz - 1`` cells along z (a cell lies between two
neighbouring slices; trilinear sampling inside it needs both). Rank ``r`` owns the slabs
of cells between slices ``z0`` and ``z1`` of ``slab_bounds(nz, p)[r]`` and therefore
holds slices ``z0 .. z1`` *inclusive*: consecutive slabs share one slice (a one-voxel
overlap), so every cell of the full volume belongs to exactly one slab::

    slices  0   1   2   3   4   5   6        nz = 7, 3 parts
    cells     c0  c1  c2  c3  c4  c5
    part 0  [0 ------ 2]                     cells c0, c1
    part 1          [2 ------ 4]             cells c2, c3
    part 2                  [4 ------ 6]     cells c4, c5
"""

from __future__ import annotations

from typing import Sequence

__all__ = ["slab_bounds", "visibility_order"]


def slab_bounds(nz: int, nparts: int) -> list[tuple[int, int]]:
    """Balanced z slabs of a stack, sharing one slice between neighbours.

    Parameters
    ----------
    nz : int
        Number of slices, ``nz >= 2``.
    nparts : int
        Number of parts, ``1 <= nparts <= nz - 1`` (each part gets at least one cell).

    Returns
    -------
    list of tuple of int
        ``(z0, z1)`` per part, slice indices inclusive: part r holds slices
        ``z0 .. z1`` and the ``z1 - z0`` cells between them. ``bounds[0][0] == 0``,
        ``bounds[-1][1] == nz - 1`` and ``bounds[r][1] == bounds[r + 1][0]``; the cell
        counts differ by at most one, the larger ones first.

    Raises
    ------
    ValueError
        If ``nz < 2`` or `nparts` is out of range.

    Examples
    --------
    >>> slab_bounds(7, 3)
    [(0, 2), (2, 4), (4, 6)]
    >>> slab_bounds(8, 3)
    [(0, 3), (3, 5), (5, 7)]
    """
    nz, nparts = int(nz), int(nparts)
    if nz < 2:
        raise ValueError(f"need at least 2 slices (one cell) to split, got nz={nz}")
    ncells = nz - 1
    if not 1 <= nparts <= ncells:
        raise ValueError(f"nparts must be in 1..{ncells} (the number of cells), got {nparts}")
    base, extra = divmod(ncells, nparts)
    bounds, z0 = [], 0
    for r in range(nparts):
        z1 = z0 + base + (1 if r < extra else 0)
        bounds.append((z0, z1))
        z0 = z1
    return bounds


def visibility_order(bounds: Sequence[tuple[int, int]], view_dir_z: float) -> list[int]:
    """Ranks front to back for a parallel projection.

    Parameters
    ----------
    bounds : sequence of (int, int)
        Slabs as returned by :func:`slab_bounds` (non-overlapping in cells, listed in
        any order); index = rank.
    view_dir_z : float
        z component, in index space, of the viewing direction (from the eye into the
        scene). Positive: rays advance toward increasing z, so the slab with the smallest
        z is in front. Negative: the reverse.

    Returns
    -------
    list of int
        Ranks, front first, for :func:`lscem.cluster.compositing.composite`.

    Notes
    -----
    With ``view_dir_z == 0`` rays run parallel to the slabs: each ray stays in one
    z plane and so crosses the cells of one slab only, and every order composites to
    the same image; ascending z is returned so that all ranks agree. (A ray lying
    exactly in a shared slice plane meets two slabs; for ``over`` and ``sum`` the
    renderer must let only one of them sample that plane, or it counts twice.)

    For a perspective camera there is no single direction; sorting the slabs by their
    distance from the eye's z works (a ray only meets slabs on one side of the eye),
    which this function does not do.

    Examples
    --------
    >>> visibility_order([(0, 2), (2, 4), (4, 6)], 0.5)
    [0, 1, 2]
    >>> visibility_order([(0, 2), (2, 4), (4, 6)], -1.0)
    [2, 1, 0]
    """
    ranks = sorted(range(len(bounds)), key=lambda r: (bounds[r][0], bounds[r][1]))
    if view_dir_z < 0:
        ranks.reverse()
    return ranks
