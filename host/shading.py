"""Gradient shading parameters (the kernels' SHADE=1 build, kernels/include/shade.h).

Blinn-Phong with a head light: the light sits at the eye, so the half vector is the
direction towards the eye, L, and a sample of unit gradient direction N is lit as

    ambient + diffuse |N . L|   (times the transfer function's colour)
    + specular |N . L| ** shininess   (white)

two-sided, since a confocal structure is as bright seen from either side.  The gradient
is taken by central differences over one voxel in index space, scaled by the voxel
spacing (value units per µm).  ``gradient_opacity`` (alpha) makes homogeneous regions
transparent, as Levoy's surface classification does: a sample's opacity is multiplied by
``min(1, |g| / gradient_opacity)``.

Shading applies to ``alpha`` and ``nearest`` (the shaded first hit: an isosurface-like
picture, the image being the hit's value times its shade factor).  Accumulated online,
the newest cell cannot be shaded until the slice after it has arrived (its gradient
needs it), so the shaded live image lags one slice until the last (lscem.accumulate).
"""

from __future__ import annotations

import dataclasses
import math

__all__ = ["Shading", "SHADED_MODES"]

#: Modes that shade.
SHADED_MODES = ("alpha", "nearest")


@dataclasses.dataclass(frozen=True)
class Shading:
    """Blinn-Phong head-light shading.

    Parameters
    ----------
    ambient, diffuse, specular : float
        Non-negative weights (defaults 0.25, 0.7, 0.25).
    shininess : float
        Specular exponent, > 0 (default 24).
    gradient_opacity : float or None
        Alpha only: the gradient magnitude (data units per µm) at and above which a
        sample keeps its full opacity; below it the opacity falls linearly to 0 at a
        flat region.  None (default): opacity as the transfer function gives it.
    """

    ambient: float = 0.25
    diffuse: float = 0.7
    specular: float = 0.25
    shininess: float = 24.0
    gradient_opacity: float | None = None

    def __post_init__(self):
        for name in ("ambient", "diffuse", "specular"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"shading {name} must be a finite number >= 0, got {v!r}")
            object.__setattr__(self, name, v)
        n = float(self.shininess)
        if not (math.isfinite(n) and n > 0):
            raise ValueError(f"shading shininess must be a finite number > 0, got {n!r}")
        object.__setattr__(self, "shininess", n)
        if self.gradient_opacity is not None:
            g = float(self.gradient_opacity)
            if not (math.isfinite(g) and g > 0):
                raise ValueError(f"gradient_opacity must be a positive number (data units "
                                 f"per µm) or None, got {self.gradient_opacity!r}")
            object.__setattr__(self, "gradient_opacity", g)

    @property
    def phong(self) -> tuple[float, float, float, float]:
        """(ambient, diffuse, specular, shininess): frame_t's phong."""
        return (self.ambient, self.diffuse, self.specular, self.shininess)

    @property
    def opacity_scale(self) -> float:
        """1 / gradient_opacity, 0 when off: frame_t's light.w."""
        return 0.0 if self.gradient_opacity is None else 1.0 / self.gradient_opacity

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)
