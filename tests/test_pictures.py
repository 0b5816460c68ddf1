"""The pictures lscem shows a person (lscem.pictures), against closed forms and NumPy.

The depth code is checked end to end on a volume whose answer is known: two bright balls
at known depths, rendered as a MIP from above; each ball's pixels must carry the colour
of its own depth, from the kernel's depth channel through RayGeometry.sample_z.
"""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

import lscem
from lscem import cli
from lscem.outputs import display_u8
from lscem.phantom import sphere
from lscem.pictures import (DEPTH_STOPS, depth_colors, depth_coded, montage, side_view,
                            with_depth_axis, with_depth_legend)


def test_depth_colors_hit_their_stops_and_stay_bright():
    for frac, rgb in DEPTH_STOPS:
        np.testing.assert_allclose(depth_colors(np.array(frac)), rgb, atol=1e-6)
    f = np.linspace(0, 1, 101)
    c = depth_colors(f)
    assert c.shape == (101, 3)
    # the brightness of a pixel (its largest channel) is the image's whatever its depth
    np.testing.assert_allclose(c.max(axis=1), 1.0, atol=1e-6)
    # neighbouring depths get different colours: the code is injective along the scale
    assert (np.abs(np.diff(c, axis=0)).sum(axis=1) > 0).all()
    np.testing.assert_array_equal(depth_colors(np.array([np.nan])), [[0, 0, 0]])
    np.testing.assert_allclose(depth_colors(np.array([-1.0, 2.0])), [DEPTH_STOPS[0][1],
                                                                     DEPTH_STOPS[-1][1]], atol=1e-6)


def test_depth_coded_brightness_is_the_grey_picture():
    rng = np.random.default_rng(0)
    img = rng.uniform(0, 4095, (20, 30))
    z = rng.uniform(0, 100, (20, 30))
    z[0, :5] = np.nan
    rgb = depth_coded(img, z, (0, 4095), (0, 100))
    grey = display_u8(img, (0, 4095)).astype(float)
    bright = rgb.max(axis=2).astype(float)
    ok = np.isfinite(z)
    assert np.abs(bright[ok] - grey[ok]).max() <= 1
    assert not rgb[0, :5].any()                    # no sample: black
    with pytest.raises(ValueError, match="depth range"):
        depth_coded(img, z, (0, 4095), (5, 5))
    with pytest.raises(ValueError, match="one shape"):
        depth_coded(img, z[:, :3], (0, 4095), (0, 100))


def test_legend_keeps_the_image_and_shows_the_scale():
    rgb = np.full((64, 200, 3), 77, np.uint8)
    out = with_depth_legend(rgb, (0, 117))
    assert out.shape[1] == 200 and out.shape[0] > 64
    np.testing.assert_array_equal(out[:64], rgb)
    strip = out[64:].astype(int)
    # the colour bar: a row whose colours run from the first stop to the last
    row = strip[np.argmax((strip.max(axis=2) > 200).sum(axis=1))]
    lit = row[row.max(axis=1) > 200]
    first, last = np.array(DEPTH_STOPS[0][1]) * 255, np.array(DEPTH_STOPS[-1][1]) * 255
    assert np.abs(lit[0] - first).max() < 40 and np.abs(lit[-1] - last).max() < 40


def test_side_view_is_the_thin_slab_max_per_slice():
    rng = np.random.default_rng(1)
    data = rng.integers(0, 4096, (7, 50, 40)).astype(np.uint16)
    sec = side_view(data, 4, (3.0, 0.5, 0.5), (0, 4095), total=7, row=20, half_um=2.0)
    assert sec.shape == (7 * 6, 40)                # 3 um slices in 0.5 um pixels: 6 rows
    ref = display_u8(data[:4, 16:25].max(axis=1), (0, 4095))
    for k in range(4):
        for r in range(6):
            np.testing.assert_array_equal(sec[6 * k + r], ref[k])
    assert not sec[4 * 6:].any()                   # slices still to come: black
    axis = with_depth_axis(sec, 3.0, 6, 4)
    assert axis.shape[0] > sec.shape[0] and axis.shape[1] > sec.shape[1]
    with pytest.raises(ValueError):
        side_view(data, 8, (3.0, 0.5, 0.5), (0, 4095))


def test_a_thin_side_view_is_enlarged_before_its_axis_is_drawn():
    """25 slices of 147 pixels, 2 rows each: the axis is drawn on the section enlarged by
    whole pixels, which the picture shows as blocks of the section's own pixels."""
    from lscem.pictures import SIDE_MIN_ROWS

    rng = np.random.default_rng(2)
    sec = rng.integers(1, 255, (50, 147)).astype(np.uint8)
    axis = with_depth_axis(sec, 0.39, 2, 25)
    k = -(-SIDE_MIN_ROWS // 50)                      # 4
    assert axis.shape[0] >= SIDE_MIN_ROWS and axis.shape[1] >= 147 * k
    body = axis[axis.shape[0] - 50 * k:, axis.shape[1] - 147 * k:]
    np.testing.assert_array_equal(body, np.repeat(np.repeat(sec, k, axis=0), k, axis=1))
    big = rng.integers(1, 255, (240, 1024)).astype(np.uint8)     # the demo's: as it was
    assert with_depth_axis(big, 3.0, 6, 40).shape[0] < 240 + 40


def test_montage_lays_rows_to_one_width():
    a = np.zeros((100, 100), np.uint8)
    b = np.full((50, 200, 3), 255, np.uint8)
    wide = np.full((20, 400), 128, np.uint8)
    m = montage([[(a, "a"), (b, "b")], [(wide, "wide")]], height=120)
    assert m.ndim == 3 and m.shape[2] == 3
    # first row: 120 + 480 px wide plus gaps; the second row scaled to the same width
    assert m.shape[1] == 120 + 480 + 8 + 2 * 8
    assert (m == 255).all(axis=2).sum() >= 0.9 * 480 * 120


def test_render_depth_png_colours_each_ball_by_its_depth(tmp_path):
    """Two balls at 9 um and 45 um below slice 0 of a 0..57 um stack: in the MIP's
    depth-coded PNG each ball's centre carries the colour of its depth."""
    spacing = (3.0, 1.0, 1.0)
    shape = (20, 40, 80)
    left = sphere(shape, spacing, 6.0, center_um=(9.0, 20.0, 20.0))
    right = sphere(shape, spacing, 6.0, center_um=(45.0, 20.0, 60.0))
    vol = ((left + 0.5 * right) * 4000).astype(np.uint16)
    p = tmp_path / "balls.npy"
    np.save(p, vol)
    out = tmp_path / "m.png"
    code = cli.main(["render", str(p), "--spacing", "3,1,1", "--size", "80x40", "-o", str(out),
                     "--mode", "mip", "--window", "0,4000"])
    assert code == 0
    with Image.open(tmp_path / "m-depth.png") as im:
        rgb = np.asarray(im.convert("RGB")).astype(float)
    assert rgb.shape[1] == 80 and rgb.shape[0] > 40
    zmax = (shape[0] - 1) * spacing[0]
    for (y, x), z, level in (((20, 20), 9.0, 1.0), ((20, 60), 45.0, 0.5)):
        # the first sample at the ball's top holds the max: the top of the ball, not
        # its centre, along the ray; nearest-voxel balls of radius 6 um reach 2 slices up
        want = depth_colors(np.array((z - 6.0) / zmax)) * level * 255
        np.testing.assert_allclose(rgb[y, x], want, atol=8)
    # and the frame's own numbers: the depth channel names the ball's top slice
    f = lscem.Renderer().render(lscem.Volume(vol, spacing), lscem.View(size=(80, 40)), "mip")
    z_um = f.geometry.sample_z(f.depth) * spacing[0]
    assert z_um[20, 20] == pytest.approx(3.0, abs=1e-3) and z_um[20, 60] == pytest.approx(39.0, abs=1e-3)
