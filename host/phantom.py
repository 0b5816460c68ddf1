"""Procedural phantoms: an LSCEM-like oral mucosa volume and geometric test shapes.

The main entry point, :func:`phantom`, builds a deterministic volume that looks
like laser-scanning confocal endomicroscopy (LSCEM, reflectance) of oral
mucosa, from the surface (slice 0) down:

1. superficial layer: large, flat squamous cells with bright thin membranes,
   small dim (pyknotic) nuclei and a low cell density;
2. spinous layer: polygonal cells that get smaller and denser with depth, with
   more visible nuclei;
3. basal layer: one to two rows of small, densely packed cells with large
   bright nuclei sitting on
4. the basement membrane (BM), a height field: a mean depth plus dome-shaped
   connective-tissue papillae between rete ridges, so one en-face slice cuts
   rings of basal cells around papillae;
5. lamina propria below the BM (and inside the papillae): few cells, wavy
   bright collagen/elastic fibres and capillary loops inside the papillae;
6. imaging: attenuation ``exp(-d / L)``, multiplicative unit-mean speckle,
   shot noise and a dark level.

The epithelium is compressed so that the default 40 slices x 3 um (117 um)
cross every layer; real oral epithelium is several times thicker (see
``docs/phantom.md`` and :data:`PHANTOM_VERSION`).

:func:`phantom_slice` gives one slice of the same volume on its own
(bit-identical to ``phantom(...)[k]``), so an acquisition emulator can replay
slices one at a time without building the whole stack: everything random is
either per-volume state (cell centres, papillae; cached) or drawn per slice
from a generator seeded by ``(seed, purpose, slice index)``.

Volumes are indexed ``(z, y, x)``; ``z`` is depth, slice 0 is the tissue
surface, and spacings are ``(z, y, x)`` tuples in micrometres.

Model
-----
Epithelial cells are the 3-D Voronoi cells of a point set whose lateral and
axial spacing depend on the stratum at each point (jittered lattices per
stratum, each point kept only where its own stratum applies), so cell size
changes with depth and around papillae.  The stratum of a point is chosen
from its height ``h`` above the local BM and its depth ``d``.  Per coarse
block (about 2 um) the nearest and second-nearest cell centre are found with
:class:`scipy.spatial.cKDTree`; at full resolution the exact distance to their
bisecting plane gives the membrane and the distance to the nearest centre the
nucleus.  The BM height, the collagen fibres (zero sets of band-limited random
fields, smooth in depth) and the fibroblast nuclei use the same per-block
linear / quadratic expansions, so no full-size gathers are needed.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["PHANTOM_SPACING", "PHANTOM_SHAPE", "PHANTOM_VERSION", "phantom", "phantom_slice",
           "sphere"]

#: Version of the phantom model: changes whenever the same arguments give other data.
#: 1: cells growing with depth (until 2026-12); 2: stratified oral mucosa with papillae.
PHANTOM_VERSION: int = 2
#: Default voxel spacing of :func:`phantom`, (z, y, x) in micrometres.
PHANTOM_SPACING: tuple[float, float, float] = (3.0, 0.5, 0.5)
#: Default shape of :func:`phantom`, (z, y, x) in voxels.
PHANTOM_SHAPE: tuple[int, int, int] = (40, 1024, 1024)

# --- model parameters -----------------------------------------------------------------
# Lengths in micrometres, brightness relative to _PEAK_PHOTONS before attenuation.
# Layer structure and cell sizes: Squier & Kremer 2001, "Biology of oral mucosa and
# esophagus", J Natl Cancer Inst Monogr 29:7-15 (stratified squamous epithelium:
# basal, prickle/spinous, intermediate/superficial layers; cells flatten and enlarge
# towards the surface) and usual oral histology.  DEPTHS ARE COMPRESSED: real oral
# epithelium is ~200-500 um thick depending on the site; here the whole epithelium
# including papillae fits in ~100 um so that 40 slices x 3 um cross every layer.
# Brightnesses are chosen for the display (reflectance LSCEM/RCM appearance: bright
# membranes and keratinised superficial cells, bright basal nuclei, very bright
# collagen), not measured.

# strata (compressed depths)
_SUPERFICIAL_DEPTH = 24.0  # superficial layer: 0 .. 24 um below the surface (compressed)
_BASAL_HEIGHT = 15.0  # basal layer: 0 .. 15 um above the local BM (~2 rows of cells)
# superficial cells: large flat squames, ~40-60 um across and a few um thick (usual oral
# histology figures; flattening towards the surface: Squier & Kremer 2001)
_SUP_SIZE = 50.0  # lateral spacing of cell centres
_SUP_THICK = 4.5  # axial spacing (flat cells)
# spinous cells: ~25 um shrinking to ~12 um towards the basal layer (usual histology figures)
_SPIN_SIZE_TOP = 25.0
_SPIN_SIZE_BOTTOM = 12.0
_SPIN_BANDS = 4  # discrete size bands between top and bottom (model choice)
_SPIN_ASPECT = 0.75  # axial / lateral spacing (slightly flattened polyhedra; chosen)
# basal cells: small (~8-10 um), cuboidal, large nuclei (high N/C ratio; Squier & Kremer 2001
# for the basal layer, sizes usual histology figures)
_BASAL_SIZE = 9.0
_BASAL_THICK = 7.5
# nuclei: (radius across, half-height) in um, brightness (sizes typical, brightness chosen)
_SUP_NUCLEUS = (1.8, 1.5, 0.22)  # small, dim, pyknotic
_SPIN_NUCLEUS = (3.0, 2.5, 0.50)  # ~6 um nuclei
_BASAL_NUCLEUS = (3.3, 3.0, 0.80)  # ~6.5 um nuclei in ~9 um cells, bright
# membranes and cytoplasm (relative brightness, chosen for the display)
_SUP_MEMBRANE = 0.55
_SPIN_MEMBRANE = 0.40
_BASAL_MEMBRANE = 0.30
_SUP_CYTOPLASM = 0.22  # keratin-rich squames scatter more than deeper cytoplasm
_SPIN_CYTOPLASM = 0.11
_BASAL_CYTOPLASM = 0.08
_MEMBRANE_SIGMA = 0.5  # Gaussian half-width of a membrane (~1 um, LSCEM resolution)
_JITTER = 0.33  # cell centre jitter, fraction of the lattice spacing (chosen)
# basement membrane: rete ridges at _RIDGE_DEPTH, domed papillae rising above them
_RIDGE_DEPTH = 92.0  # depth of the ridge floors (compressed; real epithelium ~200-500 um)
_RIDGE_WAVE = 4.0  # amplitude of a smooth undulation of the ridge floor (chosen)
_PAPILLA_SPACING = 100.0  # papilla centre spacing (chosen: ~25 papillae in the 512 um field)
_PAPILLA_RADIUS = (24.0, 34.0)  # dome radius range at its base (chosen)
_PAPILLA_HEIGHT = (32.0, 48.0)  # dome height above the ridge floor (compressed, chosen)
_BM_BRIGHTNESS = 0.45  # BM seen where the slice cuts it obliquely (chosen)
_BM_SIGMA = 1.2  # vertical half-width of the BM sheet (chosen)
# lamina propria (chosen for the display; collagen is the brightest scatterer in RCM)
_LP_BACKGROUND = 0.05  # ground substance
_FIBRE_BRIGHTNESS = 1.6
_FIBRE_WIDTH = 0.55  # Gaussian half-width of a fibre
_FIBRE_ALONG = 20.0  # correlation length along the fibre direction (waviness)
_FIBRE_ACROSS = 2.5  # ... across (sets the fibre spacing, ~8 um)
_FIBRE_TWIST = math.radians(0.5)  # the fibre directions turn by 0.5 degree per um of depth
_FIBRE_DZ = 7.0  # depth step of the fields' B-spline nodes (consecutive slices correlated)
_FIBRE_BUNDLES = 30.0  # correlation length of the fibre density modulation
_FIBRE_SEGMENT = 10.0  # correlation length of the on/off field that cuts fibres into segments
_LP_CELL_SIZE = 24.0  # fibroblast / inflammatory cell lattice (sparse; 60 % kept; chosen)
_LP_CELL_THICK = 12.0
_LP_NUCLEUS = (4.0, 1.5, 2.0, 0.60)  # long and short radius, half-height, brightness
_CAPILLARY_RADIUS = 2.5  # capillary lumen radius (capillaries are ~5-10 um across)
_CAPILLARY_OFFSET = 5.0  # loop: ascending and descending limb, +-offset from the axis (chosen)
_CAPILLARY_WALL = 0.7  # Gaussian half-width of the wall (chosen)
_CAPILLARY_BRIGHTNESS = 0.8
# imaging
_ATTENUATION_LENGTH = 110.0  # exp(-d / L); chosen for the display (x0.35 at 117 um)
_SPECKLE_SHAPE = 8.0  # gamma shape k: unit mean, std 1/sqrt(k) = 0.35 (chosen)
_SPECKLE_GRAIN = 1.0  # speckle grain (um), about the lateral resolution of LSCEM
_DARK_PHOTONS = 4.0  # detector dark level (expected photons, not attenuated; chosen)
_COARSE_UM = 2.0  # block edge of the per-block expansions and neighbour search (speed)
_PEAK_PHOTONS = 300.0  # expected photons of relative brightness 1 at the surface (v1 value)
_FULL_SCALE_FRACTION = 0.7  # that many photons map to 70 % of full scale
_POISSON_EXACT_BELOW = 12.0  # exact Poisson below, normal approximation above
_MAX_CELLS = 20_000_000  # refuse absurd fields of view (memory)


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


@dataclass(frozen=True)
class _Grid:
    """The coarse block grid of a slice: ``by x bx`` blocks of ``step x step`` pixels."""

    step: int
    by: int
    bx: int
    y0: np.ndarray  # (by,) block origin rows, um
    x0: np.ndarray  # (bx,) block origin columns, um
    dy: float
    dx: float


@dataclass(frozen=True)
class _State:
    """Per-volume state of one phantom (deterministic, cached; never modified)."""

    seed: int
    grid: _Grid
    # epithelial cells: centres (z, y, x) um and per-cell properties
    epi: np.ndarray
    epi_tree: cKDTree | None
    epi_props: np.ndarray  # (n, 5) float32: cytoplasm, membrane, nucleus, n_radius, n_half_height
    # lamina propria cells
    lp: np.ndarray
    lp_tree: cKDTree | None
    lp_props: np.ndarray  # (m, 4) float32: brightness, y radius, x radius, half-height
    # basement membrane depth per block: value at the block origin and slopes (um / um)
    bm0: np.ndarray
    bm_gy: np.ndarray
    bm_gx: np.ndarray
    bm_min: float
    bm_max: float
    papillae: np.ndarray  # (p, 5): y, x, radius, height, limb angle
    fibre_angles: tuple[float, float]  # directions of the two fibre families at the surface (rad)


def _grid(shape, spacing) -> _Grid:
    _, ny, nx = shape
    _, dy, dx = spacing
    step = max(1, int(round(_COARSE_UM / min(dy, dx))))
    by, bx = -(-ny // step), -(-nx // step)
    return _Grid(step, by, bx, np.arange(by) * (step * dy), np.arange(bx) * (step * dx), dy, dx)


def _lattice(rng, lo: float, hi: float, size: float, thick: float, height: float, width: float):
    """Jittered hexagon-like lattice of points (z, y, x) in ``lo <= z < hi`` over the field."""
    margin = 1.5 * size
    gz = np.arange(lo, hi, thick)
    gy = np.arange(-margin, height + margin, size * 0.866)
    gx = np.arange(-margin, width + margin, size)
    zz, yy, xx = np.meshgrid(gz, gy, gx, indexing="ij")
    xx = xx + 0.5 * size * ((np.arange(gy.size)[None, :, None] + np.arange(gz.size)[:, None, None]) % 2)
    n = zz.size
    j = rng.uniform(-_JITTER, _JITTER, size=(n, 3))
    return np.stack([zz.ravel() + j[:, 0] * thick, yy.ravel() + j[:, 1] * size,
                     xx.ravel() + j[:, 2] * size], axis=1)


def _lattice_count(lo, hi, size, thick, height, width) -> int:
    margin = 1.5 * size
    return (max(0, math.ceil((hi - lo) / thick)) * math.ceil((height + 2 * margin) / (size * 0.866))
            * math.ceil((width + 2 * margin) / size))


def _papillae(rng, height: float, width: float) -> np.ndarray:
    """Dome papillae on a jittered hexagonal lattice: (p, 5) y, x, radius, height, angle."""
    s = _PAPILLA_SPACING
    margin = s + _PAPILLA_RADIUS[1]
    gy = np.arange(-margin, height + margin, s * 0.866)
    gx = np.arange(-margin, width + margin, s)
    yy, xx = np.meshgrid(gy, gx, indexing="ij")
    xx = xx + 0.5 * s * (np.arange(gy.size)[:, None] % 2)
    n = yy.size
    j = rng.uniform(-0.15, 0.15, size=(n, 2)) * s
    r = rng.uniform(*_PAPILLA_RADIUS, size=n)
    h = rng.uniform(*_PAPILLA_HEIGHT, size=n)
    a = rng.uniform(0, math.pi, size=n)
    return np.stack([yy.ravel() + j[:, 0], xx.ravel() + j[:, 1], r, h, a], axis=1)


def _bm_depth(y: np.ndarray, x: np.ndarray, pap: np.ndarray, tree: cKDTree, wave: np.ndarray) -> np.ndarray:
    """Basement membrane depth (um) at lateral positions (um): ridge floor minus domes."""
    y = np.asarray(y, dtype=np.float64).ravel()
    x = np.asarray(x, dtype=np.float64).ravel()
    base = np.full(y.shape, _RIDGE_DEPTH)
    for ky, kx, ph, amp in wave:  # smooth undulation of the ridge floor
        base += amp * np.cos(ky * y + kx * x + ph)
    k = min(3, pap.shape[0])
    dist, idx = tree.query(np.stack([y, x], axis=1), k=k)
    dist, idx = dist.reshape(y.size, k), idx.reshape(y.size, k)
    u2 = (dist / pap[idx, 2]) ** 2
    dome = pap[idx, 3] * np.clip(1.0 - u2, 0.0, None) ** 2
    return base - dome.max(axis=1)


@functools.lru_cache(maxsize=8)
def _state(shape: tuple[int, int, int], spacing: tuple[float, float, float], seed: int) -> _State:
    """Lay out cells, papillae and the basement membrane of a phantom (deterministic, cached)."""
    nz, ny, nx = shape
    dz, dy, dx = spacing
    depth_max = (nz - 1) * dz
    height, width = ny * dy, nx * dx
    g = _grid(shape, spacing)
    rng = np.random.default_rng([int(seed), 0x5EED, PHANTOM_VERSION])

    # memory guard first, on bounds of the BM depth (before anything field-sized is made)
    lo_bm = _RIDGE_DEPTH - _RIDGE_WAVE - _PAPILLA_HEIGHT[1] - 1.0
    hi_bm = _RIDGE_DEPTH + _RIDGE_WAVE + 1.0
    zlim = depth_max + 2 * _SPIN_SIZE_TOP
    total = _lattice_count(lo_bm - _LP_CELL_THICK, depth_max + 2 * _LP_CELL_THICK, _LP_CELL_SIZE,
                           _LP_CELL_THICK, height, width)
    total += _lattice_count(-0.5 * _SUP_THICK, _SUPERFICIAL_DEPTH + _SUP_THICK, _SUP_SIZE,
                            _SUP_THICK, height, width)
    for s in np.linspace(_SPIN_SIZE_TOP, _SPIN_SIZE_BOTTOM, _SPIN_BANDS):
        total += _lattice_count(_SUPERFICIAL_DEPTH - s, min(zlim, hi_bm), s, s * _SPIN_ASPECT, height, width)
    total += _lattice_count(lo_bm - _BASAL_HEIGHT - _BASAL_THICK, min(zlim, hi_bm + _BASAL_THICK),
                            _BASAL_SIZE, _BASAL_THICK, height, width)
    total += g.by * g.bx // 16  # the per-block BM and field arrays
    if total > _MAX_CELLS:
        raise ValueError(
            f"phantom field of view {depth_max:.0f} x {height:.0f} x {width:.0f} um "
            f"needs more than {_MAX_CELLS} cells; use a smaller shape or spacing"
        )

    pap = _papillae(rng, height, width)
    pap_tree = cKDTree(pap[:, :2])
    wl = rng.uniform(150.0, 300.0, size=3)
    wa = rng.uniform(0, 2 * math.pi, size=3)
    wave = np.stack([2 * math.pi / wl * np.sin(wa), 2 * math.pi / wl * np.cos(wa),
                     rng.uniform(0, 2 * math.pi, size=3), np.full(3, _RIDGE_WAVE / 3)], axis=1)

    def bm(y, x):
        return _bm_depth(y, x, pap, pap_tree, wave)

    # BM per block: value at the block centre, slopes by central differences, origin value
    cy = g.y0 + 0.5 * (g.step - 1) * dy
    cx = g.x0 + 0.5 * (g.step - 1) * dx
    yy, xx = np.meshgrid(cy, cx, indexing="ij")
    e = 0.25
    c = bm(yy, xx).reshape(yy.shape)
    gy = (bm(yy + e, xx) - bm(yy - e, xx)).reshape(yy.shape) / (2 * e)
    gx = (bm(yy, xx + e) - bm(yy, xx - e)).reshape(yy.shape) / (2 * e)
    bm0 = c - gy * (0.5 * (g.step - 1) * dy) - gx * (0.5 * (g.step - 1) * dx)
    bm_min = float(c.min()) - 2.0 * g.step * max(dy, dx)
    bm_max = float(c.max()) + 2.0 * g.step * max(dy, dx)

    # epithelial strata: (lattice z range, size, thickness, keep(d, h), nucleus, membrane, cytoplasm)
    spin_sizes = _SPIN_SIZE_TOP + (_SPIN_SIZE_BOTTOM - _SPIN_SIZE_TOP) * (
        (np.arange(_SPIN_BANDS) + 0.5) / _SPIN_BANDS)
    strata = [((-0.5 * _SUP_THICK, _SUPERFICIAL_DEPTH + _SUP_THICK), _SUP_SIZE, _SUP_THICK,
               lambda d, h, q: (d < _SUPERFICIAL_DEPTH) & (h >= _BASAL_HEIGHT),
               _SUP_NUCLEUS, _SUP_MEMBRANE, _SUP_CYTOPLASM)]
    for i, s in enumerate(spin_sizes):
        t = s * _SPIN_ASPECT
        frac = i / max(1, _SPIN_BANDS - 1)
        memb = _SPIN_MEMBRANE + (_BASAL_MEMBRANE - _SPIN_MEMBRANE) * 0.5 * frac
        strata.append(((_SUPERFICIAL_DEPTH - t, bm_max - _BASAL_HEIGHT + t), float(s), t,
                       lambda d, h, q, i=i: (d >= _SUPERFICIAL_DEPTH) & (h >= _BASAL_HEIGHT)
                       & (np.minimum((q * _SPIN_BANDS).astype(int), _SPIN_BANDS - 1) == _SPIN_BANDS - 1 - i),
                       _SPIN_NUCLEUS, memb, _SPIN_CYTOPLASM))
    strata.append(((bm_min - _BASAL_HEIGHT - _BASAL_THICK, bm_max + _BASAL_THICK), _BASAL_SIZE,
                   _BASAL_THICK, lambda d, h, q: (h >= 0) & (h < _BASAL_HEIGHT),
                   _BASAL_NUCLEUS, _BASAL_MEMBRANE, _BASAL_CYTOPLASM))
    lp_range = (bm_min - _LP_CELL_THICK, depth_max + 2 * _LP_CELL_THICK)

    centres, props = [], []
    for (lo, hi), s, t, keep, (nr, nh, nb), memb, cyto in strata:
        hi = min(hi, zlim)
        if hi <= lo:
            continue
        p = _lattice(rng, lo, hi, s, t, height, width)
        b = bm(p[:, 1], p[:, 2])
        h = b - p[:, 0]
        span = np.maximum(b - _SUPERFICIAL_DEPTH - _BASAL_HEIGHT, 1e-6)
        q = np.clip((h - _BASAL_HEIGHT) / span, 0.0, 1.0 - 1e-9)
        p = p[keep(p[:, 0], h, q)]
        n = p.shape[0]
        pr = np.empty((n, 5), dtype=np.float32)
        pr[:, 0] = cyto * rng.uniform(0.7, 1.3, size=n)
        pr[:, 1] = memb * rng.uniform(0.8, 1.2, size=n)
        pr[:, 2] = nb * rng.uniform(0.7, 1.1, size=n) * (rng.random(n) > 0.1)
        f = rng.uniform(0.85, 1.15, size=n)
        pr[:, 3] = nr * f
        pr[:, 4] = nh * f
        centres.append(p)
        props.append(pr)
    epi = np.concatenate(centres) if centres else np.zeros((0, 3))
    epi_props = np.concatenate(props) if props else np.zeros((0, 5), dtype=np.float32)

    p = _lattice(rng, *lp_range, _LP_CELL_SIZE, _LP_CELL_THICK, height, width)
    h = bm(p[:, 1], p[:, 2]) - p[:, 0]
    p = p[(h < -2.0) & (rng.random(p.shape[0]) < 0.6)]
    m = p.shape[0]
    lp_props = np.empty((m, 4), dtype=np.float32)
    lp_props[:, 0] = _LP_NUCLEUS[3] * rng.uniform(0.6, 1.2, size=m)
    along_y = rng.random(m) < 0.5  # elongated (fibroblast-like) nuclei along y or x
    long_r = _LP_NUCLEUS[0] * rng.uniform(0.7, 1.2, size=m)
    short_r = _LP_NUCLEUS[1] * rng.uniform(0.8, 1.3, size=m)
    lp_props[:, 1] = np.where(along_y, long_r, short_r)
    lp_props[:, 2] = np.where(along_y, short_r, long_r)
    lp_props[:, 3] = _LP_NUCLEUS[2]

    a0 = float(rng.uniform(0.0, math.pi))
    angles = (a0, a0 + float(rng.uniform(math.pi / 3, math.pi / 2)))

    arrays = [epi, epi_props, p, lp_props, bm0, gy, gx, pap]
    for arr in arrays:  # shared through the cache: never modify
        arr.setflags(write=False)
    return _State(int(seed), g, epi, cKDTree(epi) if len(epi) >= 2 else None, epi_props,
                  p, cKDTree(p) if len(p) >= 1 else None, lp_props,
                  bm0, gy, gx, bm_min, bm_max, pap, angles)


class _Blocks:
    """Per-block coefficients broadcast to full resolution, in the ``(by, step, W)`` layout."""

    def __init__(self, g: _Grid):
        f32 = np.float32
        self.g = g
        self.u = np.arange(g.step, dtype=f32)[None, :, None]  # in-block row offset, (1, step, 1)
        self.v = np.tile(np.arange(g.step, dtype=f32), g.bx)[None, :]  # in-block column, (1, W)

    def wide(self, c) -> np.ndarray:
        """Per-block (by, bx) values repeated along x: (by, 1, bx * step) float32."""
        return np.repeat(np.asarray(c, dtype=np.float32), self.g.step, axis=1)[:, None, :]

    def plane(self, c0, cu, cv) -> np.ndarray:
        """The per-block linear function ``c0 + cu * u + cv * v``: (by, step, W) float32."""
        row = self.wide(c0)[:, 0, :] + self.wide(cv)[:, 0, :] * self.v
        out = row[:, None, :] + self.wide(cu) * self.u
        return out

    def blob(self, ey, sy, ex, sx, ez) -> np.ndarray:
        """``(ey - sy u)^2 + (ex - sx v)^2 + ez`` per block: (by, step, W) float32."""
        row = (self.wide(ex)[:, 0, :] - self.wide(sx)[:, 0, :] * self.v) ** 2 + self.wide(ez)[:, 0, :]
        r2 = (self.wide(ey) - self.wide(sy) * self.u) ** 2
        r2 += row[:, None, :]
        return r2


def _gauss_(x: np.ndarray, scale) -> np.ndarray:
    """``scale * exp(-x^2 / 2)`` in place."""
    np.multiply(x, x, out=x)
    x *= np.float32(-0.5)
    np.exp(x, out=x)
    x *= scale
    return x


def _bspline_weights(t: float) -> list[float]:
    return [(1 - t) ** 3 / 6, (3 * t**3 - 6 * t**2 + 4) / 6, (-3 * t**3 + 3 * t**2 + 3 * t + 1) / 6, t**3 / 6]


@functools.lru_cache(maxsize=24)  # 4 fields x 4 nodes per slice, plus slack; ~8 MB by default
def _node_spectrum(seed: int, tag: int, j: int, shp: tuple[int, int]) -> np.ndarray:
    """Spectrum (rfft2) of the white-noise plane of node ``j`` of field ``tag`` (cached)."""
    node = np.random.default_rng([seed, 0xF1B, tag, j + 1000])
    spec = np.fft.rfft2(node.standard_normal(shp, dtype=np.float32)).astype(np.complex64)
    spec.setflags(write=False)
    return spec


def _random_field(seed: int, tag: int, depth: float, g: _Grid, sigma_um: tuple[float, float],
                  angle: float | None = None):
    """Band-limited Gaussian random field at the block centres, unit variance, smooth in depth.

    Depth: a cubic B-spline through white-noise planes at nodes every _FIBRE_DZ um, each
    drawn from its own generator, so any depth can be evaluated on its own.  Lateral: a
    Gaussian filter with ``sigma_um`` (y, x), or, with ``angle``, ``sigma_um`` (along,
    across) about the direction ``angle`` (rad from the x axis, applied in Fourier space).
    Returns the field and its gradient (per um).
    """
    block = g.step * min(g.dy, g.dx)
    sig = [max(s / block, 0.5) for s in sigma_um]
    pad = [int(math.ceil(1.5 * max(sig)))] * 2  # keeps the periodic wrap away from the field
    shp = (g.by + 2 * pad[0], g.bx + 2 * pad[1])
    zu = depth / _FIBRE_DZ
    j0 = math.floor(zu)
    w = _bspline_weights(zu - j0)
    acc = None
    for i, wi in enumerate(w):
        term = _node_spectrum(int(seed), int(tag), j0 - 1 + i, shp) * np.complex64(wi)
        acc = term if acc is None else acc + term
    # Gaussian filter in Fourier space (its cost does not grow with sigma)
    ky = 2 * np.pi * np.fft.fftfreq(shp[0])[:, None]
    kx = 2 * np.pi * np.fft.rfftfreq(shp[1])[None, :]
    if angle is None:
        h = np.exp(-0.5 * ((sig[0] * ky) ** 2 + (sig[1] * kx) ** 2))
    else:
        ka = ky * math.sin(angle) + kx * math.cos(angle)
        kc = ky * math.cos(angle) - kx * math.sin(angle)
        h = np.exp(-0.5 * ((sig[0] * ka) ** 2 + (sig[1] * kc) ** 2))
    f = np.fft.irfft2(acc * h.astype(np.float32), s=shp).astype(np.float32)
    f = np.ascontiguousarray(f[pad[0]:pad[0] + g.by, pad[1]:pad[1] + g.bx])
    f /= np.float32(math.sqrt(sum(x * x for x in w) / (4 * math.pi * sig[0] * sig[1])))
    fy = np.gradient(f, g.step * g.dy, axis=0) if g.by > 1 else np.zeros_like(f)
    fx = np.gradient(f, g.step * g.dx, axis=1) if g.bx > 1 else np.zeros_like(f)
    return f, fy, fx


def _expected_photons(k: int, shape, spacing, state: _State) -> np.ndarray:
    """Noise-free expected photon count of slice ``k`` (speckle included: it is the sample).

    Returns a float32 array padded to whole coarse blocks (crop with ``[:ny, :nx]``).
    Per coarse block everything is reduced to a few coefficients; full-resolution
    arrays come from broadcasting those against the in-block pixel offsets.
    """
    f32 = np.float32
    dz, dy, dx = spacing
    depth = k * dz
    g = state.grid
    B = _Blocks(g)
    step, by, bx = g.step, g.by, g.bx
    y0b, x0b = g.y0[:, None], g.x0[None, :]
    cy = g.y0 + 0.5 * (step - 1) * dy
    cx = g.x0 + 0.5 * (step - 1) * dx
    qyy, qxx = np.meshgrid(cy, cx, indexing="ij")
    q = np.stack([np.full(qyy.size, depth), qyy.ravel(), qxx.ravel()], axis=1)

    # height above the local basement membrane, per pixel
    h_bm = B.plane(state.bm0 - depth, state.bm_gy * dy, state.bm_gx * dx)  # (by, step, W)
    has_epi = depth < state.bm_max and state.epi_tree is not None
    has_lp = depth > state.bm_min
    # blocks wholly on one side of the BM need no neighbour search for the other side
    # (the height is linear within a block: centre value +- slope x half-diagonal)
    h_c = (state.bm0 + 0.5 * (step - 1) * (state.bm_gy * dy + state.bm_gx * dx) - depth).ravel()
    reach = ((np.abs(state.bm_gy) * (0.5 * step * dy) + np.abs(state.bm_gx) * (0.5 * step * dx)).ravel()
             + 0.5)
    need_epi = h_c > -reach
    need_lp = h_c < reach

    out = np.zeros((by, step, bx * step), dtype=f32)
    if has_epi:
        nn = np.zeros((by * bx, 2), dtype=np.intp)
        nn[:, 1] = 1
        if need_epi.any():
            nn[need_epi] = state.epi_tree.query(q[need_epi], k=2, workers=-1)[1]
        ia = nn[:, 0].reshape(by, bx)
        ib = nn[:, 1].reshape(by, bx)
        a = state.epi[ia] - np.array([depth, 0.0, 0.0])
        b = state.epi[ib] - np.array([depth, 0.0, 0.0])
        pa, pb = state.epi_props[ia], state.epi_props[ib]
        # membrane: signed distance to the bisector of a and b (> 0 on a's side)
        n = b - a
        mid = 0.5 * (a + b)
        n2 = (n**2).sum(axis=-1)
        inv = 1.0 / np.sqrt(n2)
        h0 = (mid[..., 0] * n[..., 0] + (mid[..., 1] - y0b) * n[..., 1]
              + (mid[..., 2] - x0b) * n[..., 2]) * inv
        sig = 1.0 / _MEMBRANE_SIGMA
        hm = B.plane(h0 * sig, -n[..., 1] * inv * dy * sig, -n[..., 2] * inv * dx * sig)
        # cytoplasm of the cell each pixel is in
        epi = np.where(hm >= 0, B.wide(pa[..., 0]), B.wide(pb[..., 0]))
        # membranes seen edge-on are bright; ones the slice cuts tangentially are dimmed
        lateral = (n[..., 1] ** 2 + n[..., 2] ** 2) / n2
        epi += _gauss_(hm, B.wide(0.5 * (pa[..., 1] + pb[..., 1]) * lateral**2))
        del hm
        # nucleus of the nearest cell: flat-topped ellipsoidal blob
        r = pa[..., 3].astype(np.float64)
        r2 = B.blob((a[..., 1] - y0b) / r, dy / r, (a[..., 2] - x0b) / r, dx / r,
                    (a[..., 0] / pa[..., 4]) ** 2)
        epi += _gauss_(r2 * r2, B.wide(pa[..., 2]))
        del r2
    if has_lp:
        lp = np.full(out.shape, f32(_LP_BACKGROUND))
        # collagen / elastic fibres: zero sets of two anisotropic random fields
        bun, _, _ = _random_field(state.seed, 2, depth, g, (_FIBRE_BUNDLES, _FIBRE_BUNDLES))
        fade = np.clip((depth - (state.bm0 + 0.5 * (step - 1) * (state.bm_gy * dy + state.bm_gx * dx)))
                       / 8.0, 0.3, 1.0)  # looser, finer fibres just under the BM
        # segments: fibres end instead of closing into loops
        seg, _, _ = _random_field(state.seed, 3, depth, g, (_FIBRE_SEGMENT, _FIBRE_SEGMENT))
        seg = np.clip(seg + 0.8, 0.0, 1.0)
        for tag, sign in ((0, 1.0), (1, -1.0)):
            angle = state.fibre_angles[tag] + depth * _FIBRE_TWIST
            f, fy, fx = _random_field(state.seed, tag, depth, g, (_FIBRE_ALONG, _FIBRE_ACROSS), angle)
            gn = np.sqrt(fy**2 + fx**2)
            # near critical points of the field (small gradient) the zero set is no fibre
            crisp = np.clip(gn * (2.5 * _FIBRE_ACROSS) - 0.25, 0.0, 1.0)
            gn = gn * _FIBRE_WIDTH + 1e-6
            f0 = f - fy * (0.5 * (step - 1) * dy) - fx * (0.5 * (step - 1) * dx)
            amp = _FIBRE_BRIGHTNESS * fade * seg * crisp * np.clip(0.4 + sign * bun, 0.1, 1.3)
            lp += _gauss_(B.plane(f0 / gn, fy * dy / gn, fx * dx / gn), B.wide(amp))
        if state.lp_tree is not None:
            il = np.zeros(by * bx, dtype=np.intp)
            if need_lp.any():
                il[need_lp] = state.lp_tree.query(q[need_lp], k=1, workers=-1)[1]
            il = il.reshape(by, bx)
            c = state.lp[il] - np.array([depth, 0.0, 0.0])
            pc = state.lp_props[il].astype(np.float64)
            r2 = B.blob((c[..., 1] - y0b) / pc[..., 1], dy / pc[..., 1],
                        (c[..., 2] - x0b) / pc[..., 2], dx / pc[..., 2], (c[..., 0] / pc[..., 3]) ** 2)
            lp += _gauss_(r2 * r2, B.wide(pc[..., 0]))
            del r2
        _capillaries(lp.reshape(by * step, bx * step), h_bm.reshape(by * step, bx * step),
                     depth, state, dy, dx)
        if has_epi:
            out = np.where(h_bm >= 0, epi, lp)
        else:
            out = lp
    elif has_epi:
        out = epi
    # the basement membrane where the slice cuts it obliquely (dome flanks: rings)
    slope2 = state.bm_gy**2 + state.bm_gx**2
    h_bm *= f32(1.0 / _BM_SIGMA)
    out += _gauss_(h_bm, B.wide(_BM_BRIGHTNESS * slope2 / (1.0 + slope2)))
    del h_bm
    out = out.reshape(by * step, bx * step)
    # multiplicative speckle: unit-mean gamma grains of about the resolution
    grain = max(1, int(round(_SPECKLE_GRAIN / min(dy, dx))))
    rng = np.random.default_rng([state.seed, 0x5BEC, int(k)])
    sp = rng.standard_gamma(_SPECKLE_SHAPE, size=(-(-out.shape[0] // grain), -(-out.shape[1] // grain)),
                            dtype=f32)
    sp *= f32(_PEAK_PHOTONS * math.exp(-depth / _ATTENUATION_LENGTH) / _SPECKLE_SHAPE)
    if grain > 1:
        sp = np.repeat(np.repeat(sp, grain, axis=0), grain, axis=1)
    out *= sp[: out.shape[0], : out.shape[1]]
    out += f32(_DARK_PHOTONS)
    return out


def _capillaries(lp: np.ndarray, h: np.ndarray, depth: float, state: _State, dy: float, dx: float):
    """Capillary loops in the papillae (in place): dark lumen, bright wall, two limbs."""
    ny, nx = lp.shape
    reach = _CAPILLARY_OFFSET + _CAPILLARY_RADIUS + 3 * _CAPILLARY_WALL
    for py, px, _, ph, ang in state.papillae:
        tip = _RIDGE_DEPTH - ph
        if not (tip + 4.0 < depth < _RIDGE_DEPTH + 6.0):
            continue
        i0, i1 = max(0, int((py - reach) / dy)), min(ny, int(math.ceil((py + reach) / dy)) + 1)
        j0, j1 = max(0, int((px - reach) / dx)), min(nx, int(math.ceil((px + reach) / dx)) + 1)
        if i0 >= i1 or j0 >= j1:
            continue
        yy = (np.arange(i0, i1) * dy)[:, None]
        xx = (np.arange(j0, j1) * dx)[None, :]
        box = lp[i0:i1, j0:j1]
        inside = h[i0:i1, j0:j1] < 0
        for sgn in (1.0, -1.0):
            ly = py + sgn * _CAPILLARY_OFFSET * math.cos(ang)
            lx = px + sgn * _CAPILLARY_OFFSET * math.sin(ang)
            r = np.sqrt((yy - ly) ** 2 + (xx - lx) ** 2).astype(np.float32)
            wall = np.exp(-0.5 * ((r - _CAPILLARY_RADIUS) / _CAPILLARY_WALL) ** 2) * _CAPILLARY_BRIGHTNESS
            lumen = r < _CAPILLARY_RADIUS
            np.copyto(box, np.float32(_LP_BACKGROUND), where=lumen & inside)
            box += np.where(inside, wall, 0).astype(np.float32)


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
    state = _state(shape, spacing, int(seed))
    photons = _noisy_photons(_expected_photons(k, shape, spacing, state), seed, k)
    full = np.float32(2**bits - 1)
    # photons -> detector counts in 0..full (relative brightness 1 at the surface sits at 70 %)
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
    """Build a deterministic LSCEM-like volume of oral mucosa (model version 2).

    From the surface down: superficial squames, spinous cells shrinking with depth,
    basal cells on a papillary basement membrane, and lamina propria with collagen
    fibres; the epithelium is compressed so that the default 117 um cross every layer
    (see the module docstring and ``docs/phantom.md``).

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
