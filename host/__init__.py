"""lscem: online volume rendering of confocal slice stacks in OpenCL.

The scripting API in brief::

    import lscem
    vol = lscem.Volume(stack, spacing=(3.0, 0.5, 0.5))     # (z, y, x), µm
    r = lscem.Renderer()                                    # PoCL CPU device
    frame = r.render(vol, lscem.View(rotate=(30, 20, 0), size=(512, 512)), mode="mip")
    frame.image, frame.kernel_ms, frame.msamples_per_s

See README.md for conventions (axes, angles, step) and the command line.
"""

from ._version import __version__  # noqa: E402

# Before anything asks pyopencl for a platform: Intel's runtimes from lscem[intel] join
# the ICD loader's list (lscem.icd).
from . import icd as _icd  # noqa: E402

_icd.register()

# pyopencl 2026.1 reads PYOPENCL_CACHE_FAILURE_FATAL with os.environ[...] when a build
# from its binary cache fails for a reason other than a build failure, so an unset
# variable turns that failure into a KeyError.  Empty: warn and build from source (a
# value set outside wins).
import os as _os  # noqa: E402

_os.environ.setdefault("PYOPENCL_CACHE_FAILURE_FATAL", "")

from .params import PARAMS, PRESETS, MODES  # noqa: E402
from .view import View, ray_geometry, rotation_matrix  # noqa: E402
from .volume import Volume, VolumeError  # noqa: E402
from .transfer import TransferFunction  # noqa: E402
from .shading import Shading  # noqa: E402
from .render import Renderer, Frame, RenderError  # noqa: E402

# Bound after the submodule import, so `lscem.phantom` stays the function even once
# `lscem.phantom` the module has been imported elsewhere.
from .phantom import phantom  # noqa: E402


__all__ = ["__version__", "View", "Volume", "VolumeError", "TransferFunction", "Renderer", "Frame",
           "RenderError", "PARAMS", "PRESETS", "MODES", "phantom", "ray_geometry",
           "rotation_matrix", "Shading"]
