"""Views and the ray geometry they give.

Conventions
-----------
Volumes are NumPy arrays indexed ``(z, y, x)``; slice 0 is the tissue surface and z
grows with depth.  Voxel spacing is ``(z, y, x)`` in micrometres.  Voxel centres sit at
integer indices; the rendered box is the hull of the voxel centres, ``[0, n-1]`` along
each axis, so every sample has all eight trilinear corners.

The camera is a parallel projection.  With no rotation it looks along +z (from the
surface into the tissue); image column = +x, image row = +y, so the axis-aligned MIP of
a stack is ``stack.max(axis=0)``.  ``rotate=(ax, ay, az)`` in degrees turns the volume
about its centre, first about the screen's x axis by ax, then about its y axis by ay,
then about its z (viewing) axis by az, each counter-clockwise when looking from the
positive axis towards the origin (right-hand rule): ``R = Rz(az) @ Ry(ay) @ Rx(ax)``, and
a volume point q appears at screen position ``R @ (q - centre)``.

Zoom 1 fits the volume's x-y extent into the image: the pixel pitch (µm) is
``max((nx-1) sx / (W-1), (ny-1) sy / (H-1))``, so an image of the stack's own size puts
pixel centres on voxel centres.  ``pan`` shifts the image centre, in µm on the screen.

Samples.  ``step`` is in voxels, as a max-norm in index space: one step advances no
index by more than ``step`` (for the unrotated view, one slice per step).  Along each
ray, sample ``n`` lies at distance ``n * dt`` (µm) from the plane through voxel (0, 0, 0)
perpendicular to the view direction.  The sample grid is therefore global: a part of the
volume, or the newest slab of an accumulating one, samples exactly where a render of the
whole volume does.  Nearest-point depth is reported as ``n * dt``: for the unrotated
view, the depth below slice 0 in µm.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import numpy as np

__all__ = ["View", "RayGeometry", "ViewError", "rotation_matrix", "ray_geometry"]


class ViewError(ValueError):
    """A view parameter is invalid."""


def rotation_matrix(rotate: Sequence[float]) -> np.ndarray:
    """``Rz(az) @ Ry(ay) @ Rx(ax)`` for ``rotate = (ax, ay, az)`` in degrees (xyz order)."""
    ax, ay, az = (math.radians(float(a)) for a in rotate)
    cx, sx_, cy, sy_, cz, sz_ = (math.cos(ax), math.sin(ax), math.cos(ay), math.sin(ay),
                                 math.cos(az), math.sin(az))
    rx = np.array([[1, 0, 0], [0, cx, -sx_], [0, sx_, cx]])
    ry = np.array([[cy, 0, sy_], [0, 1, 0], [-sy_, 0, cy]])
    rz = np.array([[cz, -sz_, 0], [sz_, cz, 0], [0, 0, 1]])
    return rz @ ry @ rx


@dataclasses.dataclass(frozen=True)
class View:
    """A parallel-projection view.

    Parameters
    ----------
    rotate : (float, float, float)
        Rotation of the volume in degrees about the screen's x, y and z axes, applied in
        that order (see the module documentation).
    size : (int, int)
        Image width and height in pixels.
    zoom : float
        Magnification; 1 fits the volume's x-y extent into the image.
    pan : (float, float)
        Shift of the image centre on the screen, in µm (x right, y down).
    step : float
        Sample spacing along the ray in voxels (max-norm in index space).
    clip_box : (z0, z1, y0, y1, x0, x1) or None
        Only samples inside this box are taken: µm from the centre of voxel (0, 0, 0),
        along the volume's axes; ``z0 <= z1`` and so on.
    clip_planes : sequence of (nx, ny, nz, d)
        Up to ``lscem.frame.clip_planes_max()`` (6) planes; each keeps the samples at
        positions p (µm from voxel (0, 0, 0), x, y, z) with ``n . p >= d``: the half-space
        the normal points into, as VTK's clipping planes.  The normal need not be unit.
    perspective : float or None
        Full field of view in degrees across the image height (0 < fov < 180): rays
        from an eye instead of parallel ones.  ``zoom`` narrows it (tan(fov/2) / zoom),
        ``pan`` moves the eye across the screen (µm).
    distance : float or None
        Perspective: the eye's distance from the volume centre in µm, along the view
        direction (default: the volume's half-diagonal / sin(fov/2), so that the whole
        volume is in view).
    """

    rotate: tuple[float, float, float] = (0.0, 0.0, 0.0)
    size: tuple[int, int] = (512, 512)
    zoom: float = 1.0
    pan: tuple[float, float] = (0.0, 0.0)
    step: float = 1.0
    clip_box: tuple | None = None
    clip_planes: tuple = ()
    perspective: float | None = None
    distance: float | None = None

    def __post_init__(self):
        rot = tuple(float(a) for a in self.rotate)
        if len(rot) != 3 or not all(math.isfinite(a) for a in rot):
            raise ViewError(f"rotate must be three finite angles in degrees, got {self.rotate!r}")
        size = tuple(self.size)
        if len(size) != 2 or not all(isinstance(s, (int, np.integer)) for s in size):
            raise ViewError(f"size must be (width, height) in pixels, got {self.size!r}")
        if min(size) < 1:
            raise ViewError(f"image size must be at least 1x1 pixels, got {size[0]}x{size[1]}")
        if max(size) > 16384:
            raise ViewError(f"image size {size[0]}x{size[1]} exceeds 16384 pixels per side")
        if not (math.isfinite(self.zoom) and self.zoom > 0):
            raise ViewError(f"zoom must be a positive finite number, got {self.zoom!r}")
        pan = tuple(float(p) for p in self.pan)
        if len(pan) != 2 or not all(math.isfinite(p) for p in pan):
            raise ViewError(f"pan must be two finite offsets in µm, got {self.pan!r}")
        if not (math.isfinite(self.step) and self.step > 0):
            raise ViewError(f"step must be a positive number of voxels, got {self.step!r}")
        object.__setattr__(self, "rotate", rot)
        object.__setattr__(self, "size", (int(size[0]), int(size[1])))
        object.__setattr__(self, "pan", pan)
        object.__setattr__(self, "zoom", float(self.zoom))
        object.__setattr__(self, "step", float(self.step))
        object.__setattr__(self, "clip_box", _check_box(self.clip_box))
        object.__setattr__(self, "clip_planes", _check_planes(self.clip_planes))
        if self.perspective is not None:
            fov = float(self.perspective)
            if not (math.isfinite(fov) and 0 < fov < 180):
                raise ViewError(f"perspective field of view must be in (0, 180) degrees, "
                                f"got {self.perspective!r}")
            object.__setattr__(self, "perspective", fov)
        if self.distance is not None:
            if self.perspective is None:
                raise ViewError("distance is the perspective eye's; give perspective= too")
            dist = float(self.distance)
            if not (math.isfinite(dist) and dist > 0):
                raise ViewError(f"distance must be a positive number of µm, got {self.distance!r}")
            object.__setattr__(self, "distance", dist)

    def replace(self, **changes) -> "View":
        """A copy with some fields changed."""
        return dataclasses.replace(self, **changes)


def _check_box(box):
    if box is None:
        return None
    try:
        b = tuple(float(v) for v in box)
    except (TypeError, ValueError):
        raise ViewError(f"clip_box must be six numbers z0,z1,y0,y1,x0,x1 in µm, got {box!r}") from None
    if len(b) != 6 or not all(math.isfinite(v) for v in b):
        raise ViewError(f"clip_box must be six finite numbers z0,z1,y0,y1,x0,x1 in µm, got {box!r}")
    for axis, (lo, hi) in zip("zyx", (b[0:2], b[2:4], b[4:6])):
        if lo > hi:
            raise ViewError(f"clip_box: {axis}0 = {lo:g} µm is above {axis}1 = {hi:g} µm")
    return b


def _check_planes(planes):
    from .frame import clip_planes_max

    try:
        ps = tuple(tuple(float(v) for v in p) for p in planes)
    except (TypeError, ValueError):
        raise ViewError(f"clip_planes must be (nx, ny, nz, d) tuples, got {planes!r}") from None
    limit = clip_planes_max()
    if len(ps) > limit:
        raise ViewError(f"{len(ps)} clip planes given; the kernels take at most {limit}")
    for p in ps:
        if len(p) != 4 or not all(math.isfinite(v) for v in p):
            raise ViewError(f"a clip plane is four finite numbers nx,ny,nz,d, got {p!r}")
        if math.hypot(*p[:3]) == 0:
            raise ViewError(f"clip plane {p!r} has a zero normal")
    return ps


@dataclasses.dataclass(frozen=True)
class RayGeometry:
    """Ray parameters of a view over a volume, in index space (x, y, z order), float64.

    Sample ``n`` of pixel ``(px, py)`` is at ``p00 + px*du + py*dv + n*dstep``.
    """

    p00: np.ndarray
    du: np.ndarray
    dv: np.ndarray
    dstep: np.ndarray
    dt: float            #: µm between samples along the ray
    pixel: float         #: µm per pixel
    direction: np.ndarray  #: unit view direction in µm space (x, y, z)
    dims: tuple[int, int, int]  #: (nx, ny, nz)
    width: int
    height: int
    #: clip box in index space, (2, 3): lo and hi (x, y, z); None: no box
    clip_box: np.ndarray | None = None
    #: clip planes in index space, (k, 4): samples with a.p >= e are taken
    planes: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 4)))
    #: µm per index step along x, y, z
    spacing: np.ndarray = dataclasses.field(default_factory=lambda: np.ones(3))
    #: perspective: p00 is the eye and pixel (px, py) looks along dir00 + px*ddu + py*ddv
    #: (index space), each ray's step that direction scaled to dt µm (du, dv are zero;
    #: dstep is the central ray's step)
    perspective: bool = False
    dir00: np.ndarray | None = None
    ddu: np.ndarray | None = None
    ddv: np.ndarray | None = None
    #: perspective: sample 0 of each ray lies n_eye of its steps from the eye
    n_eye: float = 0.0

    @property
    def on_slices(self) -> bool:
        """Whether every sample lies on a slice: parallel rays that all start at one whole
        slice (no z in du, dv) and step by whole slices -- the axis view.  The kernels'
        ON_SLICES fetch reads one slice there (kernels/include/sample.h)."""
        if self.perspective or self.dstep[2] == 0 or self.du[2] != 0 or self.dv[2] != 0:
            return False
        return float(self.p00[2]).is_integer() and float(self.dstep[2]).is_integer()

    @property
    def z_order(self) -> int:
        """+1 where every ray that enters the volume crosses the slices in increasing z
        (parallel: dstep_z > 0; perspective: the eye above slice 0), -1 in decreasing z
        (looking from below), 0 where no single order holds (parallel rays along the
        slices; a perspective eye between the first and the last slice)."""
        if not self.perspective:
            return int(np.sign(self.dstep[2]))
        ez = float(self.p00[2])
        return 1 if ez < 0 else -1 if ez > self.dims[2] - 1 else 0

    def steps(self) -> np.ndarray:
        """Each ray's step (index space), shape (height, width, 3), float64."""
        if not self.perspective:
            return np.broadcast_to(self.dstep, (self.height, self.width, 3))
        px = np.arange(self.width, dtype=np.float64)
        py = np.arange(self.height, dtype=np.float64)
        d = self.dir00 + px[None, :, None] * self.ddu + py[:, None, None] * self.ddv
        return d * (self.dt / np.linalg.norm(d * self.spacing, axis=-1))[..., None]

    @property
    def max_samples(self) -> int:
        """Upper bound of the samples on any ray (plus one for rounding)."""
        if self.perspective:                  # a line crosses the box in <= its diagonal
            diag = float(np.linalg.norm((np.asarray(self.dims) - 1) * self.spacing))
            return int(math.floor(diag / self.dt)) + 2
        best = math.inf
        for a in range(3):
            d = abs(self.dstep[a])
            if d > 1e-12:
                best = min(best, (self.dims[a] - 1) / d)
        return int(math.floor(best)) + 2

    def origins(self) -> np.ndarray:
        """Sample-0 positions of all rays, shape (height, width, 3), float64."""
        if self.perspective:
            return self.p00 + self.n_eye * self.steps()
        px = np.arange(self.width, dtype=np.float64)
        py = np.arange(self.height, dtype=np.float64)
        return (self.p00 + px[None, :, None] * self.du + py[:, None, None] * self.dv)

    def sample_z(self, depth_um: np.ndarray) -> np.ndarray:
        """Slice coordinate (index space, float64) of the samples at ``depth_um`` along
        each pixel's ray (``Frame.depth``, an image of shape (height, width)): where in
        the stack a hit or an extremum lies.  Multiply by the z spacing for µm below
        slice 0.  NaN stays NaN."""
        t = np.asarray(depth_um, np.float64)
        if t.shape != (self.height, self.width):
            raise ValueError(f"depth image must be {self.height}x{self.width}, got {t.shape}")
        return self.origins()[..., 2] + (t / self.dt) * self.steps()[..., 2]

    def as_float4(self) -> dict[str, np.ndarray]:
        """p00, du, dv, dstep as float32 4-vectors for the kernels."""
        out = {}
        for name in ("p00", "du", "dv", "dstep"):
            v = np.zeros(4, np.float32)
            v[:3] = getattr(self, name)
            out[name] = v
        return out


def ray_geometry(view: View, shape_zyx: Sequence[int], spacing_zyx: Sequence[float]) -> RayGeometry:
    """The ray parameters of ``view`` over a volume of ``shape_zyx`` and ``spacing_zyx``.

    Raises
    ------
    ViewError
        If the spacing is not three positive finite numbers or the shape is not 3-D.
    """
    if len(shape_zyx) != 3:
        raise ViewError(f"volume shape must be (z, y, x), got {tuple(shape_zyx)!r}")
    sp = np.asarray([float(s) for s in spacing_zyx][::-1]) if len(spacing_zyx) == 3 else None
    if sp is None or not np.all(np.isfinite(sp)) or np.any(sp <= 0):
        raise ViewError(f"spacing must be three positive finite numbers (z, y, x) in µm, "
                        f"got {tuple(spacing_zyx)!r}")
    nz, ny, nx = (int(n) for n in shape_zyx)
    n = np.array([nx, ny, nz], dtype=np.float64)
    w, h = view.size
    r = rotation_matrix(view.rotate)
    rt = r.T
    ex, ey, ez = rt[:, 0], rt[:, 1], rt[:, 2]       # screen axes in volume µm space
    ext_x = (nx - 1) * sp[0]
    ext_y = (ny - 1) * sp[1]
    pix = max(ext_x / max(w - 1, 1), ext_y / max(h - 1, 1))
    if pix <= 0:
        pix = float(min(sp[0], sp[1]))
    pix /= view.zoom
    centre_idx = (n - 1) / 2
    # Distance along the view direction from the volume centre to the plane through
    # voxel (0,0,0): sample n sits at tau0 + n*dt.
    q0 = -centre_idx * sp
    tau0 = float(q0 @ ez)
    d_idx = ez / sp                                   # index units per µm
    dom = float(np.max(np.abs(d_idx)))
    dt = view.step / dom
    sx0 = (-(w - 1) / 2) * pix + view.pan[0]
    sy0 = (-(h - 1) / 2) * pix + view.pan[1]
    p00 = centre_idx + (sx0 * ex + sy0 * ey + tau0 * ez) / sp
    du = ex * pix / sp
    dv = ey * pix / sp
    dstep = d_idx * dt

    def snap(v):
        v = v.copy()
        v[np.abs(v) < 1e-12] = 0.0
        return v

    persp = {}
    if view.perspective is not None:
        half = math.tan(math.radians(view.perspective) / 2) / view.zoom
        dist = view.distance
        if dist is None:
            dist = 0.5 * float(np.linalg.norm((n - 1) * sp)) / math.sin(math.radians(view.perspective) / 2)
        pitch_a = 2 * half / max(h - 1, 1)              # screen units per pixel at unit distance
        eye = (n - 1) / 2 * sp + view.pan[0] * ex + view.pan[1] * ey - dist * ez
        a0 = ez + (-(w - 1) / 2 * pitch_a) * ex + (-(h - 1) / 2 * pitch_a) * ey
        half_diag = 0.5 * float(np.linalg.norm((n - 1) * sp))
        dt_p = view.step / float(np.max(np.abs(ez / sp)))
        persp = {"perspective": True, "dir00": snap(a0 / sp), "ddu": snap(pitch_a * ex / sp),
                 "ddv": snap(pitch_a * ey / sp),
                 "n_eye": float(max(0, math.floor((dist - half_diag) / dt_p) - 1))}
        p00 = eye / sp
        du = np.zeros(3)
        dv = np.zeros(3)
        pix = dist * pitch_a                              # µm per pixel at the centre
    box = None
    if view.clip_box is not None:
        z0, z1, y0, y1, x0, x1 = view.clip_box
        box = np.array([[x0, y0, z0], [x1, y1, z1]]) / sp
    planes = np.zeros((len(view.clip_planes), 4))
    for i, (a, b, c, d) in enumerate(view.clip_planes):
        nrm = np.array([a, b, c]) / math.hypot(a, b, c)      # unit normal in µm space
        planes[i, :3] = nrm * sp                               # n . (sp * p_idx) >= d
        planes[i, 3] = d / math.hypot(a, b, c)
    return RayGeometry(p00=p00, du=snap(du), dv=snap(dv), dstep=snap(dstep), dt=dt, pixel=pix,
                       direction=ez, dims=(nx, ny, nz), width=w, height=h, clip_box=box,
                       planes=planes, spacing=sp.copy(), **persp)
