"""Tests of lscem.phantom: the LSCEM-like epithelium volume and the sphere."""

from __future__ import annotations

import importlib
import math

import numpy as np
import pytest

from scipy import ndimage as ndi

from lscem.phantom import (PHANTOM_SHAPE, PHANTOM_SPACING, PHANTOM_VERSION, phantom, phantom_slice,
                           sphere)

ph = importlib.import_module("lscem.phantom")  # the module (lscem.phantom is the function)

# small but not tiny: 128 x 128 px at 0.5 um is 64 um, several cells across
SHAPE = (12, 128, 128)


@pytest.fixture(scope="module")
def vol() -> np.ndarray:
    return phantom(SHAPE, seed=3)


# the default depth (40 slices x 3 um) on a smaller field of view: 128 x 128 um
DEEP = (40, 256, 256)


@pytest.fixture(scope="module")
def deep() -> np.ndarray:
    return phantom(DEEP, seed=0)


def test_defaults():
    assert PHANTOM_SPACING == (3.0, 0.5, 0.5)
    assert PHANTOM_SHAPE == (40, 1024, 1024)
    assert PHANTOM_VERSION == 2 and isinstance(PHANTOM_VERSION, int)
    assert "PHANTOM_VERSION" in ph.__all__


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
    # superficial and upper spinous layers (0 .. 33 um): every slice dimmer than the one above
    assert np.all(np.diff(means) < 0)


def test_mean_signal_falls_with_depth_as_documented(deep):
    # docs/phantom.md: attenuation exp(-d / L); the mean falls through the superficial layer,
    # the basal layer's dense bright nuclei give a local bump that stays below the surface
    # mean, and the lamina propria is the dimmest
    means = deep.reshape(DEEP[0], -1).mean(axis=1)
    assert np.all(np.diff(means[:10]) < 0)
    assert np.all(means[1:] < means[0])
    assert means[-6:].mean() < 0.4 * means[:6].mean()
    assert means[24:31].max() < 0.8 * means[0]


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


def _blob_count(img: np.ndarray, threshold: float = 200.0, sigma: float = 4.0) -> int:
    """Bright nucleus-sized blobs: local maxima of the Hessian's smaller negative eigenvalue.

    Lines (membranes, fibres) have one eigenvalue near zero and give no response; sigma
    4 px (2 um) matches nuclei of ~3 um radius; threshold in detector counts x px^2.
    """
    img = img.astype(np.float64)
    gyy = ndi.gaussian_filter(img, sigma, order=(2, 0))
    gxx = ndi.gaussian_filter(img, sigma, order=(0, 2))
    gxy = ndi.gaussian_filter(img, sigma, order=(1, 1))
    tr, det = gyy + gxx, gyy * gxx - gxy**2
    l2 = tr / 2 + np.sqrt(np.maximum(tr**2 / 4 - det, 0))  # the larger eigenvalue
    blob = np.maximum(-l2, 0) * sigma**2
    return int(((blob == ndi.maximum_filter(blob, size=9)) & (blob > threshold)).sum())


def test_nucleus_density_rises_from_superficial_to_basal_and_is_low_in_lamina_propria(deep):
    sup = np.mean([_blob_count(deep[k]) for k in range(0, 6)])  # 0 .. 15 um: superficial
    basal = max(_blob_count(deep[k]) for k in range(24, 31))  # 72 .. 90 um: basal rows on the BM
    lp = np.mean([_blob_count(deep[k]) for k in range(35, 40)])  # 105 .. 117 um: lamina propria
    assert basal > 3 * sup
    assert lp < 0.25 * basal


def _plateaus(img: np.ndarray) -> int:
    """Cells of a noise-free slice: connected flat regions (constant cytoplasm per cell)."""
    gy, gx = np.gradient(img.astype(np.float64))
    lab, n = ndi.label(np.hypot(gy, gx) < 1e-3 * img.mean())
    sizes = ndi.sum(np.ones(img.shape), lab, np.arange(1, n + 1))
    return int((sizes >= 40).sum())  # >= 10 um^2


def test_lateral_cell_size_falls_with_depth(monkeypatch):
    # cells per area on the noise-free image (no speckle, no shot noise): cytoplasm is
    # constant within a cell, so each cell's cytoplasm is a flat plateau
    monkeypatch.setattr(ph, "_SPECKLE_SHAPE", 1e12)
    state = ph._state(DEEP, PHANTOM_SPACING, 0)
    ny, nx = DEEP[1:]

    def cells(k):
        return _plateaus(ph._expected_photons(k, DEEP, PHANTOM_SPACING, state)[:ny, :nx])

    superficial = np.mean([cells(k) for k in (0, 1, 2)])  # 0 .. 6 um
    spinous = np.mean([cells(k) for k in (16, 18, 20)])  # 48 .. 60 um: deep spinous
    assert spinous > 1.5 * superficial


def _elongations(img: np.ndarray, min_px: int = 20) -> np.ndarray:
    """Major / minor axis ratio of the bright connected structures (top 3 % of pixels)."""
    s = ndi.gaussian_filter(img.astype(np.float64), 1.0)
    lab, n = ndi.label(s > np.percentile(s, 97))
    out = []
    for i, sl in enumerate(ndi.find_objects(lab), 1):
        yy, xx = np.nonzero(lab[sl] == i)
        if yy.size < min_px:
            continue
        w = np.linalg.eigvalsh(np.cov(np.stack([yy, xx]).astype(float)))
        out.append(math.sqrt(w[1] / max(w[0], 1e-9)))
    return np.array(out)


def test_lamina_propria_has_elongated_fibres(deep):
    for k in (36, 39):  # 108 and 117 um: below every rete ridge
        el = _elongations(deep[k])
        assert el.size >= 10
        assert np.median(el) > 4  # fibres, not round cells
    # the superficial layer's bright structures are a membrane net, not isolated fibres,
    # and the basal layer's are round nuclei
    assert np.median(_elongations(deep[27])) < np.median(_elongations(deep[39]))


def test_basement_membrane_has_papillae():
    state = ph._state(DEEP, PHANTOM_SPACING, 0)
    bm = np.asarray(state.bm0)
    assert bm.max() - bm.min() > 30  # dome papillae between rete ridges
    assert 80 < bm.mean() < 95  # compressed: the whole epithelium within ~100 um


def test_slice_at_mean_bm_depth_holds_epithelium_and_connective_tissue(deep):
    # image-measured: at the mean BM depth the basal layer (dense bright nuclei) is bright
    # and the connective tissue of papillae / below the ridges is dark
    state = ph._state(DEEP, PHANTOM_SPACING, 0)
    k = int(round(float(np.mean(state.bm0)) / PHANTOM_SPACING[0]))
    loc = ndi.uniform_filter(deep[k].astype(np.float64), 21)  # 10 um windows
    ref = deep[k - 4].mean()  # a spinous slice just above
    assert (loc > 1.2 * ref).mean() > 0.15  # basal epithelium
    assert (loc < 0.6 * ref).mean() > 0.05  # connective tissue
    # and the model agrees: some of the slice is above, some below the local BM
    depth = k * PHANTOM_SPACING[0]
    assert 0.05 < (np.asarray(state.bm0) < depth).mean() < 0.95


def test_running_mip_changes_at_every_slice(deep):
    # the running MIP of slices 0..k (window 0..4095 -> 0..255) keeps changing down to the
    # last slice: deep bright structures show through the sparse superficial layers
    to8 = np.clip(np.rint(deep.astype(np.float64) * (255 / 4095)), 0, 255)
    run = to8[0]
    for k in range(1, DEEP[0]):
        new = np.maximum(run, to8[k])
        assert ((new - run) >= 2).mean() >= 0.005, f"running MIP stalls at slice {k}"
        run = new
    assert (run == 255).mean() < 0.01
    assert (run == 0).mean() < 0.05


def test_running_mip_changes_through_structure_not_noise(monkeypatch):
    # the same without speckle and shot noise (expected photons): structure alone
    monkeypatch.setattr(ph, "_SPECKLE_SHAPE", 1e12)
    state = ph._state(DEEP, PHANTOM_SPACING, 0)
    scale = ph._FULL_SCALE_FRACTION * 4095 / ph._PEAK_PHOTONS
    run = None
    for k in range(DEEP[0]):
        lam = ph._expected_photons(k, DEEP, PHANTOM_SPACING, state)[:DEEP[1], :DEEP[2]]
        e = np.clip(np.rint(np.minimum(lam * scale, 4095) * (255 / 4095)), 0, 255)
        if run is not None:
            assert ((np.maximum(run, e) - run) >= 2).mean() >= 0.005, k
            run = np.maximum(run, e)
        else:
            run = e


@pytest.mark.parametrize("k", [0, 13, 27, 39])
def test_deep_slice_equals_volume_slice(deep, k):
    np.testing.assert_array_equal(phantom_slice(k, DEEP), deep[k])


def test_deep_slice_equals_volume_slice_uint8_other_spacing():
    shape, spacing = (30, 50, 70), (4.0, 0.6, 0.8)  # 120 um deep, other block size
    v = phantom(shape, seed=5, dtype=np.uint8, spacing=spacing)
    for k in (0, 11, 20, 29):
        np.testing.assert_array_equal(
            phantom_slice(k, shape, seed=5, dtype=np.uint8, spacing=spacing), v[k])


def test_shot_noise_is_poisson_like():
    shape, spacing = (1, 128, 128), PHANTOM_SPACING
    lam = ph._expected_photons(0, shape, spacing, ph._state(shape, spacing, 0))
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


def test_bench_phantom_row_and_record_version():
    from lscem.bench import records
    from lscem.bench.benchmarks import PhantomBench
    from lscem.bench.lifecycle import run_benchmark

    e = run_benchmark(PhantomBench(shape=(40, 64, 64)), reps=1, warmup=0)
    assert e["status"] == "ok", e.get("error") or e.get("validation")
    assert e["kind"] == "phantom" and e["name"].startswith("phantom build/")
    assert e["params"]["phantom_version"] == PHANTOM_VERSION == e["phantom_version"]
    assert e["params"]["slices"] == [0, 13, 26, 39]
    assert e["median"] > 0 and e["slices_per_s"] > 0 and e["volume_s"] > 0
    rec = records.new_record("tiny", device={}, native={}, settings={})
    assert rec["phantom_version"] == PHANTOM_VERSION
