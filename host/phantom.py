"""Procedural phantoms: an LSCEM-like epithelium volume and geometric test shapes.

The main entry point, :func:`phantom`, builds a deterministic volume that looks
like laser-scanning confocal endomicroscopy of oral mucosa: stratified
squamous epithelium made of polygonal cells with bright membranes and bright
nuclei, cells that grow larger and flatter with depth, intensity that
attenuates with depth, and shot noise.  :func:`phantom_slice` gives one slice
of the same volume on its own (bit-identical to ``phantom(...)[k]``), so an
acquisition emulator can replay slices one at a time without building the
whole stack.

Volumes are indexed ``(z, y, x)``; ``z`` is depth, slice 0 is the tissue
surface, and spacings are ``(z, y, x)`` tuples in micrometres.

Model
-----
Cell centres are laid out layer by layer (a jittered square lattice per
layer).  The lateral cell size ``s(d)`` and the layer thickness ``t(d)`` grow
with depth ``d`` while the aspect ``t/s`` shrinks, so cells get larger and
flatter.  For a slice at depth ``d`` the cells are the 3-D Voronoi cells of the
nearby centres in coordinates scaled by ``s(d)`` laterally and ``t(d)``
axially.  The nearest and second-nearest centre of every pixel are found
with :class:`scipy.spatial.cKDTree` on a coarse grid (about 2 um); at full
resolution the exact distance to the bisecting plane of that pair gives the
membrane (thin bright sheet where nearest and second-nearest distances are
equal) and the exact distance to the nearest centre gives the nucleus (an
ellipsoidal blob).  Expected photon counts are attenuated with
``exp(-d / L)`` and drawn with shot noise from a :class:`numpy.random.Generator`
seeded by ``(seed, slice index)``.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["PHANTOM_SPACING", "PHANTOM_SHAPE", "phantom", "phantom_slice", "sphere"]

#: Default voxel spacing of :func:`phantom`, (z, y, x) in micrometres.
PHANTOM_SPACING: tuple[float, float, float] = (3.0, 0.5, 0.5)
#: Default shape of :func:`phantom`, (z, y, x) in voxels.
PHANTOM_SHAPE: tuple[int, int, int] = (40, 1024, 1024)

# --- model parameters (micrometres unless stated) ---------------------------
_CELL_SIZE_SURFACE = 11.0  # lateral cell spacing at the surface
_CELL_SIZE_DEEP = 30.0  # lateral cell spacing reached deep down
_CELL_SIZE_SCALE = 70.0  # depth scale of the growth
_ASPECT_SURFACE = 0.85  # layer thickness / lateral size at the surface
_ASPECT_DEEP = 0.35  # ... and deep down (flatter)
_ATTENUATION_LENGTH = 90.0  # exp(-d / L) signal attenuation
_MEMBRANE_SIGMA = 0.55  # Gaussian half-width of a membrane
_NUCLEUS_XY = 0.2  # nucleus radius / lateral cell size
_NUCLEUS_Z = 0.3  # nucleus half-height / layer thickness
_COARSE_UM = 2.5  # grid step of the nearest-neighbour search
_PEAK_PHOTONS = 300.0  # expected photons of a bright surface membrane
_FULL_SCALE_FRACTION = 0.7  # that many photons map to 70 % of full scale
_POISSON_EXACT_BELOW = 12.0  # exact Poisson below, normal approximation above
_DARK_LEVEL = 0.03  # background (out-of-cell) signal
_MAX_CELLS = 20_000_000  # refuse absurd fields of view (memory)


@dataclass(frozen=True)
class _Cells:
    """Cell centres and per-cell properties of one phantom."""

    centres: np.ndarray  # (n, 3) float64, (z, y, x) in um
    cytoplasm: np.ndarray  # (n,) float32 relative brightness of the cell body
    nucleus: np.ndarray  # (n,) float32 relative brightness of the nucleus
    membrane: np.ndarray  # (n,) float32 relative brightness of the membrane
    z_sorted: np.ndarray  # (n,) centre depths, ascending (for band selection)


def _cell_size(depth: float | np.ndarray) -> float | np.ndarray:
    """Lateral cell size (um) at a depth (um)."""
    g = 1.0 - np.exp(-np.maximum(depth, 0.0) / _CELL_SIZE_SCALE)
    return _CELL_SIZE_SURFACE + (_CELL_SIZE_DEEP - _CELL_SIZE_SURFACE) * g


def _layer_thickness(depth: float | np.ndarray) -> float | np.ndarray:
    """Layer thickness (um) at a depth (um): cells flatten with depth."""
    g = 1.0 - np.exp(-np.maximum(depth, 0.0) / _CELL_SIZE_SCALE)
    aspect = _ASPECT_SURFACE + (_ASPECT_DEEP - _ASPECT_SURFACE) * g
    return _cell_size(depth) * aspect


def _check_shape_spacing(shape, spacing) -> tuple[tuple[int, int, int], tuple[float, float, float]]:
    try:
        shape = tuple(int(n) for n in shape)
    except (TypeError, ValueError):
        raise ValueError(f"shape must be three positive integers (z, y, x), got {shape!r}") from None
    if len(shape) != 3 or min(shape) < 1:
        raise ValueError(f"shape must be three positive integers (z, y, x), got {shape!r}")
    try:
        spacing = tuple(float(s) for s in spacing)
    except (TypeError, ValueError):
        raise ValueError(f"spacing must be three positive numbers (z, y, x) in um, got {spacing!r}") from None
    if len(spacing) != 3 or not all(math.isfinite(s) and s > 0 for s in spacing):
        raise ValueError(f"spacing must be three positive numbers (z, y, x) in um, got {spacing!r}")
    return shape, spacing  # type: ignore[return-value]


@functools.lru_cache(maxsize=8)
def _cells(shape: tuple[int, int, int], spacing: tuple[float, float, float], seed: int) -> _Cells:
    """Lay out the cell centres of a phantom (deterministic, cached)."""
    nz, ny, nx = shape
    dz, dy, dx = spacing
    depth_max = (nz - 1) * dz
    height, width = ny * dy, nx * dx
    rng = np.random.default_rng([int(seed), 0x5EED])
    layers = []
    total = 0
    top = -0.5 * _layer_thickness(0.0)  # first layer straddles the surface
    while True:
        t = float(_layer_thickness(max(top, 0.0)))
        if top - t > depth_max + 2.0 * float(_layer_thickness(depth_max)):
            break
        s = float(_cell_size(max(top + 0.5 * t, 0.0)))
        margin = 1.5 * s
        gy = np.arange(-margin, height + margin, s)
        gx = np.arange(-margin, width + margin, s)
        yy, xx = np.meshgrid(gy, gx, indexing="ij")
        # shift every other row by half a cell: a hexagon-like packing
        xx = xx + 0.5 * s * (np.arange(gy.size)[:, None] % 2)
        n = yy.size
        total += n
        if total > _MAX_CELLS:
            raise ValueError(
                f"phantom field of view {depth_max:.0f} x {height:.0f} x {width:.0f} um "
                f"needs more than {_MAX_CELLS} cells; use a smaller shape or spacing"
            )
        jitter = rng.uniform(-0.33, 0.33, size=(n, 3))
        zc = top + 0.5 * t + jitter[:, 0] * t * 0.8
        yc = yy.ravel() + jitter[:, 1] * s
        xc = xx.ravel() + jitter[:, 2] * s
        layers.append(np.stack([zc, yc, xc], axis=1))
        top += t
    centres = np.concatenate(layers)
    order = np.argsort(centres[:, 0], kind="stable")
    centres = centres[order]
    n = centres.shape[0]
    cytoplasm = rng.uniform(0.10, 0.28, size=n).astype(np.float32)
    nucleus = (rng.uniform(0.55, 1.0, size=n) * (rng.random(n) > 0.12)).astype(np.float32)
    membrane = rng.uniform(0.7, 1.0, size=n).astype(np.float32)
    arrays = (centres, cytoplasm, nucleus, membrane, centres[:, 0].copy())
    for arr in arrays:  # shared through the cache: never modify
        arr.setflags(write=False)
    return _Cells(*arrays)


def _expected_photons(k: int, shape, spacing, cells: _Cells) -> np.ndarray:
    """Noise-free expected photon count of slice ``k``.

    Returns a float32 array padded to whole coarse blocks (crop with
    ``[:ny, :nx]``).  Per coarse block everything is reduced to a few
    coefficients; full-resolution arrays come from broadcasting those against
    the in-block pixel offsets, so no full-size gathers are needed.
    """
    nz, ny, nx = shape
    dz, dy, dx = spacing
    depth = k * dz
    s = float(_cell_size(depth))
    t = float(_layer_thickness(depth))

    # cell centres near this slice, in scaled coordinates (z - depth) / t, y / s, x / s
    lo = int(np.searchsorted(cells.z_sorted, depth - 1.8 * t, side="left"))
    hi = int(np.searchsorted(cells.z_sorted, depth + 1.8 * t, side="right"))
    cn = (cells.centres[lo:hi] - np.array([depth, 0.0, 0.0])) / np.array([t, s, s])

    # nearest / second-nearest centre at the centre of each coarse block
    step = max(1, int(round(_COARSE_UM / min(dy, dx))))
    by, bx = -(-ny // step), -(-nx // step)  # number of blocks (ceil)
    y0 = np.arange(by) * (step * dy / s)  # block origins, scaled units
    x0 = np.arange(bx) * (step * dx / s)
    qy = y0 + 0.5 * (step - 1) * dy / s
    qx = x0 + 0.5 * (step - 1) * dx / s
    qyy, qxx = np.meshgrid(qy, qx, indexing="ij")
    q = np.stack([np.zeros(qyy.size), qyy.ravel(), qxx.ravel()], axis=1)
    _, nn = cKDTree(cn).query(q, k=2, workers=-1)
    ia = nn[:, 0].reshape(by, bx)
    ib = nn[:, 1].reshape(by, bx)
    a, b = cn[ia], cn[ib]  # (by, bx, 3)

    # membrane: signed physical distance to the bisector of a and b (> 0 on a's side),
    # linear in the pixel position: h = h0 + cu * u + cv * v for in-block offsets u, v
    n = b - a
    m = 0.5 * (a + b)
    inv_norm = 1.0 / np.sqrt((n[..., 0] / t) ** 2 + (n[..., 1] / s) ** 2 + (n[..., 2] / s) ** 2)
    y0b, x0b = y0[:, None], x0[None, :]
    h0 = (m[..., 0] * n[..., 0] + (m[..., 1] - y0b) * n[..., 1] + (m[..., 2] - x0b) * n[..., 2]) * inv_norm
    cu = -n[..., 1] * inv_norm * (dy / s)
    cv = -n[..., 2] * inv_norm * (dx / s)
    f32 = np.float32
    u = np.arange(step, dtype=f32)[None, :, None]  # in-block row offset, (1, step, 1)
    v = np.tile(np.arange(step, dtype=f32), bx)[None, :]  # in-block column offset, (1, W)

    def wide(c: np.ndarray) -> np.ndarray:
        """Per-block (by, bx) values repeated along x: (by, 1, bx * step) float32."""
        return np.repeat(c.astype(f32), step, axis=1)[:, None, :]

    sig = 1.0 / _MEMBRANE_SIGMA
    hrow = wide(h0 * sig)[:, 0, :] + wide(cv * sig)[:, 0, :] * v  # (by, W)
    h = hrow[:, None, :] + wide(cu * sig) * u  # (by, step, W): distance / sigma
    del hrow

    # per-block amplitudes, already attenuated and in photons
    gain = _PEAK_PHOTONS * math.exp(-depth / _ATTENUATION_LENGTH)
    ga, gb = ia + lo, ib + lo
    out = np.where(h >= 0, wide(cells.cytoplasm[ga] * gain), wide(cells.cytoplasm[gb] * gain))
    out += f32(_DARK_LEVEL * gain)
    np.multiply(h, h, out=h)
    h *= f32(-0.5)
    np.exp(h, out=h)
    h *= wide(0.5 * (cells.membrane[ga] + cells.membrane[gb]) * gain)
    out += h
    del h

    # nucleus of the nearest cell: ellipsoidal flat-topped blob
    ey = (a[..., 1] - y0b) / _NUCLEUS_XY
    ex = (a[..., 2] - x0b) / _NUCLEUS_XY
    ez = (a[..., 0] / _NUCLEUS_Z) ** 2
    rrow = (wide(ex)[:, 0, :] - v * f32(dx / s / _NUCLEUS_XY)) ** 2 + wide(ez)[:, 0, :]  # (by, W)
    r2 = (wide(ey) - u * f32(dy / s / _NUCLEUS_XY)) ** 2  # (by, step, W)
    r2 += rrow[:, None, :]
    del rrow
    np.multiply(r2, r2, out=r2)
    r2 *= f32(-0.5)
    np.exp(r2, out=r2)
    r2 *= wide(cells.nucleus[ga] * (0.75 * gain))
    out += r2
    return out.reshape(by * step, bx * step)


def _noisy_photons(lam: np.ndarray, seed: int, k: int) -> np.ndarray:
    """Shot noise around the expected photon counts ``lam`` (modified in place)."""
    rng = np.random.default_rng([int(seed), 0xC0FFEE, int(k)])
    noise = rng.standard_normal(lam.shape, dtype=np.float32)
    low = lam < _POISSON_EXACT_BELOW
    exact = rng.poisson(lam[low]).astype(np.float32) if low.any() else None
    # normal approximation of Poisson where the mean is large enough
    noise *= np.sqrt(lam)
    noise += lam
    if exact is not None:
        noise[low] = exact
    np.maximum(noise, 0, out=noise)
    return noise


def _check_dtype_bits(dtype, bits: int) -> tuple[np.dtype, int]:
    dtype = np.dtype(dtype)
    if dtype not in (np.dtype(np.uint16), np.dtype(np.uint8), np.dtype(np.float32)):
        raise ValueError(f"dtype must be uint16, uint8 or float32, got {dtype}")
    bits = int(bits)
    if not 1 <= bits <= 16:
        raise ValueError(f"bits must be in 1..16, got {bits}")
    return dtype, bits


def _render_slice(k: int, shape, spacing, seed: int, dtype: np.dtype, bits: int) -> np.ndarray:
    cells = _cells(shape, spacing, int(seed))
    photons = _noisy_photons(_expected_photons(k, shape, spacing, cells), seed, k)
    full = np.float32(2**bits - 1)
    # photons -> detector counts in 0..full (a bright surface membrane sits near 70 %)
    photons *= np.float32(_FULL_SCALE_FRACTION * float(full) / _PEAK_PHOTONS)
    np.rint(photons, out=photons)
    np.minimum(photons, full, out=photons)
    counts = photons[: shape[1], : shape[2]]
    if dtype == np.uint16:
        return counts.astype(np.uint16)
    if dtype == np.uint8:
        counts *= np.float32(255.0) / full
        return np.rint(counts).astype(np.uint8)
    counts /= full
    return counts.astype(np.float32)  # contiguous copy of the crop


def phantom_slice(
    k: int,
    shape: tuple[int, int, int] = PHANTOM_SHAPE,
    *,
    seed: int = 0,
    dtype=np.uint16,
    bits: int = 12,
    spacing: tuple[float, float, float] = PHANTOM_SPACING,
) -> np.ndarray:
    """Return slice ``k`` of :func:`phantom` on its own.

    Parameters
    ----------
    k : int
        Slice index, ``0 <= k < shape[0]`` (negative indices count from the end).
    shape, seed, dtype, bits, spacing
        As for :func:`phantom`; the result equals ``phantom(shape, ...)[k]``
        bit for bit.

    Returns
    -------
    numpy.ndarray
        2-D array ``(y, x)`` of the requested dtype.

    Raises
    ------
    IndexError
        If ``k`` is outside the volume.
    ValueError
        If shape, spacing, dtype or bits are invalid.
    """
    shape, spacing = _check_shape_spacing(shape, spacing)
    dtype, bits = _check_dtype_bits(dtype, bits)
    nz = shape[0]
    k = int(k)
    if k < 0:
        k += nz
    if not 0 <= k < nz:
        raise IndexError(f"slice index {k} out of range for {nz} slices")
    return _render_slice(k, shape, spacing, int(seed), dtype, bits)


def phantom(
    shape: tuple[int, int, int] = PHANTOM_SHAPE,
    *,
    seed: int = 0,
    dtype=np.uint16,
    bits: int = 12,
    spacing: tuple[float, float, float] = PHANTOM_SPACING,
) -> np.ndarray:
    """Build a deterministic LSCEM-like volume of oral mucosa epithelium.

    Parameters
    ----------
    shape : tuple of int, optional
        Volume shape ``(z, y, x)`` in voxels; default ``(40, 1024, 1024)``.
    seed : int, optional
        Seed of the cell layout and of the noise.  The same seed, shape,
        spacing, dtype and bits give the same volume on every run.
    dtype : {numpy.uint16, numpy.uint8, numpy.float32}, optional
        Output type.  ``uint16`` holds detector counts in ``0 .. 2**bits - 1``
        (``0 .. 4095`` for the default 12 bits); ``uint8`` is the same scaled
        to ``0 .. 255``; ``float32`` is scaled to ``0 .. 1``.
    bits : int, optional
        Detector bit depth (1..16), default 12.
    spacing : tuple of float, optional
        Voxel spacing ``(z, y, x)`` in micrometres, default
        :data:`PHANTOM_SPACING` ``(3.0, 0.5, 0.5)``.  Cell sizes and
        attenuation are defined in micrometres, so the spacing sets the field
        of view and depth range.

    Returns
    -------
    numpy.ndarray
        Array of shape ``shape`` and the requested dtype; slice 0 is the
        tissue surface.

    Raises
    ------
    ValueError
        If shape, spacing, dtype or bits are invalid.

    Notes
    -----
    The volume is built slice by slice (see :func:`phantom_slice`), so the
    working memory beyond the output is a few full-size float32 slices.
    """
    shape, spacing = _check_shape_spacing(shape, spacing)
    dtype, bits = _check_dtype_bits(dtype, bits)
    out = np.empty(shape, dtype=dtype)
    for k in range(shape[0]):
        out[k] = _render_slice(k, shape, spacing, int(seed), dtype, bits)
    return out


def sphere(
    shape: tuple[int, int, int],
    spacing: tuple[float, float, float],
    radius_um: float,
    center_um: tuple[float, float, float] | None = None,
    dtype=np.float32,
) -> np.ndarray:
    """Return a solid ball: 1 inside ``radius_um``, 0 outside.

    Parameters
    ----------
    shape : tuple of int
        Volume shape ``(z, y, x)``.
    spacing : tuple of float
        Voxel spacing ``(z, y, x)`` in micrometres; anisotropic spacing is
        respected, so the ball is round in physical space.
    radius_um : float
        Radius in micrometres (> 0).
    center_um : tuple of float, optional
        Centre ``(z, y, x)`` in micrometres, measured from the centre of voxel
        ``(0, 0, 0)``.  Default: the centre of the volume,
        ``((n - 1) / 2 * spacing)`` per axis.
    dtype : data-type, optional
        Output type, default float32.

    Returns
    -------
    numpy.ndarray
        Array of ``shape``: 1 where the voxel centre lies within the radius.

    Raises
    ------
    ValueError
        If shape, spacing, radius or centre are invalid.
    """
    shape, spacing = _check_shape_spacing(shape, spacing)
    radius_um = float(radius_um)
    if not (math.isfinite(radius_um) and radius_um > 0):
        raise ValueError(f"radius_um must be a positive number, got {radius_um!r}")
    if center_um is None:
        center = [(n - 1) / 2.0 * d for n, d in zip(shape, spacing)]
    else:
        center = [float(c) for c in center_um]
        if len(center) != 3 or not all(math.isfinite(c) for c in center):
            raise ValueError(f"center_um must be three finite numbers (z, y, x), got {center_um!r}")
    z, y, x = (
        (np.arange(n, dtype=np.float64) * d - c) ** 2 for n, d, c in zip(shape, spacing, center)
    )
    yx = y[:, None] + x[None, :]
    r2 = radius_um**2
    out = np.empty(shape, dtype=dtype)
    for k in range(shape[0]):  # slice by slice: bounded memory
        out[k] = (z[k] + yx) <= r2
    return out
