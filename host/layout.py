"""Volume layouts on the host: the plain linear stack, the slice-pair buffer and the
cubic-bricked buffer.

Slice-pair layout
-----------------
Entry ``(k, j, i)`` holds the voxel ``v[k, j, i]`` and the one below it, ``v[k+1, j,
i]``: a 2-vector of the voxel type (uchar2, ushort2, float2 on the device), in an array
of ``(nz-1) x ny x nx`` entries, entry layer ``k`` being the cell layer between slices
``k`` and ``k+1``.  The array on the host is ``(nz_max-1, ny, nx, 2)``.  A trilinear
sample in cell ``(i, j, k)`` reads entries ``(k, j, i)`` and ``(k, j, i+1)``, adjacent,
with one read (four corners: both slices, both x), and entries ``(k, j+1, i..i+1)`` with
a second: two reads of two entries per sample, against eight narrow reads (linear) or
one of eight voxels (cubic).  Memory: 2x the raw volume, no padding.  Like the cubic
layout it is built vectorised (:func:`pair_from_stack`) or slice by slice
(:meth:`SlicePair.append`: slice ``k`` completes entry layer ``k-1``; the first slice
writes a provisional layer 0 with both planes slice 0).

Cubic-bricked layout
--------------------
A volume of ``nz x ny x nx`` voxels has ``(nz-1) x (ny-1) x (nx-1)`` *cells*, the cubes
between eight neighbouring voxel centres.  The cubic layout stores, for every cell, its
2x2x2 corner voxels contiguously, corner ``c = dz*4 + dy*2 + dx``, so one wide read (8
bytes for uint8, 16 for uint16, 32 for float32) gives all eight trilinear corners.
Cells are grouped in bricks of ``B^3`` cells (``B`` = build parameter ``BRICK``, a power
of two); bricks are stored x-fastest, then y, then z, and cells within a brick likewise.
The array on the host is ``(NBz, NBy, NBx, B, B, B, 8)`` with ``NB = ceil((n-1)/B)``.

Memory: 8 values per cell, so about 8x the raw volume, plus padding up to whole bricks
(for 1024x1024x40 uint16 with B=8: 80 MiB raw, 650 MiB cubic).  The linear layout costs
1x and needs eight reads per sample, the slice-pair layout 2x (156 MiB) and two reads.

Several channels
----------------
A volume of C = 2..4 channels (:class:`lscem.volume.ChannelVolume`, build parameter
``CHANNELS``) is interleaved in every layout, so one fetch serves every channel
(kernels/include/channels.h): the linear voxel holds the C values together
(``(z, y, x, c)``), a slice-pair entry the C channels' pairs (``(nz-1, ny, nx, c, 2)``),
a cubic cell the C channels' eight corners (``(..., c, 8)``).  The buffers are C times
one channel's: per voxel, uint16, linear 2C bytes (4 for two channels, 8 for four),
pair 4C (8, 16), cubic about 16C (32, 64) plus brick padding.  The host builds one
layout per channel and interleaves them on upload (:func:`interleave`).

Building is vectorised and works slice by slice: cell layer ``k`` (between slices ``k``
and ``k+1``) depends on those two slices only, so appending slice ``k`` writes exactly
cell layer ``k-1``.  :meth:`CubicBricked.append` does that, and :func:`cubic_from_stack`
builds a whole stack in one vectorised pass; the tests check that both agree.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["CubicBricked", "cubic_from_stack", "cubic_to_stack", "SlicePair",
           "pair_from_stack", "pair_to_stack", "LayoutError", "interleave"]


def interleave(flats) -> np.ndarray:
    """Channel-interleaved elements from one flat layout per channel (each ``(n, k)``:
    ``k`` = 8 corners of a cell, 2 voxels of an entry, or ``(n,)`` voxels): ``(n, C, k)``,
    element ``i`` of channel ``c`` at ``i * C + c`` -- what a kernel built with
    ``CHANNELS = C`` reads (kernels/include/channels.h)."""
    return np.ascontiguousarray(np.stack([np.asarray(f) for f in flats], axis=1))


class LayoutError(ValueError):
    """A stack or slice does not fit the layout."""


def _cell_layer(s0: np.ndarray, s1: np.ndarray) -> np.ndarray:
    """The (ny-1, nx-1, 8) corner array of the cell layer between slices s0 and s1."""
    ny, nx = s0.shape
    out = np.empty((ny - 1, nx - 1, 8), dtype=s0.dtype)
    for dz, s in enumerate((s0, s1)):
        for dy in (0, 1):
            for dx in (0, 1):
                out[..., dz * 4 + dy * 2 + dx] = s[dy:ny - 1 + dy, dx:nx - 1 + dx]
    return out


class _SliceLayers:
    """Slice-by-slice filling shared by the layouts whose layer k is built from slices k
    and k+1 (:class:`CubicBricked`'s cell layers, :class:`SlicePair`'s entry layers);
    a subclass writes a layer with ``_write_slices(k, s0, s1)``."""

    def append(self, slice_yx: np.ndarray) -> int:
        """Append the next slice; return the layer written.

        Slice k (k >= 1) completes layer k-1.  The first slice writes a provisional
        layer 0 whose two planes are both slice 0."""
        s = np.asarray(slice_yx)
        if s.shape != (self.ny, self.nx):
            raise LayoutError(f"slice shape {s.shape} does not match the volume's "
                              f"(y, x) = ({self.ny}, {self.nx})")
        if s.dtype != self.dtype:
            raise LayoutError(f"slice dtype {s.dtype} does not match the volume's {self.dtype}")
        if self.nz >= self.nz_max:
            raise LayoutError(f"volume is full: it holds {self.nz_max} slices")
        if self._last is None:
            # Provisional layer 0 with both planes = slice 0, so that the plane z = 0 can
            # be sampled before slice 1 arrives; slice 1 overwrites it.
            written = 0
            self._write_slices(0, s, s)
        else:
            written = self.nz - 1
            self._write_slices(written, self._last, s)
        self._last = s.copy()
        self.nz += 1
        return written


class CubicBricked(_SliceLayers):
    """A cubic-bricked volume buffer, built whole or slice by slice.

    Parameters
    ----------
    shape_yx : (int, int)
        Slice shape; both at least 2.
    nz_max : int
        Slices the buffer can hold (at least 2).
    dtype : numpy dtype
        uint8, uint16 or float32.
    brick : int
        Cells per brick edge, a power of two.
    """

    def __init__(self, shape_yx, nz_max: int, dtype, brick: int):
        ny, nx = (int(s) for s in shape_yx)
        if ny < 2 or nx < 2 or nz_max < 2:
            raise LayoutError(f"cubic layout needs at least 2 voxels per axis, "
                              f"got (z, y, x) = ({nz_max}, {ny}, {nx})")
        if brick < 1 or brick & (brick - 1):
            raise LayoutError(f"brick must be a power of two, got {brick}")
        self.ny, self.nx, self.nz_max, self.brick = ny, nx, int(nz_max), int(brick)
        self.dtype = np.dtype(dtype)
        b = self.brick
        self.nb = (math.ceil((nz_max - 1) / b), math.ceil((ny - 1) / b), math.ceil((nx - 1) / b))
        self.cells = np.zeros(self.nb + (b, b, b, 8), dtype=self.dtype)
        self.nz = 0
        self._last: np.ndarray | None = None

    @property
    def nbytes(self) -> int:
        return self.cells.nbytes

    @staticmethod
    def nbytes_for(shape_zyx, dtype, brick: int) -> int:
        """Bytes a cubic buffer of this shape takes, without allocating it."""
        nz, ny, nx = shape_zyx
        nb = [math.ceil(max(n - 1, 1) / brick) for n in (nz, ny, nx)]
        return int(np.prod(nb)) * brick ** 3 * 8 * np.dtype(dtype).itemsize

    def _write_layer(self, k: int, layer: np.ndarray) -> None:
        b = self.brick
        nby, nbx = self.nb[1], self.nb[2]
        pad = np.zeros((nby * b, nbx * b, 8), dtype=self.dtype)
        pad[: self.ny - 1, : self.nx - 1] = layer
        self.cells[k // b, :, :, k % b] = pad.reshape(nby, b, nbx, b, 8).transpose(0, 2, 1, 3, 4)

    def _write_slices(self, k: int, s0: np.ndarray, s1: np.ndarray) -> None:
        self._write_layer(k, _cell_layer(s0, s1))

    def brick_layer_range(self, k: int) -> tuple[int, int]:
        """Element range (in cells) of the brick layer holding cell layer k: what to upload."""
        b = self.brick
        per_layer = self.nb[1] * self.nb[2] * b ** 3
        bz = k // b
        return bz * per_layer, (bz + 1) * per_layer

    def flat(self) -> np.ndarray:
        """The buffer as (cells, 8), the order the kernels read."""
        return self.cells.reshape(-1, 8)


def cubic_from_stack(stack: np.ndarray, brick: int) -> CubicBricked:
    """Build the cubic-bricked buffer of a whole (z, y, x) stack in one vectorised pass."""
    stack = np.asarray(stack)
    if stack.ndim != 3:
        raise LayoutError(f"stack must be 3-D (z, y, x), got shape {stack.shape}")
    nz, ny, nx = stack.shape
    cb = CubicBricked((ny, nx), nz, stack.dtype, brick)
    b = brick
    nbz, nby, nbx = cb.nb
    pad = np.zeros((nbz * b, nby * b, nbx * b, 8), dtype=stack.dtype)
    for dz in (0, 1):
        for dy in (0, 1):
            for dx in (0, 1):
                pad[: nz - 1, : ny - 1, : nx - 1, dz * 4 + dy * 2 + dx] = \
                    stack[dz:nz - 1 + dz, dy:ny - 1 + dy, dx:nx - 1 + dx]
    cb.cells[...] = pad.reshape(nbz, b, nby, b, nbx, b, 8).transpose(0, 2, 4, 1, 3, 5, 6)
    cb.nz = nz
    cb._last = stack[-1].copy()
    return cb


def cubic_to_stack(cb: CubicBricked) -> np.ndarray:
    """Recover the (z, y, x) voxels from a cubic buffer (every voxel, from the corners)."""
    b = cb.brick
    nbz, nby, nbx = cb.nb
    cells = cb.cells.transpose(0, 3, 1, 4, 2, 5, 6).reshape(nbz * b, nby * b, nbx * b, 8)
    nz, ny, nx = cb.nz, cb.ny, cb.nx
    out = np.empty((nz, ny, nx), dtype=cb.dtype)
    c = cells[: nz - 1, : ny - 1, : nx - 1]
    out[:-1, :-1, :-1] = c[..., 0]
    out[:-1, :-1, -1] = c[:, :, -1, 1]
    out[:-1, -1, :-1] = c[:, -1, :, 2]
    out[:-1, -1, -1] = c[:, -1, -1, 3]
    out[-1, :-1, :-1] = c[-1, ..., 4]
    out[-1, :-1, -1] = c[-1, :, -1, 5]
    out[-1, -1, :-1] = c[-1, -1, :, 6]
    out[-1, -1, -1] = c[-1, -1, -1, 7]
    return out


class SlicePair(_SliceLayers):
    """A slice-pair volume buffer, built whole or slice by slice.

    Parameters
    ----------
    shape_yx : (int, int)
        Slice shape; both at least 2.
    nz_max : int
        Slices the buffer can hold (at least 2): ``nz_max - 1`` entry layers.
    dtype : numpy dtype
        uint8, uint16 or float32.
    """

    def __init__(self, shape_yx, nz_max: int, dtype):
        ny, nx = (int(s) for s in shape_yx)
        if ny < 2 or nx < 2 or nz_max < 2:
            raise LayoutError(f"pair layout needs at least 2 voxels per axis, "
                              f"got (z, y, x) = ({nz_max}, {ny}, {nx})")
        self.ny, self.nx, self.nz_max = ny, nx, int(nz_max)
        self.dtype = np.dtype(dtype)
        self.entries = np.zeros((self.nz_max - 1, ny, nx, 2), dtype=self.dtype)
        self.nz = 0
        self._last: np.ndarray | None = None

    @property
    def nbytes(self) -> int:
        return self.entries.nbytes

    @staticmethod
    def nbytes_for(shape_zyx, dtype) -> int:
        """Bytes a slice-pair buffer of this shape takes, without allocating it."""
        nz, ny, nx = (int(n) for n in shape_zyx)
        return max(nz - 1, 1) * ny * nx * 2 * np.dtype(dtype).itemsize

    def _write_slices(self, k: int, s0: np.ndarray, s1: np.ndarray) -> None:
        self.entries[k, ..., 0] = s0
        self.entries[k, ..., 1] = s1

    def layer_range(self, k: int) -> tuple[int, int]:
        """Element range (in entries) of entry layer k: what to upload."""
        per_layer = self.ny * self.nx
        return k * per_layer, (k + 1) * per_layer

    def flat(self) -> np.ndarray:
        """The buffer as (entries, 2), the order the kernels read."""
        return self.entries.reshape(-1, 2)


def pair_from_stack(stack: np.ndarray) -> SlicePair:
    """Build the slice-pair buffer of a whole (z, y, x) stack in one vectorised pass."""
    stack = np.asarray(stack)
    if stack.ndim != 3:
        raise LayoutError(f"stack must be 3-D (z, y, x), got shape {stack.shape}")
    nz, ny, nx = stack.shape
    sp = SlicePair((ny, nx), nz, stack.dtype)
    sp.entries[..., 0] = stack[:-1]
    sp.entries[..., 1] = stack[1:]
    sp.nz = nz
    sp._last = stack[-1].copy()
    return sp


def pair_to_stack(sp: SlicePair) -> np.ndarray:
    """Recover the (z, y, x) voxels from a slice-pair buffer (upper planes, then the last
    layer's lower one)."""
    nz = sp.nz
    out = np.empty((nz, sp.ny, sp.nx), dtype=sp.dtype)
    if nz == 0:
        return out
    out[:nz - 1] = sp.entries[:nz - 1, ..., 0]
    out[nz - 1] = sp.entries[max(nz - 2, 0), ..., 1 if nz >= 2 else 0]
    return out
