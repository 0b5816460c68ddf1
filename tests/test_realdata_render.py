"""Every real stack in ../shared/data renders, and its axis MIP equals numpy.max."""

from __future__ import annotations

import numpy as np
import pytest

import lscem
from lscem.io import read_stack
from lscem.render import Renderer

from conftest import shared_data_dir

DATA = shared_data_dir()
FILES = sorted(p.name for p in DATA.glob("*.tif")) + sorted(p.name for p in DATA.glob("*.lsm")) \
    if DATA.is_dir() else []

pytestmark = pytest.mark.realdata


@pytest.fixture(scope="module")
def renderers(runtime):
    return [Renderer(runtime=runtime, variant=v, layout=l)
            for v, l in (("ndrange", "linear"), ("pipeline", "cubic"))]


def test_shared_data_present():
    if not DATA.is_dir():
        pytest.skip(f"real data folder {DATA} is absent")
    assert FILES, f"no stacks found in {DATA}"


@pytest.mark.parametrize("name", FILES or ["<none>"])
def test_real_stack_axis_mip_equals_numpy(renderers, name):
    if not FILES:
        pytest.skip(f"real data folder {DATA} is absent")
    st = read_stack(DATA / name)
    spacing = st.spacing or (1.0, 1.0, 1.0)      # files without a voxel size render as cubes
    vol = lscem.Volume(st.data, spacing)
    nz, ny, nx = st.data.shape
    for r in renderers:
        f = r.render(vol, lscem.View(size=(nx, ny)), "mip")
        np.testing.assert_array_equal(f.image, st.data.max(axis=0).astype(np.float32))
        o = r.render(vol, lscem.View(size=(96, 96), rotate=(30, 20, 0)), "mip")
        assert np.isfinite(o.image).all() and o.image.max() > 0
        assert o.image.max() <= st.data.max()
