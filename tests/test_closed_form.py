"""Closed-form volumes: alpha compositing against Beer-Lambert, geometry against spheres."""

from __future__ import annotations

import math

import numpy as np
import pytest

import lscem
from lscem.render import Renderer


@pytest.fixture(scope="module", params=["ndrange", "pipeline"])
def renderer(request, runtime):
    return Renderer(variant=request.param, runtime=runtime)


def _const_tf(alpha, unit):
    return lscem.TransferFunction.constant((1.0, 0.5, 0.25, alpha), lo=0.0, hi=1.0, unit=unit)


def test_empty_volume_is_transparent(renderer):
    vol = lscem.Volume(np.zeros((10, 16, 16), np.float32), spacing=(1, 1, 1))
    tf = lscem.TransferFunction.ramp(0.5, 1.0, opacity=0.9)   # zero opacity below 0.5
    f = renderer.render(vol, lscem.View(size=(16, 16), rotate=(20, 30, 0)), "alpha", tf=tf)
    assert np.all(f.partial == 0)


@pytest.mark.parametrize("rot,step", [((0, 0, 0), 1.0), ((0, 0, 0), 0.37), ((25, 15, 0), 0.5)])
def test_constant_slab_follows_beer_lambert(renderer, rot, step):
    """A constant-density slab: opacity 1 - exp(-sigma L), L the path through it.

    The sampled path is (samples) * dt; the number of samples a ray takes is counted here
    from the geometry of the slab, independently of the kernel."""
    nz, ny, nx = 21, 24, 24
    spacing = (2.0, 1.0, 1.0)
    vol = lscem.Volume(np.ones((nz, ny, nx), np.float32), spacing=spacing)
    a_unit, unit = 0.1, 1.0
    sigma = -math.log(1 - a_unit) / unit
    view = lscem.View(size=(9, 9), rotate=rot, step=step, zoom=3.0)
    f = renderer.render(vol, view, "alpha", tf=_const_tf(a_unit, unit), ert=2.0)
    g = f.geometry
    # independent count: a ray through the image centre crosses the z range [0, nz-1]
    # (the x-y faces are far away at zoom 3); sample n at t = n*dt along the ray, the
    # ray's z rises by dt*cos(theta)/sz per sample.
    dirz = g.direction[2]
    p = g.p00 + 4 * g.du + 4 * g.dv            # centre pixel, sample 0 (z index 0 plane)
    zs = p[2] + np.arange(-10000, 10000) * g.dstep[2]
    n_in = np.count_nonzero((zs >= 0) & (zs <= nz - 1))
    L = n_in * g.dt
    expected = 1 - math.exp(-sigma * L)
    got = f.partial[4, 4, 3]
    assert got == pytest.approx(expected, abs=2e-6)
    # and the whole-slab closed form within one step of path
    L_true = (nz - 1) * spacing[0] / abs(dirz)
    assert abs(L - L_true) <= g.dt + 1e-9
    # premultiplied colour of a constant colour is colour * opacity
    np.testing.assert_allclose(f.partial[4, 4, :3], np.array([1.0, 0.5, 0.25]) * got, atol=2e-6)


def _sphere(shape, spacing, radius_um):
    nz, ny, nx = shape
    c = [(n - 1) / 2 for n in shape]
    z, y, x = np.meshgrid(*[(np.arange(n) - ci) * s for n, ci, s in zip(shape, c, spacing)],
                          indexing="ij")
    return (np.sqrt(x * x + y * y + z * z) <= radius_um).astype(np.float32)


@pytest.mark.parametrize("rot", [(0, 0, 0), (90, 0, 0), (0, 90, 0), (30, 20, 0), (60, -40, 15)])
def test_anisotropic_sphere_renders_round(renderer, rot):
    """A sphere defined in µm on a grid 4x coarser in z is a disk from every side."""
    spacing = (2.0, 0.5, 0.5)
    r_um = 9.0
    shape = (13, 49, 49)                         # 24 µm cubes
    vol = lscem.Volume(_sphere(shape, spacing, r_um), spacing=spacing)
    size = 48
    view = lscem.View(size=(size, size), rotate=rot, zoom=0.75)
    f = renderer.render(vol, view, "mip")
    pix = f.geometry.pixel
    disk = f.image >= 0.5
    ys, xs = np.nonzero(disk)
    # the disk is centred and round: same extent along both axes, area pi r^2
    cy, cx = ys.mean(), xs.mean()
    assert abs(cy - (size - 1) / 2) < 0.6 and abs(cx - (size - 1) / 2) < 0.6
    area = disk.sum() * pix * pix
    assert area == pytest.approx(math.pi * r_um ** 2, rel=0.12)
    ext_x = (xs.max() - xs.min() + 1) * pix
    ext_y = (ys.max() - ys.min() + 1) * pix
    assert ext_x == pytest.approx(ext_y, abs=2.5 * pix)
    assert ext_x == pytest.approx(2 * r_um, abs=3 * pix)


def test_sphere_alpha_chord_lengths(runtime):
    """Alpha through a constant sphere: opacity 1 - exp(-sigma * chord), chord = 2 sqrt(r^2 - rho^2)."""
    spacing = (1.0, 1.0, 1.0)
    r_um = 12.0
    vol = lscem.Volume(_sphere((33, 33, 33), spacing, r_um), spacing=spacing)
    a_unit = 0.08
    sigma = -math.log(1 - a_unit)
    # opacity only above 0.5: a table with alpha 0 below u = 0.5, a_unit above
    table = np.array([[1, 1, 1, 0], [1, 1, 1, 0], [1, 1, 1, a_unit], [1, 1, 1, a_unit]])
    tf = lscem.TransferFunction(table, lo=-0.5, hi=1.0, unit=1.0)
    r = Renderer(runtime=runtime)
    view = lscem.View(size=(33, 33), step=0.25)
    f = r.render(vol, view, "alpha", tf=tf, ert=2.0)
    pix = f.geometry.pixel
    yy, xx = np.mgrid[0:33, 0:33]
    rho = np.hypot(yy - 16, xx - 16) * pix
    inside = rho < r_um - 2
    chord = 2 * np.sqrt(np.maximum(r_um ** 2 - rho ** 2, 0))
    expected = 1 - np.exp(-sigma * chord)
    # the sampled boundary of a voxelised sphere is within ~1 voxel of the true one
    err = np.abs(f.partial[..., 3] - expected)[inside]
    dalpha = sigma * np.exp(-sigma * chord[inside]) * 2.0     # d(alpha)/dL * 2 voxel lengths
    assert np.all(err <= dalpha + 1e-3)
    assert f.partial[16, 16, 3] == pytest.approx(1 - math.exp(-sigma * 2 * r_um), abs=0.03)
