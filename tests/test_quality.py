"""The online quality monitor and motion correction (lscem.quality).

References are independent of the code under test: sub-pixel shifts made in Fourier space
(``scipy.ndimage.fourier_shift``) or by whole-pixel ``np.roll``, blob centroids
(``scipy.ndimage.center_of_mass``), Gaussian noise of a known sigma, the motionless
phantom's NumPy MIP, and slices blurred, saturated or shifted on purpose.  The phantom
is 40x512x512 (a 256 µm field): on smaller fields the phantom's successive slices do not
register reliably (docs/quality.md gives the measurements, 1024² included).
"""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest
from scipy import ndimage

from lscem.phantom import phantom
from lscem.quality import (WARNING_KINDS, MotionCorrector, QualityMonitor, Thresholds,
                           apply_shift, check, estimate_shift, focus_measure, inject_motion,
                           noise_sigma, parse_motion, slice_metrics, snr_of)

SHAPE = (40, 512, 512)
BITS = 12


@pytest.fixture(scope="module")
def stack():
    return phantom(SHAPE)


@pytest.fixture(scope="module")
def clean_rows(stack):
    """The monitor's rows of the clean phantom, every slice."""
    with QualityMonitor(bits=BITS, maxsize=SHAPE[0]) as mon:
        for k, s in enumerate(stack):
            assert mon.submit(k, 3.0 * k, s)
    return mon.rows, mon.summary()


def fourier_shifted(img, shift):
    """`img` with its content moved by `shift` (dy, dx) pixels, circularly, in Fourier space."""
    f = np.fft.fft2(np.asarray(img, np.float64))
    return np.fft.ifft2(ndimage.fourier_shift(f, shift)).real


def kinds(row):
    return {w["kind"] for w in row["warnings"]}


# --------------------------------------------------------------------------
# the shift
# --------------------------------------------------------------------------
@pytest.mark.parametrize("shift", [(0.3, -0.7), (-2.25, 1.6), (5.55, -3.1), (-0.05, 0.95),
                                   (-12.4, -7.65), (0.0, 0.0)])
@pytest.mark.parametrize("k", [0, 20, 39])
def test_a_slice_shifted_against_itself_is_recovered(stack, k, shift):
    """Within 0.1 px (measured: at most 0.05 on these slices, 512² and 256²), at the
    half-resolution registration (512²) and the full-resolution one (a 256² crop)."""
    for img in (stack[k], stack[k, 100:356, 50:306]):
        got = estimate_shift(img, fourier_shifted(img, shift))
        assert got == pytest.approx(shift, abs=0.1), (img.shape, got)
        assert all(type(v) is float for v in got)


def test_sign_convention_whole_pixels(stack):
    """The shift is the content's displacement: a slice rolled down 7 and left 4 rows
    gives (7, -4); apply_shift(moving, -shift) puts it back."""
    img = stack[12]
    moved = np.roll(img, (7, -4), axis=(0, 1))
    got = estimate_shift(img, moved)
    assert got == pytest.approx((7.0, -4.0), abs=0.05)
    back = apply_shift(moved, (-7, 4))
    inner = (slice(16, -16), slice(16, -16))
    np.testing.assert_array_equal(back[inner], img[inner])
    # the match: 1 for a copy, lower for the next slice, returned with the shift
    (_, match_self) = estimate_shift(img, moved, return_match=True)
    (_, match_next) = estimate_shift(img, stack[13], return_match=True)
    assert match_self > 0.99 and 0.05 < match_next < match_self


def test_flat_images_and_bad_input():
    flat = np.full((64, 64), 300, np.uint16)
    assert estimate_shift(flat, flat, return_match=True) == ((0.0, 0.0), 0.0)
    with pytest.raises(ValueError, match="differ in shape"):
        estimate_shift(np.zeros((8, 8)), np.zeros((8, 9)))
    with pytest.raises(ValueError, match="2-D"):
        estimate_shift(np.zeros((4, 4, 4)), np.zeros((4, 4, 4)))
    with pytest.raises(ValueError, match="upsample"):
        estimate_shift(flat, flat, upsample=0)
    with pytest.raises(ValueError, match="downsample"):
        estimate_shift(flat, flat, downsample=16)


def test_saturated_patch_does_not_pull_the_shift(stack):
    """A clipped patch in one slice only: with `saturation` masked, the shift against
    the slice before stays the structure's (measured 0.20 px, 0.16 without the patch);
    unmasked the patch pulls it (measured 237 px)."""
    a, b = stack[4].copy(), stack[5].copy()
    b[:160, :160] = 4095
    masked = estimate_shift(a, b, saturation=4095)
    assert np.hypot(*masked) < 0.5, masked
    assert np.hypot(*estimate_shift(a, b)) > 5


def test_injected_drift_between_successive_slices(stack):
    """Drift 1.5, -1.0 px per slice with a 1 px jitter: every one of the 39 successive
    pairs within 1.5 px of the injected step (measured: max 0.95 px, median 0.23 px at
    512²; max 0.28-0.36 px at 1024², docs/quality.md).  Looser than a slice against itself: the structure changes with depth
    (oblique membranes and fibres move in-plane from one slice to the next)."""
    moved, truth = inject_motion(stack, drift=(1.5, -1.0), jitter=1.0, seed=3)
    steps = np.diff(truth, axis=0)
    est = np.array([estimate_shift(moved[k - 1], moved[k]) for k in range(1, SHAPE[0])])
    err = np.abs(est - steps).max(axis=1)
    assert err.max() < 1.5, err
    assert np.median(err) < 0.5, err
    # the estimates follow the truth rather than any constant: the jitter is recovered
    assert np.corrcoef(est[:, 0], steps[:, 0])[0, 1] > 0.9


# --------------------------------------------------------------------------
# injected motion, correction, accumulation
# --------------------------------------------------------------------------
def test_inject_motion_moves_each_slice_by_its_truth():
    """A blob per slice: its centroid moves by truth[k] (within 0.02 px), truth[0] = 0,
    truth = k * drift + a seeded jitter of the asked std; dtype and range kept."""
    n, size = 12, 96
    yy, xx = np.mgrid[:size, :size]
    blob = 4000.0 * np.exp(-((yy - 40.0) ** 2 + (xx - 50.0) ** 2) / (2 * 4.0 ** 2))
    stack = np.repeat(np.rint(blob)[None].astype(np.uint16), n, axis=0)
    moved, truth = inject_motion(stack, drift=(0.8, -1.3), jitter=0.5, seed=9)
    assert moved.dtype == np.uint16 and moved.shape == stack.shape
    assert truth.shape == (n, 2) and np.all(truth[0] == 0)
    assert int(moved.max()) <= int(stack.max())
    c0 = np.array(ndimage.center_of_mass(stack[0].astype(float)))
    for k in range(n):
        c = np.array(ndimage.center_of_mass(moved[k].astype(float)))
        np.testing.assert_allclose(c - c0, truth[k], atol=0.02)
    jit = truth[1:] - np.arange(1, n)[:, None] * np.array([0.8, -1.3])
    assert 0.2 < jit.std() < 0.8
    again, truth2 = inject_motion(stack, drift=(0.8, -1.3), jitter=0.5, seed=9)
    np.testing.assert_array_equal(again, moved)
    np.testing.assert_array_equal(truth2, truth)
    with pytest.raises(ValueError, match="3-D"):
        inject_motion(stack[0])
    with pytest.raises(ValueError, match="jitter"):
        inject_motion(stack, jitter=-1)
    with pytest.raises(ValueError, match="drift"):
        inject_motion(stack, drift=(1.0,))


def test_motion_corrected_mip_is_closer_to_the_motionless_one(stack):
    """MIP (np.max over z) of the corrected moved stack against the motionless stack's
    MIP, over the interior (the border the motion uncovers, max |truth| + 2 px, left
    out): RMS 0.50 x that of the uncorrected MIP and normalised cross-correlation 0.83
    against 0.34 (measured at 512², drift 0.5, 0.3 px per slice, jitter 1 px; the
    cumulative shift within 1.3 px of the truth after 39 pairs)."""
    moved, truth = inject_motion(stack, drift=(0.5, 0.3), jitter=1.0, seed=0)
    mc = MotionCorrector()
    fixed = []
    for k in range(SHAPE[0]):
        step = None if k == 0 else estimate_shift(moved[k - 1], moved[k])
        out, cum = mc.correct(moved[k], step)
        assert out.dtype == moved.dtype
        fixed.append(out)
    assert mc.count == SHAPE[0] and mc.cumulative == mc.history[-1]
    # the cumulative shift follows the truth (the structure's own drift adds up)
    assert np.abs(np.array(mc.history) - truth).max() < 3.0
    m = int(np.ceil(np.abs(truth).max())) + 2
    inner = (slice(m, -m), slice(m, -m))
    ref = stack.max(axis=0)[inner].astype(float)

    def rms(s):
        return float(np.sqrt(np.mean((s.max(axis=0)[inner].astype(float) - ref) ** 2)))

    def ncc(s):
        a = s.max(axis=0)[inner].astype(float)
        a, b = a - a.mean(), ref - ref.mean()
        return float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum()))

    fixed = np.stack(fixed)
    assert rms(fixed) < 0.7 * rms(moved), (rms(fixed), rms(moved))
    assert ncc(fixed) > 0.7 and ncc(fixed) > ncc(moved) + 0.3, (ncc(fixed), ncc(moved))


def test_apply_shift_keeps_dtype_range_and_matches_a_roll():
    rng = np.random.default_rng(2)
    img = np.rint(ndimage.gaussian_filter(rng.random((80, 90)), 2) * 4095).astype(np.uint16)
    out = apply_shift(img, (3.0, -5.0))
    assert out.dtype == np.uint16 and out.shape == img.shape
    np.testing.assert_array_equal(out[3:, :-5], img[:-3, 5:])
    # uncovered border: the nearest edge pixel
    np.testing.assert_array_equal(out[:3, 10], np.full(3, img[0, 15]))
    # sub-pixel: never outside the input's range (a 12-bit slice stays 12-bit)
    sharp = np.zeros((32, 32), np.uint16)
    sharp[10:20, 10:20] = 4095
    s = apply_shift(sharp, (0.5, 0.25))
    assert s.min() >= 0 and s.max() <= 4095 and 0 < s[10, 12] < 4095 and s[9, 12] == 0
    f = apply_shift(img.astype(np.float32), (0.5, 0.0))
    assert f.dtype == np.float32
    z = apply_shift(img, (0, 0))
    np.testing.assert_array_equal(z, img)
    assert z is not img
    with pytest.raises(ValueError, match="two numbers"):
        apply_shift(img, 3.0)


def test_motion_corrector_adds_successive_shifts():
    mc = MotionCorrector()
    assert mc.add(None) == (0.0, 0.0)
    assert mc.add((1.5, -0.5)) == (1.5, -0.5)
    assert mc.add([0.25, 0.5]) == (1.75, 0.0)
    assert mc.history == [(0.0, 0.0), (1.5, -0.5), (1.75, 0.0)] and mc.count == 3
    mc.reset()
    assert mc.cumulative == (0.0, 0.0) and mc.count == 0
    with pytest.raises(ValueError, match="finite"):
        mc.add((float("nan"), 0))


def test_parse_motion():
    assert parse_motion("0.5,0.3") == ((0.5, 0.3), 0.0)
    assert parse_motion(" -1, 2 ,0.25") == ((-1.0, 2.0), 0.25)
    for bad, what in (("1", "expected DY,DX"), ("1,2,3,4", "expected"), ("1,,2", "expected"),
                      ("a,2", "DY 'a' is not a number"), ("1,inf", "DX must be finite"),
                      ("1,2,-0.5", "JITTER must be >= 0")):
        with pytest.raises(ValueError, match=what):
            parse_motion(bad)


# --------------------------------------------------------------------------
# metrics
# --------------------------------------------------------------------------
def test_noise_sigma_of_known_gaussian_noise():
    """A smooth image plus Gaussian noise of sigma 20: within 3 % (measured 0.4 %)."""
    rng = np.random.default_rng(0)
    base = ndimage.gaussian_filter(rng.random((512, 512)), 8) * 3000 + 500
    noisy = base + rng.normal(0, 20.0, base.shape)
    assert noise_sigma(noisy) == pytest.approx(20.0, rel=0.03)
    assert noise_sigma(np.full((16, 16), 7.0)) == 0.0


def test_focus_ignores_the_gain_and_falls_with_blur(stack):
    img = stack[15].astype(np.float32)
    f = focus_measure(img)
    assert focus_measure(0.25 * img) == pytest.approx(f, rel=1e-5)
    blurred = [focus_measure(ndimage.gaussian_filter(img, s)) for s in (1, 2, 3)]
    assert f > blurred[0] > blurred[1] > blurred[2] and blurred[2] < 0.05 * f
    assert focus_measure(np.zeros((8, 8))) == 0.0


def test_snr_of_noise_alone_is_near_zero(stack):
    rng = np.random.default_rng(1)
    noise = rng.poisson(40.0, (256, 256)).astype(np.uint16)
    assert snr_of(noise, noise_sigma(noise)) < 0.3
    assert snr_of(stack[10], noise_sigma(stack[10])) > 3.0
    assert snr_of(np.full((8, 8), 5, np.uint16), 0.0) == 0.0


def test_slice_metrics_fields_are_json_ready(stack):
    m = slice_metrics(stack[7], bits=BITS, pixel_um=(0.5, 0.25), previous=stack[6])
    json.dumps(m, allow_nan=False)
    assert m["shift_um"] == [m["shift_px"][0] * 0.5, m["shift_px"][1] * 0.25]
    assert m["shift_abs_um"] == pytest.approx(np.hypot(*m["shift_um"]))
    assert 0 < m["shift_match"] <= 1
    assert m["mean"] == pytest.approx(float(stack[7].mean()))
    assert m["saturated"] == np.count_nonzero(stack[7] >= 4095) / stack[7].size
    assert set(m["ms"]) == {"shift", "mean", "focus", "noise", "snr", "saturated", "total"}
    first = slice_metrics(stack[0], bits=BITS)
    assert first["shift_px"] is None and first["shift_um"] is None
    known = slice_metrics(stack[7], bits=BITS, previous=stack[6], known_shift=(1.0, -2.0))
    assert known["shift_px"] == [1.0, -2.0] and known["shift_match"] is None
    with pytest.raises(ValueError, match="bits"):
        slice_metrics(stack[0], bits=0)
    with pytest.raises(ValueError, match="pixel_um"):
        slice_metrics(stack[0], bits=BITS, pixel_um=(0.5, -1))


# --------------------------------------------------------------------------
# thresholds and warnings
# --------------------------------------------------------------------------
def test_defaults_are_quiet_on_the_clean_phantom(clean_rows):
    """No warning on any of the 40 clean slices (measured at 512² and 1024²: largest
    shift 0.54 / 0.23 µm, focus never below 0.91 / 0.87 x its running median, saturated
    at most 0.042 / 0.038 %, SNR at least 3.71 / 3.66; docs/quality.md)."""
    rows, summary = clean_rows
    assert [r["index"] for r in rows] == list(range(SHAPE[0]))
    assert [r for r in rows if r["warnings"]] == []
    assert all(summary["warnings"][k]["count"] == 0 for k in WARNING_KINDS)
    t = Thresholds()
    assert summary["metrics"]["shift_abs_um"]["max"] < 0.5 * t.max_shift_um
    assert summary["metrics"]["saturated"]["max"] < 0.2 * t.max_saturated
    assert summary["metrics"]["snr"]["min"] > 1.5 * t.min_snr


def test_flags_fire_on_slices_made_bad_on_purpose(stack):
    """Blurred (Gaussian of 3 px, and of 1.5 px), 5 % of the pixels saturated, a probe
    jump of 4.7 µm, a frame of noise alone: each flagged with its kind, and nothing else
    is (but the slice registered against the noise frame)."""
    bad = stack.copy()
    bad[10] = np.rint(ndimage.gaussian_filter(stack[10].astype(np.float32), 3))
    bad[15] = np.rint(ndimage.gaussian_filter(stack[15].astype(np.float32), 1.5))
    rng = np.random.default_rng(1)
    flat = bad[20].reshape(-1)
    flat[rng.choice(flat.size, int(0.05 * flat.size), replace=False)] = 4095
    # the probe jumps by (8, -5) px = 4.7 µm between slices 29 and 30, then stays
    bad[30:] = np.stack([apply_shift(s, (8.0, -5.0), mode="reflect") for s in stack[30:]])
    bad[36] = rng.poisson(4, SHAPE[1:]) * 9
    with QualityMonitor(bits=BITS, maxsize=SHAPE[0]) as mon:
        for k in range(SHAPE[0]):
            mon.submit(k, 3.0 * k, bad[k])
    rows = mon.rows
    flagged = {r["index"]: kinds(r) for r in rows if r["warnings"]}
    assert "focus" in flagged.pop(10) and "focus" in flagged.pop(15)
    assert flagged.pop(20) == {"saturated"}
    assert flagged.pop(30) == {"motion"}
    assert "snr" in flagged.pop(36)
    flagged.pop(37, None)       # the noise frame's successor: registered against noise
    assert flagged == {}, flagged
    msg = next(w for w in rows[30]["warnings"] if w["kind"] == "motion")
    # counted from 1 with the depth, as lscem acquire's lines
    assert msg["message"] == "slice 31 (z 90.0 µm) moved 4.7 µm against slice 30 (limit 3 µm)"
    assert msg["value"] == pytest.approx(np.hypot(4.0, 2.5), abs=0.3) and msg["limit"] == 3.0
    s = mon.summary()
    assert s["warnings"]["saturated"] == {"count": 1, "slices": [20]}
    assert s["warnings"]["motion"]["slices"][0] == 30
    json.dumps(s, allow_nan=False)
    json.dumps(rows, allow_nan=False)


def test_focus_reference_skips_flagged_slices():
    """A lasting loss of focus stays flagged: flagged slices do not enter the median."""
    hist = []
    t = Thresholds(focus_window=3)
    for k, f in enumerate([1.0, 1.1, 0.9, 0.3, 0.3, 0.3, 0.3, 1.0]):
        row = {"index": k, "focus": f}
        row["warnings"] = t.check(row, hist)
        hist.append(row)
    assert [bool(r["warnings"]) for r in hist] == [False, False, False, True, True, True, True,
                                                   False]
    assert "0.30 x the median of the previous 3 slice(s)" in hist[3]["warnings"][0]["message"]
    # with the check off nothing fires
    assert check({"focus": 0.0}, hist, Thresholds(focus_ratio=None)) == []


def test_thresholds_parse():
    t = Thresholds.parse("shift=3,focus=0.5,saturated=0.01,snr=2")
    assert (t.max_shift_um, t.focus_ratio, t.max_saturated, t.min_snr) == (3.0, 0.5, 0.01, 2.0)
    t = Thresholds.parse(" shift = 6 , snr=off, focus_window=4 ")
    assert t.max_shift_um == 6.0 and t.min_snr is None and t.focus_window == 4
    assert t.focus_ratio == Thresholds().focus_ratio
    assert Thresholds.parse("") == Thresholds() == Thresholds.parse(None)
    assert Thresholds.parse("max_saturated=0.2").max_saturated == 0.2
    for bad, what in (("shfit=3", "unknown threshold 'shfit'"),
                      ("shift", "threshold 'shift': expected KEY=VALUE"),
                      ("shift=abc", r"threshold shift='abc': not a number"),
                      ("snr=-1", "snr='-1': must be a finite number >= 0"),
                      ("saturated=2", "saturated='2': must be in 0..1"),
                      ("focus=nan", "focus='nan': must be a finite number"),
                      ("focus_window=2.5", "focus_window='2.5': must be an integer"),
                      ("focus_window=off", "focus_window cannot be off"),
                      ("shift=1,shift=2", "'shift' given twice")):
        with pytest.raises(ValueError, match=what):
            Thresholds.parse(bad)
    with pytest.raises(ValueError, match="max_shift_um"):
        Thresholds(max_shift_um=-1)
    with pytest.raises(ValueError, match="focus_window"):
        Thresholds(focus_window=0)
    assert Thresholds(max_shift_um=5).as_dict()["max_shift_um"] == 5.0


# --------------------------------------------------------------------------
# the monitor
# --------------------------------------------------------------------------
def test_monitor_rows_in_order_match_slice_metrics(stack):
    rows_seen = []
    with QualityMonitor(bits=BITS, pixel_um=(0.5, 0.5), maxsize=16,
                        on_row=rows_seen.append) as mon:
        for k in range(6):
            mon.submit(k, 3.0 * k, stack[k])
    rows = mon.rows
    assert [r["index"] for r in rows] == list(range(6)) == [r["index"] for r in rows_seen]
    assert [r["previous_index"] for r in rows] == [None, 0, 1, 2, 3, 4]
    assert rows[2]["depth_um"] == 6.0
    ref = slice_metrics(stack[3], bits=BITS, previous=stack[2])
    for key in ("shift_px", "shift_um", "shift_match", "focus", "noise_sigma", "snr",
                "saturated", "mean"):
        assert rows[3][key] == ref[key], key
    assert mon.closed and mon.dropped == 0
    with pytest.raises(RuntimeError, match="closed"):
        mon.submit(6, 18.0, stack[6])


def test_monitor_drops_when_full(stack):
    """maxsize 1 and an on_row that holds the worker: slice 0 is being worked on, slice 1
    waits in the queue, slices 2-4 are dropped (counted, never blocking the caller)."""
    gate = threading.Event()
    started = threading.Event()

    def slow(row):
        started.set()
        gate.wait(10)

    mon = QualityMonitor(bits=BITS, maxsize=1, on_row=slow)
    assert mon.submit(0, 0.0, stack[0])
    assert started.wait(10)                  # the worker holds slice 0's row in on_row
    assert mon.submit(1, 3.0, stack[1])      # fills the queue
    assert [mon.submit(k, 3.0 * k, stack[k]) for k in (2, 3, 4)] == [False] * 3
    assert mon.dropped == 3 and mon.dropped_indices == [2, 3, 4]
    gate.set()
    mon.close()
    assert [r["index"] for r in mon.rows] == [0, 1]
    s = mon.summary()
    assert (s["dropped"], s["dropped_indices"], s["rows"], s["submitted"]) == (3, [2, 3, 4], 2, 5)


def test_dropped_rows_keep_the_actual_previous_slice(stack):
    """After drops, a row's shift is still against the slice submitted just before it."""
    gate = threading.Event()
    started = threading.Event()

    def slow(row):
        started.set()
        gate.wait(10)

    mon = QualityMonitor(bits=BITS, maxsize=1, on_row=slow)
    mon.submit(0, 0.0, stack[0])
    assert started.wait(10)
    mon.submit(1, 3.0, stack[1])
    assert not mon.submit(2, 6.0, stack[2])
    assert not mon.submit(3, 9.0, stack[3])
    gate.set()
    while len(mon.rows) < 2:                   # the queue has room again once 1 is done
        threading.Event().wait(0.01)
    assert mon.submit(4, 12.0, stack[4])
    mon.close()
    row4 = mon.rows[-1]
    assert row4["index"] == 4 and row4["previous_index"] == 3
    assert row4["shift_px"] == list(estimate_shift(stack[3], stack[4], saturation=4095))


def test_monitor_copies_the_slice_and_uses_a_known_shift(stack):
    buf = stack[8].copy()
    with QualityMonitor(bits=BITS, maxsize=4) as mon:
        mon.submit(0, 0.0, buf)
        buf[:] = 0                               # the caller reuses its buffer
        mon.submit(1, 3.0, stack[9], known_shift=(0.5, -0.25))
    r0, r1 = mon.rows
    assert r0["mean"] == pytest.approx(float(stack[8].mean()))
    assert r1["shift_px"] == [0.5, -0.25] and r1["shift_match"] is None
    assert r1["shift_um"] == [0.25, -0.125]


def test_on_row_exceptions_do_not_stop_the_worker(stack):
    def boom(row):
        raise RuntimeError(f"display gone at {row['index']}")

    with QualityMonitor(bits=BITS, maxsize=8, on_row=boom) as mon:
        for k in range(4):
            mon.submit(k, 3.0 * k, stack[k, :64, :64])
        mon.submit(4, 12.0, stack[4, :64, :32])     # another shape: its metrics fail
        mon.submit(5, 15.0, stack[5, :64, :32])
    rows = mon.rows
    assert [r["index"] for r in rows] == list(range(6))
    assert "error" in rows[4] and "differ in shape" in rows[4]["error"]
    assert "error" not in rows[5] and rows[5]["focus"] > 0
    assert sum("display gone" in e for e in mon.errors) == 6
    assert any(e.startswith("slice 4: ValueError") for e in mon.errors)
    json.dumps(mon.summary(), allow_nan=False)


def test_close_drains_the_queue(stack):
    mon = QualityMonitor(bits=BITS, maxsize=40)
    small = stack[:, :128, :128]
    for k in range(40):
        assert mon.submit(k, 3.0 * k, small[k])
    assert mon.close(timeout=30)
    assert len(mon.rows) == 40 and mon.dropped == 0
    assert mon.close() is True                  # again: nothing left to do
    s = mon.summary()
    assert s["rows"] == 40 and set(s["metrics"]) >= {"focus", "snr", "shift_abs_um"}
    assert s["metrics"]["focus"]["min"] <= s["metrics"]["focus"]["median"] \
        <= s["metrics"]["focus"]["max"]
    assert QualityMonitor(bits=BITS, thresholds="shift=5").thresholds.max_shift_um == 5.0
    with pytest.raises(ValueError, match="maxsize"):
        QualityMonitor(bits=BITS, maxsize=0)


# --------------------------------------------------------------------------
# the bench row
# --------------------------------------------------------------------------
def test_quality_bench_validates_and_times(runtime):
    from lscem.bench import quality_bench
    from lscem.bench.benchmarks import Context
    from lscem.bench.lifecycle import run_benchmark
    from lscem.bench.suites import SUITES, build_suite

    e = run_benchmark(quality_bench.QualityBench(shape=(40, 128, 128), slices=3), reps=2,
                      warmup=0)
    assert e["status"] == "ok", e
    assert (e["kind"], e["group"], e["label"]) == ("quality", "overhead",
                                                   "host NumPy/scikit-image")
    assert e["validation"]["ok"] and e["validation"]["error"] <= 0.1
    assert set(e["per_metric_ms"]) == {"shift", "focus", "noise", "snr", "saturated", "mean",
                                       "apply_shift"}
    assert e["median"] > 0 and 0 < e["budget_fraction"] < 1
    json.dumps(e, allow_nan=False)

    class Wrong(quality_bench.QualityBench):
        def generate(self):
            super().generate()
            ref, moved = self.probe
            self.probe = (ref, np.roll(moved, 1, axis=0))    # one pixel more than known

    bad = run_benchmark(Wrong(shape=(40, 128, 128), slices=2), reps=2, warmup=0)
    assert bad["status"] == "invalid" and bad["reps"] == []
    assert bad["validation"]["error"] == pytest.approx(1.0, abs=0.1)
    # the suites list the row: a small shape in tiny, a 1024² slice elsewhere
    ctx = Context(runtime=runtime, validate_budget=None)
    names = [it.name for it in build_suite(ctx, SUITES["tiny"], {"native": "off"})
             if it.name.startswith("quality")]
    assert names == ["quality metrics/slice/128x128/of 40x128x128"]
