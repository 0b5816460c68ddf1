"""Tests of lscem.phantom: the LSCEM-like epithelium volume and the sphere."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lscem.phantom import PHANTOM_SHAPE, PHANTOM_SPACING, phantom, phantom_slice, sphere

# small but not tiny: 128 x 128 px at 0.5 um is 64 um, several cells across
SHAPE = (12, 128, 128)


@pytest.fixture(scope="module")
def vol() -> np.ndarray:
    return phantom(SHAPE, seed=3)


def test_defaults():
    assert PHANTOM_SPACING == (3.0, 0.5, 0.5)
    assert PHANTOM_SHAPE == (40, 1024, 1024)


def test_shape_dtype_and_12_bit_range(vol):
    assert vol.shape == SHAPE
    assert vol.dtype == np.uint16
    assert vol.max() <= 4095
    # the bright structures do get near the top of the range, not clipped everywhere
    assert vol.max() > 2000
    assert (vol == 4095).mean() < 0.01


def test_deterministic_for_seed(vol):
    again = phantom(SHAPE, seed=3)
    np.testing.assert_array_equal(vol, again)
    other = phantom(SHAPE, seed=4)
    assert not np.array_equal(vol, other)


@pytest.mark.parametrize("k", [0, 5, SHAPE[0] - 1, -1])
def test_slice_equals_volume_slice(vol, k):
    np.testing.assert_array_equal(phantom_slice(k, SHAPE, seed=3), vol[k])


def test_slice_equals_volume_slice_other_dtype_and_spacing():
    shape, spacing = (4, 40, 60), (2.0, 0.7, 0.4)  # not a multiple of the block size
    v = phantom(shape, seed=1, dtype=np.float32, spacing=spacing)
    for k in range(shape[0]):
        np.testing.assert_array_equal(phantom_slice(k, shape, seed=1, dtype=np.float32, spacing=spacing), v[k])


def test_slice_index_out_of_range():
    with pytest.raises(IndexError):
        phantom_slice(SHAPE[0], SHAPE)


@pytest.mark.parametrize(
    ("dtype", "top"),
    [(np.uint8, 255), (np.float32, 1.0)],
)
def test_other_dtypes_are_scaled_12_bit(vol, dtype, top):
    v = phantom(SHAPE, seed=3, dtype=dtype)
    assert v.dtype == dtype
    assert v.min() >= 0 and v.max() <= top
    # the same counts, rescaled
    ref = vol.astype(np.float64) / 4095 * top
    tol = 0.5 if dtype == np.uint8 else 1e-6
    assert np.abs(v.astype(np.float64) - ref).max() <= tol


def test_bits_sets_full_scale():
    v = phantom((2, 64, 64), bits=8)
    assert v.dtype == np.uint16
    assert v.max() <= 255 and v.max() > 100


def test_depth_attenuation(vol):
    means = vol.reshape(SHAPE[0], -1).mean(axis=1)
    assert means[-3:].mean() < 0.8 * means[:3].mean()
    # broadly monotone: every slice dimmer than the one four slices shallower
    assert np.all(means[4:] < means[:-4])


def test_membranes_and_nuclei_make_a_structured_histogram(vol):
    s = vol[0].astype(np.float64)
    p5, p50, p99 = np.percentile(s, [5, 50, 99])
    # dim cytoplasm, bright membranes / nuclei well above the median
    assert p99 > 2.0 * p50 > 0
    assert p50 > p5
    # many distinct values, not a binary image
    assert np.unique(vol[0]).size > 200
    # structure, not just noise: neighbouring pixels are correlated
    a = s - s.mean()
    corr = (a[:, 1:] * a[:, :-1]).mean() / a.var()
    assert corr > 0.5


def test_cells_grow_with_depth():
    # autocorrelation length (first zero crossing along x) grows with depth
    shape = (40, 64, 256)
    first, last = phantom_slice(0, shape).astype(float), phantom_slice(39, shape).astype(float)

    def corr_length(img):
        a = img - img.mean(axis=1, keepdims=True)
        f = np.fft.rfft(a, axis=1)
        ac = np.fft.irfft(np.abs(f) ** 2, axis=1).mean(axis=0)
        return int(np.argmax(ac < 0))

    assert corr_length(last) > 1.5 * corr_length(first)


def test_shot_noise_is_poisson_like():
    import importlib

    ph = importlib.import_module("lscem.phantom")   # the module (lscem.phantom is the function)

    shape, spacing = (1, 128, 128), PHANTOM_SPACING
    lam = ph._expected_photons(0, shape, spacing, ph._cells(shape, spacing, 0))
    photons = ph._noisy_photons(lam.copy(), 0, 0)
    resid = photons - lam
    # Poisson: variance equals the mean
    assert abs(resid.var() / lam.mean() - 1) < 0.1
    assert abs(resid.mean()) < 0.05 * math.sqrt(lam.mean())


@pytest.mark.parametrize(
    "kwargs",
    [
        {"shape": (0, 10, 10)},
        {"shape": (2, 10)},
        {"spacing": (0.0, 1.0, 1.0)},
        {"spacing": (1.0, float("nan"), 1.0)},
        {"dtype": np.int32},
        {"bits": 17},
    ],
)
def test_invalid_arguments(kwargs):
    kwargs.setdefault("shape", (2, 16, 16))
    with pytest.raises(ValueError):
        phantom(**kwargs)


def test_full_size_is_fast_enough():
    # one full-size 1024 x 1024 slice; the whole default volume is 40 of these
    import time

    t0 = time.perf_counter()
    s = phantom_slice(20)
    dt = time.perf_counter() - t0
    assert s.shape == (1024, 1024)
    assert dt < 2.0, f"one 1024x1024 slice took {dt:.2f} s"


@pytest.mark.parametrize(
    ("shape", "spacing", "radius"),
    [
        ((40, 40, 40), (1.0, 1.0, 1.0), 15.0),
        ((30, 120, 120), (3.0, 0.5, 0.5), 25.0),  # anisotropic
    ],
)
def test_sphere_volume(shape, spacing, radius):
    ball = sphere(shape, spacing, radius)
    assert ball.dtype == np.float32
    assert set(np.unique(ball)) <= {0.0, 1.0}
    expected = 4.0 / 3.0 * math.pi * radius**3 / math.prod(spacing)
    assert abs(ball.sum() / expected - 1) < 0.03


def test_sphere_is_round_in_physical_space():
    spacing = (3.0, 0.5, 0.5)
    ball = sphere((30, 120, 120), spacing, 20.0)
    zs, ys, xs = np.nonzero(ball)
    extent = [(c.max() - c.min() + 1) * d for c, d in zip((zs, ys, xs), spacing)]
    # diameters along each axis agree within one voxel
    assert abs(extent[0] - 40) <= spacing[0] + 1e-9
    assert abs(extent[1] - 40) <= 2 * spacing[1] + 1e-9
    assert abs(extent[2] - 40) <= 2 * spacing[2] + 1e-9


def test_sphere_center_and_dtype():
    ball = sphere((10, 10, 10), (1.0, 1.0, 1.0), 1.0, center_um=(0.0, 0.0, 0.0), dtype=np.uint8)
    assert ball.dtype == np.uint8
    assert ball[0, 0, 0] == 1 and ball[1, 0, 0] == 1 and ball[1, 1, 0] == 0
    assert ball.sum() == 4  # the centre and its three in-volume neighbours
    with pytest.raises(ValueError):
        sphere((4, 4, 4), (1, 1, 1), -1.0)
