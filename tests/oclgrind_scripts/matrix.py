"""Renders a small matrix on Oclgrind and on PoCL; prints one JSON line per case.

Run by tests/test_oclgrind.py in a subprocess with Oclgrind's checkers turned on
(OCLGRIND_CHECK_API, OCLGRIND_DATA_RACES, OCLGRIND_UNINITIALIZED): what they report goes
to stderr, which the test reads.  Each case's Oclgrind image is compared with PoCL's
here, so that the tier also checks that the checked run computed the right thing.

Oclgrind 21.10 keeps the uninitialised-value shadow of a released buffer for the next
buffer that reuses its id (a new, larger buffer then reads as uninitialised past the old
size: a false report, reproduced with a 12-byte buffer released before a larger one is
made).  So this script keeps every buffer alive until it exits: it holds a reference to
each one made through ``pyopencl.Buffer`` (lscem's and pyopencl.array's) and makes the
explicit ``release()`` (pyopencl.tools.match_dtype_to_c_struct calls it) a no-op.
"""

from __future__ import annotations

import json
import sys

import pyopencl as cl

_KEEP = []
_Buffer = cl.Buffer


def _kept_buffer(*args, **kwargs):
    b = _Buffer(*args, **kwargs)
    _KEEP.append(b)
    return b


cl.Buffer = _kept_buffer
_Buffer.release = lambda self: None

import numpy as np  # noqa: E402

import lscem  # noqa: E402
from lscem.accumulate import Accumulator  # noqa: E402
from lscem.runtime import Runtime  # noqa: E402

SHAPE = (5, 11, 13)          # odd: partial bricks, partial packets
SIZE = (11, 7)
SPACING = (2.0, 1.0, 0.9)
TOL = 1e-5                   # of the value range (alpha: absolute), as the other tiers


def volume(seed=0, empty_half=False, dtype="uint16"):
    rng = np.random.default_rng(seed)
    a = (rng.random(SHAPE) * (250 if dtype == "uint8" else 4000)).astype(dtype)
    if empty_half:
        a[:, :, : SHAPE[2] // 2] = 0
    return a


def kw(mode):
    if mode == "alpha":
        return {"tf": lscem.TransferFunction.ramp(500, 3500, opacity=0.4)}
    if mode == "nearest":
        return {"threshold": 2500.0}
    return {}


def compare(a, b, mode):
    scale = 1.0 if mode == "alpha" else 4095.0
    return float(np.nanmax(np.abs(a.astype(np.float64) - b)) / scale)


def main(which: str) -> int:
    og, pocl = Runtime("Oclgrind"), Runtime("Portable Computing Language")
    cases = []
    if which in ("render", "all"):
        for mode in lscem.MODES:
            for variant in ("ndrange", "pipeline"):
                for layout in ("linear", "pair", "cubic"):
                    cases.append(("render", mode, variant, layout, False, (30.0, 20.0, 0.0)))
        # the slice-pair layout's read of two entries aligned to one, per voxel width (its
        # uint16 cases are above), and with the six shading neighbours clamped at the box
        for dtype in ("uint8", "float32"):
            for variant in ("ndrange", "pipeline"):
                cases.append(("render", "mip", variant, "pair", False, (30.0, 20.0, 0.0),
                              {}, "float", None, dtype))
        cases.append(("render", "alpha", "pipeline", "pair", True, (-25.0, 35.0, 10.0),
                      {}, "fixed", lscem.Shading(gradient_opacity=500.0)))
        for mode in ("mip", "alpha", "nearest"):
            for variant in ("ndrange", "pipeline"):
                cases.append(("render", mode, variant, "cubic", True, (-25.0, 35.0, 10.0)))
        # perspective rays (a step per lane, carried with the packet) with a clip box and
        # plane, in both marches
        for variant in ("ndrange", "pipeline"):
            for march in ("float", "fixed"):
                cases.append(("render", "mip", variant, "cubic", False, (25.0, 15.0, 0.0),
                              {"perspective": 45.0, "clip_box": (1.0, 20.0, 1.0, 14.0, 0.5, 18.0),
                               "clip_planes": ((0.3, 0.0, 1.0, 5.0),)}, march))
        # gradient shading: six neighbour fetches per sample, clamped at the box
        for mode in ("alpha", "nearest"):
            for variant in ("ndrange", "pipeline"):
                cases.append(("render", mode, variant, "cubic", False, (30.0, 20.0, 0.0),
                              {}, "float", lscem.Shading(gradient_opacity=500.0)
                              if mode == "alpha" else lscem.Shading()))
    if which in ("accumulate", "all"):
        for mode, rot in (("mip", (20.0, 30.0, 0.0)), ("alpha", (160.0, 20.0, 0.0)),
                          ("nearest", (20.0, 30.0, 0.0)), ("average", (150.0, 30.0, 10.0))):
            for variant in ("ndrange", "pipeline"):
                for layout in ("linear", "pair", "cubic"):
                    cases.append(("accumulate", mode, variant, layout, False, rot))
    for kind, mode, variant, layout, skip, rot, *extra in cases:
        defaults = [{}, "float", None, "uint16"]
        view_kw, march, shading, dtype = list(extra) + defaults[len(extra):]
        stack = volume(1, empty_half=skip, dtype=dtype)
        view = lscem.View(rotate=rot, size=SIZE, **view_kw)
        r_og = lscem.Renderer(runtime=og, variant=variant, layout=layout, skip=skip, MARCH=march)
        r_pc = lscem.Renderer(runtime=pocl, variant="ndrange", layout=layout, MARCH=march)
        if kind == "render":
            vol = lscem.Volume(stack, SPACING)
            a = r_og.render(vol, view, mode, shading=shading, **kw(mode)).image
            b = r_pc.render(vol, view, mode, shading=shading, **kw(mode)).image
        else:
            live = lscem.Volume.growing(stack.shape[1:], len(stack), stack.dtype, SPACING)
            acc = Accumulator(r_og, live, view, mode, **kw(mode))
            for s in stack:
                live.append(s)
                a = acc.update().image
            acc.close()
            b = r_pc.render(lscem.Volume(stack, SPACING), view, mode, **kw(mode)).image
        err = compare(a, b, mode)
        print(json.dumps({"kind": kind, "mode": mode, "variant": variant, "layout": layout,
                          "skip": skip, "rotate": rot, "dtype": dtype, "err": err,
                          "strategy": r_og.strategy.name}), flush=True)
        sys.stderr.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1] if len(sys.argv) > 1 else "all"))
