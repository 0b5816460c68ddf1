"""The volume: a (possibly growing) stack of slices with its voxel spacing."""

from __future__ import annotations

import threading
from typing import Sequence

import numpy as np

from .io import SUPPORTED_DTYPES  # the dtypes the kernels read (one list for reader and kernels)
from .io import check_spacing as _io_check_spacing

__all__ = ["Volume", "ChannelVolume", "VolumeError", "SUPPORTED_DTYPES", "check_spacing"]

class VolumeError(ValueError):
    """The array or spacing cannot be rendered."""


def check_spacing(spacing) -> tuple[float, float, float]:
    """Spacing as three positive finite floats (z, y, x) in µm, else VolumeError."""
    try:
        return _io_check_spacing(spacing)
    except ValueError as e:
        raise VolumeError(str(e)) from None


def _check_array(a: np.ndarray, what: str) -> None:
    if a.size == 0:
        raise VolumeError(f"{what} is empty (shape {a.shape})")
    if a.dtype not in SUPPORTED_DTYPES:
        raise VolumeError(f"{what} has dtype {a.dtype}; supported: uint8, uint16 (12-bit data "
                          f"in 16 bits is fine), float32. Convert with .astype(...)")
    if a.dtype.kind == "f":
        bad = ~np.isfinite(a)
        if bad.any():
            raise VolumeError(f"{what} holds {int(bad.sum())} NaN or Inf values; "
                              f"replace them (numpy.nan_to_num) before rendering")


class Volume:
    """A stack of slices ``(z, y, x)`` with voxel spacing ``(z, y, x)`` in µm.

    A volume is either complete (``Volume(array, spacing)``) or grows slice by slice
    (``Volume.growing((ny, nx), nz_max, dtype, spacing)`` then :meth:`append`), as in
    acquisition.  A growing volume is framed on its whole capacity: views are centred on
    the box of ``nz_max`` slices, so the image does not move as slices arrive (a render
    covers the slices present so far).  Renderers keep device copies in step with :attr:`nz` and update only
    what changed.

    A single plane (a 2-D array or ``nz == 1``) is rendered as a slab one spacing thick:
    the plane is repeated once, which the trilinear fetch needs.

    Parameters
    ----------
    data : array_like
        uint8, uint16 or float32, 2-D ``(y, x)`` or 3-D ``(z, y, x)``; y and x at least 2.
    spacing : (float, float, float)
        Voxel size (z, y, x) in µm.
    z_offset : int
        Global index of the first slice, when this volume is one part of a larger one
        (MPI ranks); ``global_nz`` is then the whole volume's slice count.
    """

    def __init__(self, data, spacing: Sequence[float] = (1.0, 1.0, 1.0), *,
                 z_offset: int = 0, global_nz: int | None = None):
        a = np.asarray(data)
        if a.ndim == 2:
            a = a[None]
        if a.ndim != 3:
            raise VolumeError(f"volume must be a 2-D slice or a 3-D (z, y, x) stack, got "
                              f"{a.ndim}-D array of shape {a.shape}")
        _check_array(a, "volume")
        if a.shape[1] < 2 or a.shape[2] < 2:
            raise VolumeError(f"volume needs at least 2 voxels along y and x, got shape {a.shape}")
        self.spacing = check_spacing(spacing)
        self.single_plane = a.shape[0] == 1
        if self.single_plane:
            a = np.concatenate([a, a])
        self._data = np.ascontiguousarray(a)
        self.nz = a.shape[0]
        self.z_offset = int(z_offset)
        self._global_nz = global_nz
        self.lock = threading.RLock()
        self.version = 0
        self.generation = 0

    @classmethod
    def growing(cls, shape_yx, nz_max: int, dtype, spacing, *, z_offset: int = 0,
                global_nz: int | None = None) -> "Volume":
        """An empty volume of capacity ``nz_max`` slices, to be filled by :meth:`append`.

        ``z_offset`` / ``global_nz``: as for the constructor, for one rank's slab of a
        volume acquired online over MPI (:mod:`lscem.cluster.online`); views are then
        framed on the whole volume's ``global_nz`` slices (default ``z_offset + nz_max``).
        """
        ny, nx = (int(s) for s in shape_yx)
        if nz_max < 2:
            raise VolumeError(f"a growing volume needs room for at least 2 slices, got {nz_max}")
        probe = np.zeros((1, max(ny, 1), max(nx, 1)), dtype=dtype)
        _check_array(probe, "volume")
        if ny < 2 or nx < 2:
            raise VolumeError(f"slices need at least 2 voxels along y and x, got ({ny}, {nx})")
        v = cls.__new__(cls)
        v.spacing = check_spacing(spacing)
        v.single_plane = False
        v._data = np.zeros((nz_max, ny, nx), dtype=dtype)
        v.nz = 0
        v.z_offset = int(z_offset)
        if v.z_offset < 0:
            raise VolumeError(f"z_offset must be >= 0, got {z_offset}")
        # views are framed on the whole acquisition's box
        v._global_nz = int(global_nz) if global_nz is not None else v.z_offset + int(nz_max)
        v.lock = threading.RLock()
        v.version = 0
        v.generation = 0
        return v

    def append(self, slice_yx) -> int:
        """Append the next slice (copied); return its index."""
        s = np.asarray(slice_yx)
        with self.lock:
            want, form = self._slice_form()
            if s.shape != want:
                raise VolumeError(f"slice {self.nz} has shape {s.shape}, the volume's slices "
                                  f"are {want}{form}")
            if s.dtype != self._data.dtype:
                raise VolumeError(f"slice {self.nz} has dtype {s.dtype}, the volume's is "
                                  f"{self._data.dtype}")
            _check_array(s, f"slice {self.nz}")
            if self.nz >= self._data.shape[0]:
                raise VolumeError(f"volume is full ({self._data.shape[0]} slices)")
            self._data[self.nz] = self._stored(s)
            self.nz += 1
            self.version += 1
            return self.nz - 1

    def _slice_form(self) -> tuple[tuple, str]:
        """(shape, description) of the slices :meth:`append` takes."""
        return self._data.shape[1:], ""

    @staticmethod
    def _stored(s: np.ndarray) -> np.ndarray:
        """An appended slice as the buffer holds it."""
        return s

    def refill(self, slices, z_offset: int) -> None:
        """Replace the contents with ``slices`` (at most the capacity), now global slices
        ``z_offset ..``: a window that moves along a larger volume (the accumulator's
        device ring, :mod:`lscem.accumulate`).  Device copies start afresh
        (:attr:`generation` changes)."""
        s = np.asarray(slices)
        with self.lock:
            if s.ndim != self._data.ndim or s.shape[1:] != self._data.shape[1:] \
                    or s.dtype != self._data.dtype:
                raise VolumeError(f"refill takes {self._refill_form()} {self._data.dtype} "
                                  f"slices, got {s.shape} {s.dtype}")
            if not 1 <= s.shape[0] <= self._data.shape[0]:
                raise VolumeError(f"refill takes 1..{self._data.shape[0]} slices, got {s.shape[0]}")
            if z_offset < 0:
                raise VolumeError(f"z_offset must be >= 0, got {z_offset}")
            self._data[: s.shape[0]] = s
            self.nz = s.shape[0]
            self.z_offset = int(z_offset)
            self.version += 1
            self.generation += 1

    def _refill_form(self) -> str:
        return f"(n, {self._data.shape[1]}, {self._data.shape[2]})"

    @property
    def data(self) -> np.ndarray:
        """The slices acquired so far, (nz, ny, nx) (a view; do not write)."""
        return self._data[: self.nz]

    @property
    def capacity(self) -> int:
        return self._data.shape[0]

    @property
    def shape(self) -> tuple[int, int, int]:
        return (self.nz,) + self._data.shape[1:]

    @property
    def dtype(self) -> np.dtype:
        return self._data.dtype

    @property
    def global_nz(self) -> int:
        return self._global_nz if self._global_nz is not None else self.z_offset + self.nz

    @property
    def global_shape(self) -> tuple[int, int, int]:
        return (self.global_nz,) + self._data.shape[1:]

    @property
    def nbytes(self) -> int:
        return self.data.nbytes

    def __repr__(self) -> str:
        return (f"Volume(shape={self.shape}, dtype={self.dtype}, spacing={self.spacing}"
                + (f", z_offset={self.z_offset}, global_nz={self.global_nz}" if self.z_offset or self._global_nz else "")
                + ")")


class ChannelVolume(Volume):
    """A stack of 2..4 channels ``(c, z, y, x)`` with one voxel spacing, held
    channel-interleaved ``(z, y, x, c)``: the element a kernel built with ``CHANNELS = c``
    reads (kernels/include/channels.h), so the linear layout uploads it as it is and one
    fetch serves every channel.

    It is a :class:`Volume` in everything but the voxel: ``shape``, ``nz``, ``capacity``,
    ``z_offset``, ``global_shape``, growing and ring refills work as for one channel.
    :attr:`data` is the interleaved ``(nz, ny, nx, c)`` view; :meth:`channel_data` one
    channel's ``(nz, ny, nx)`` (a strided view); :meth:`append` takes one slice of every
    channel, ``(c, ny, nx)``; :meth:`refill` takes interleaved slices ``(n, ny, nx, c)``
    (what :attr:`data` slices give).

    Parameters
    ----------
    data : array_like (c, z, y, x), or (c, y, x) for one plane
        uint8, uint16 or float32; c in 1..4.
    spacing, z_offset, global_nz
        As :class:`Volume`.
    """

    MAX_CHANNELS = 4

    def __init__(self, data, spacing: Sequence[float] = (1.0, 1.0, 1.0), *,
                 z_offset: int = 0, global_nz: int | None = None):
        a = np.asarray(data)
        if a.ndim == 3:
            a = a[:, None]
        if a.ndim != 4:
            raise VolumeError(f"a channel volume is (c, z, y, x), got a {a.ndim}-D array of "
                              f"shape {a.shape}")
        self._check_channels(a.shape[0])
        super().__init__(a[0], spacing, z_offset=z_offset, global_nz=global_nz)
        _check_array(a, "volume")
        if a.shape[1] == 1:
            a = np.concatenate([a, a], axis=1)
        self._data = np.ascontiguousarray(np.moveaxis(a, 0, -1))

    @classmethod
    def _check_channels(cls, n: int) -> None:
        if not 1 <= int(n) <= cls.MAX_CHANNELS:
            raise VolumeError(f"a channel volume holds 1..{cls.MAX_CHANNELS} channels, got {n}")

    @classmethod
    def growing(cls, shape_yx, nz_max: int, dtype, spacing, *, channels: int = 2,
                z_offset: int = 0, global_nz: int | None = None) -> "ChannelVolume":
        """An empty channel volume of capacity ``nz_max`` slices of ``channels`` channels
        (as :meth:`Volume.growing`)."""
        cls._check_channels(channels)
        v = Volume.growing.__func__(cls, shape_yx, nz_max, dtype, spacing, z_offset=z_offset,
                                    global_nz=global_nz)
        v._data = np.zeros(v._data.shape + (int(channels),), dtype=v._data.dtype)
        return v

    def like(self, nz_max: int) -> "ChannelVolume":
        """An empty growing volume of this one's slices, channels and framing."""
        return ChannelVolume.growing(self.shape[1:], nz_max, self.dtype, self.spacing,
                                     channels=self.n_channels, global_nz=self.global_nz)

    @property
    def n_channels(self) -> int:
        return int(self._data.shape[3])

    @property
    def shape(self) -> tuple[int, int, int]:
        return (self.nz,) + self._data.shape[1:3]

    @property
    def global_shape(self) -> tuple[int, int, int]:
        return (self.global_nz,) + self._data.shape[1:3]

    def channel_data(self, c: int) -> np.ndarray:
        """Channel ``c``'s slices so far, ``(nz, ny, nx)`` (a strided view; do not write)."""
        return self._data[: self.nz, :, :, c]

    @property
    def channels_data(self) -> np.ndarray:
        """``(c, nz, ny, nx)`` (a view; do not write)."""
        return np.moveaxis(self._data[: self.nz], -1, 0)

    def _slice_form(self) -> tuple[tuple, str]:
        """:meth:`Volume.append` of a ChannelVolume takes the next slice of every channel,
        ``(c, ny, nx)`` (copied, interleaved)."""
        return (self.n_channels,) + self._data.shape[1:3], " (c, y, x)"

    @staticmethod
    def _stored(s: np.ndarray) -> np.ndarray:
        return np.moveaxis(s, 0, -1)

    def _refill_form(self) -> str:
        """:meth:`Volume.refill` of a ChannelVolume takes interleaved slices (n, ny, nx, c)."""
        return f"(n,) + {self._data.shape[1:]} interleaved"

    def __repr__(self) -> str:
        return (f"ChannelVolume(channels={self.n_channels}, shape={self.shape}, "
                f"dtype={self.dtype}, spacing={self.spacing})")
