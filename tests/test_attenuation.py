"""Depth-attenuation compensation (lscem.attenuation, ``--attenuation``).

The fit is checked against synthetic stacks of known ``exp(-mu z)`` (random structure
per slice, an unattenuated dark offset, Poisson noise); the causal compensator's call
order, warm-up, clamp and cap; ``apply``'s rounding, clipping and dtype; a session's
recording (raw, bit for bit), volume (the compensated slices, recomputed here from the
raw source) and report; and both commands.
"""

from __future__ import annotations

import json
import math
import sys

import numpy as np
import pytest
from scipy import ndimage

import lscem
from lscem import cli
from lscem.attenuation import (DEFAULT_MAX_GAIN, DEFAULT_MIN_SLICES, Compensator, apply,
                               compensate_stack, depth_profile, fit_attenuation, parse_mode)
from lscem.recording import read_recording
from lscem.render import Renderer
from lscem.session import Session, SessionConfig, open_emulated

STEP_UM = 3.0
SPACING = (STEP_UM, 0.5, 0.5)


def attenuated_stack(mu, n=40, shape=(128, 128), seed=0, offset=100.0, peak=3000.0,
                     cover=0.2, step=STEP_UM):
    """uint16 (12-bit) slices ``offset + peak * s_k * exp(-mu z_k)`` with Poisson noise;
    ``s_k`` a new smooth random structure per slice (statistics independent of depth),
    0 where the normalised smoothed noise is below `cover` (larger: sparser)."""
    rng = np.random.default_rng(seed)
    f = ndimage.gaussian_filter(rng.random((n,) + shape), (0, 2, 2))
    f = (f - f.min()) / (f.max() - f.min())
    s = np.clip((f - cover) * 3, 0, 1)
    z = np.arange(n) * step
    lam = offset + peak * s * np.exp(-mu * z)[:, None, None]
    return np.clip(rng.poisson(lam), 0, 4095).astype(np.uint16), z


# --------------------------------------------------------------------------
# the level and the fit
# --------------------------------------------------------------------------
@pytest.mark.parametrize("mu", [0.005, 0.01, 0.02])
def test_fit_recovers_mu_of_a_synthetic_stack(mu):
    """Dense structure: within 5 % of mu on every seed (measured over ten: <= 4.8 % at 0.005,
    2.1 % at 0.01, 1.0 % at 0.02, mu in 1/µm)."""
    for seed in range(3):
        stack, z = attenuated_stack(mu, seed=seed)
        fit = fit_attenuation(z, [depth_profile(s) for s in stack])
        assert fit.ok and fit.n == len(z) and fit.excluded == 0
        assert fit.mu_per_um == pytest.approx(mu, rel=0.05), seed
        assert fit.r2 > 0.9 and fit.mu_stderr < 0.1 * mu
        assert fit.depth_range_um == (0.0, z[-1])
        # i0: the level at depth 0, near the first slice's
        assert fit.i0 == pytest.approx(depth_profile(stack[0]), rel=0.15)
        assert fit.attenuation_length_um == pytest.approx(1 / fit.mu_per_um)


def test_fit_of_sparse_structure_and_noise_floor():
    """Sparse structure (most of the field dark): the noise floor biases mu low, within
    10 % (measured over ten seeds: mean -1.4 %, worst 8.4 % at 0.01)."""
    for seed in range(3):
        stack, z = attenuated_stack(0.01, seed=seed, cover=0.5)
        fit = fit_attenuation(z, [depth_profile(s) for s in stack])
        assert fit.mu_per_um == pytest.approx(0.01, rel=0.10), seed


def test_fit_is_exact_on_noise_free_levels():
    z = np.arange(10) * 2.5
    lv = 700.0 * np.exp(-0.013 * z)
    fit = fit_attenuation(z, lv)
    assert fit.mu_per_um == pytest.approx(0.013, rel=1e-12)
    assert fit.i0 == pytest.approx(700.0, rel=1e-12)
    assert fit.r2 == pytest.approx(1.0) and fit.mu_stderr == pytest.approx(0.0, abs=1e-12)
    # weights do not matter for an exact model; levels growing with depth: mu < 0
    assert fit_attenuation(z, lv, weights=np.arange(1, 11)).mu_per_um == pytest.approx(0.013)
    assert fit_attenuation(z, lv[::-1]).mu_per_um == pytest.approx(-0.013)


def test_level_scales_with_the_signal_and_ignores_the_offset():
    rng = np.random.default_rng(5)
    s = ndimage.gaussian_filter(rng.random((64, 64)), 2)
    base = depth_profile(1000.0 * s)
    assert depth_profile(1000.0 * s + 250.0) == pytest.approx(base, rel=1e-9)
    assert depth_profile(0.25 * 1000.0 * s + 250.0) == pytest.approx(0.25 * base, rel=1e-9)
    assert depth_profile(np.full((8, 8), 7, np.uint16)) == 0.0
    assert math.isnan(depth_profile(np.full((8, 8), np.nan, np.float32)))


def test_fit_refuses_with_a_reason():
    f = fit_attenuation([0.0], [5.0])
    assert not f.ok and f.mu_per_um is None and "1 usable slice(s)" in f.reason
    f = fit_attenuation([0, 3, 6, 9], [5.0, 0.0, -1.0, float("nan")])
    assert not f.ok and f.n == 1 and f.excluded == 3 and "non-positive" in f.reason
    f = fit_attenuation([4, 4, 4], [1.0, 2.0, 3.0])
    assert not f.ok and "one depth" in f.reason
    f = fit_attenuation([0, 1, 2], [3, 2, 1], min_slices=4)
    assert not f.ok and "needs 4" in f.reason
    # the unusable ones are left out, the rest fitted
    f = fit_attenuation([0, 3, 6, 9], [8.0, 0.0, 2.0, 1.0])
    assert f.ok and f.n == 3 and f.excluded == 1
    with pytest.raises(ValueError, match="3 depths but 2 levels"):
        fit_attenuation([0, 1, 2], [1, 2])
    json.dumps(f.as_dict(), allow_nan=False)


# --------------------------------------------------------------------------
# the causal compensator
# --------------------------------------------------------------------------
def test_auto_gains_are_causal_and_never_change():
    stack, z = attenuated_stack(0.01, n=30)
    comp = Compensator("auto")
    seen = []
    for k in range(len(stack)):
        g = comp.gain_for(k, z[k], stack[k])
        seen.append(g)
        assert comp.gains == seen                      # earlier gains unchanged
        # the gain depends only on the slices so far: a fresh compensator fed the same
        # prefix gives the same gain
        if k in (DEFAULT_MIN_SLICES, 17):
            again = Compensator("auto")
            assert [again.gain_for(j, z[j], stack[j]) for j in range(k + 1)] == seen
    n0 = DEFAULT_MIN_SLICES - 1
    assert seen[:n0] == [1.0] * n0 and comp.mu_used[:n0] == [None] * n0
    assert all(m is not None for m in comp.mu_used[n0:])
    # each gain is exp(mu z) with the mu of the fit over the slices up to it
    for k in range(n0, len(stack)):
        mu = comp.mu_used[k]
        assert mu == max(0.0, fit_attenuation(z[:k + 1], comp.levels[:k + 1],
                                              min_slices=2).mu_per_um)
        assert seen[k] == pytest.approx(math.exp(mu * z[k]), rel=1e-12)
    # compensates: the last gain near exp(0.01 * z)
    assert seen[-1] == pytest.approx(math.exp(0.01 * z[-1]), rel=0.05)
    d = comp.as_dict()
    assert d["mode"] == "auto" and d["gains"] == seen and d["causal"] is True
    assert d["fit"]["ok"] and d["mu_per_um"] == comp.mu_used[-1]
    json.dumps(d, allow_nan=False)


def test_auto_never_dims_and_respects_the_cap():
    brightening, z = attenuated_stack(-0.01, n=12)       # signal grows with depth
    comp = Compensator("auto")
    gains = [comp.gain_for(k, z[k], brightening[k]) for k in range(12)]
    assert gains == [1.0] * 12 and all(m in (None, 0.0) for m in comp.mu_used)
    assert comp.fit().mu_per_um < 0                      # measured, reported, not applied
    steep, z = attenuated_stack(0.05, n=40)              # exp(0.05 * 117) = 347 > the cap
    comp = Compensator("auto")
    gains = [comp.gain_for(k, z[k], steep[k]) for k in range(40)]
    assert max(gains) == DEFAULT_MAX_GAIN and min(gains) >= 1.0
    assert comp.capped and all(gains[k] == DEFAULT_MAX_GAIN for k in comp.capped)
    comp = Compensator("auto", max_gain=2.0, min_slices=2)
    gains = [comp.gain_for(k, z[k], steep[k]) for k in range(40)]
    assert gains[0] == 1.0 and gains[1] > 1.0 and max(gains) == 2.0
    with pytest.raises(ValueError, match="max_gain"):
        Compensator("auto", max_gain=0.5)


def test_fixed_mu_is_exactly_exp_mu_z_and_off_is_one():
    stack, z = attenuated_stack(0.01, n=8)
    comp = Compensator(0.01)
    for k in range(8):
        assert comp.gain_for(k, 10.0 + z[k], stack[k]) == math.exp(0.01 * z[k])  # z from slice 0
    assert comp.as_dict()["mode"] == "fixed" and comp.as_dict()["mu_per_um"] == 0.01
    stack, z = attenuated_stack(0.01, n=30)
    off = Compensator("off")
    assert [off.gain_for(k, z[k], stack[k]) for k in range(30)] == [1.0] * 30
    # off still measures: the report's fit tells the attenuation
    assert off.as_dict()["fit"]["mu_per_um"] == pytest.approx(0.01, rel=0.05)
    assert Compensator("off").as_dict()["fit"]["ok"] is False
    # a huge fixed mu does not overflow
    assert Compensator(10.0).gain_for(0, 0.0, stack[0]) == 1.0
    big = Compensator(10.0)
    big.gain_for(0, 0.0, stack[0])
    assert big.gain_for(1, 1000.0, stack[1]) == 1e6


@pytest.mark.parametrize("text,want", [("auto", "auto"), ("OFF", "off"), (None, "off"),
                                       ("0.01", 0.01), (0, 0.0), ("0", 0.0)])
def test_parse_mode(text, want):
    assert parse_mode(text) == want


@pytest.mark.parametrize("bad", ["-1", "nan", "inf", "foo", -0.5, float("nan"), True, [1]])
def test_parse_mode_refuses(bad):
    with pytest.raises(ValueError):
        parse_mode(bad)


def test_apply_rounds_clips_and_keeps_the_dtype():
    a = np.array([[0, 1, 2, 3], [100, 1000, 3000, 4095]], np.uint16)
    out = apply(a, 1.5, max_value=4095)
    assert out.dtype == np.uint16
    np.testing.assert_array_equal(out, [[0, 2, 3, 4], [150, 1500, 4095, 4095]])  # rint: 1.5->2
    np.testing.assert_array_equal(apply(a, 1.5), [[0, 2, 3, 4], [150, 1500, 4500, 6142]])
    np.testing.assert_array_equal(a, [[0, 1, 2, 3], [100, 1000, 3000, 4095]])   # untouched
    b = np.array([10, 100, 200], np.uint8)
    np.testing.assert_array_equal(apply(b, 2.0), [20, 200, 255])
    assert apply(b, 2.0).dtype == np.uint8
    assert apply(b, 1.0) is b
    f = np.array([0.5, 2.0], np.float64)
    out = apply(f, 3.0)
    assert out.dtype == np.float32 and out.tolist() == [1.5, 6.0]
    with pytest.raises(ValueError, match="finite"):
        apply(b, float("inf"))


def test_compensate_stack_offline_fits_the_whole_stack():
    stack, z = attenuated_stack(0.01, n=20)
    out, rep = compensate_stack(stack, STEP_UM, "auto")
    fit = fit_attenuation(z, [depth_profile(s) for s in stack])
    assert rep["causal"] is False and rep["mu_per_um"] == pytest.approx(fit.mu_per_um)
    assert rep["gains"][0] == 1.0                      # non-causal: no warm-up
    for k in (0, 7, 19):
        assert rep["gains"][k] == pytest.approx(math.exp(fit.mu_per_um * z[k]))
        np.testing.assert_array_equal(out[k], apply(stack[k], rep["gains"][k]))
    # the compensated stack's levels are flat
    flat = fit_attenuation(z, [depth_profile(s) for s in out])
    assert abs(flat.mu_per_um) < 0.001
    same, rep = compensate_stack(stack, STEP_UM, "off")
    assert same is stack and rep["gains"] == [1.0] * 20


# --------------------------------------------------------------------------
# a session
# --------------------------------------------------------------------------
@pytest.fixture(scope="module")
def renderer(runtime):
    return Renderer(runtime=runtime)


def _session(tmp_path, stack, renderer, attenuation, name="rec.tif"):
    n = len(stack)
    view = lscem.View(rotate=(20, -10, 0), size=(40, 32))
    cfg = SessionConfig(slices=n, interval_s=0.0, step_um=STEP_UM, pixel_um=SPACING[1:],
                        view=view, overview_view=None, attenuation=attenuation)
    rig = open_emulated(stack, interval_s=0.0, step_um=STEP_UM,
                        imager_opts={"timeout_ms": 100},
                        relay_opts={"ack_margin_s": 0.02, "poll_s": 0.001})
    with rig:
        s = Session(rig.imager, rig.relay, tmp_path / name, cfg, renderer=renderer,
                    backend=rig.backend)
        report = s.run()
    json.dumps(report, allow_nan=False)
    return s, report


@pytest.mark.parametrize("attenuation", ["auto", 0.02])
def test_session_compensates_the_volume_and_records_raw(tmp_path, renderer, attenuation):
    stack, z = attenuated_stack(0.02, n=10, shape=(40, 48), seed=2)
    s, rep = _session(tmp_path, stack, renderer, attenuation)
    assert rep["error"] is None and rep["render_error"] is None
    # the recording is the raw source, bit for bit
    data, _, depths, _ = read_recording(tmp_path / "rec.tif")
    np.testing.assert_array_equal(data, stack)
    # the gains: the same as a compensator fed the raw source in order
    ref = Compensator(attenuation, max_value=4095)
    want = [ref.gain_for(k, depths[k], stack[k]) for k in range(10)]
    gains = [r["gain"] for r in rep["slices"]]
    assert gains == want == rep["attenuation"]["gains"]
    assert max(gains) > 1.5
    if attenuation == 0.02:
        assert gains == [math.exp(0.02 * STEP_UM * k) for k in range(10)]
    else:
        assert gains[:DEFAULT_MIN_SLICES - 1] == [1.0] * (DEFAULT_MIN_SLICES - 1)
    # the volume holds the compensated slices
    comp = np.stack([apply(stack[k], gains[k], 4095) for k in range(10)])
    np.testing.assert_array_equal(s.volume.data, comp)
    assert not np.array_equal(comp, stack)
    att = rep["attenuation"]
    assert att["mode"] == ("auto" if attenuation == "auto" else "fixed")
    assert att["clip_max"] == 4095 and att["fit"]["ok"]
    assert att["fit"]["mu_per_um"] == pytest.approx(0.02, rel=0.1)
    assert rep["config"]["attenuation"] == attenuation
    # the live image is the accumulation of the compensated slices
    final, nz = s.display()
    full = renderer.render(lscem.Volume(comp, SPACING), s.config.view, "mip")
    assert nz == 10
    np.testing.assert_allclose(final, full.image, rtol=1e-5, atol=1e-5 * 4095)


def test_session_off_by_default_is_unchanged(tmp_path, renderer):
    stack, _ = attenuated_stack(0.02, n=5, shape=(40, 48), seed=3)
    s, rep = _session(tmp_path, stack, renderer, SessionConfig().attenuation)
    np.testing.assert_array_equal(s.volume.data, stack)
    assert [r["gain"] for r in rep["slices"]] == [1.0] * 5
    assert rep["attenuation"]["mode"] == "off" and rep["attenuation"]["fit"]["ok"]


def test_session_config_refuses_bad_attenuation():
    for bad in ("-1", "nan", "foo", -1.0):
        with pytest.raises(ValueError, match="attenuation"):
            SessionConfig(attenuation=bad).check()
    cfg = SessionConfig(attenuation="0.01")
    cfg.check()
    assert cfg.attenuation == 0.01 and cfg.as_dict()["attenuation"] == 0.01


# --------------------------------------------------------------------------
# the commands
# --------------------------------------------------------------------------
TINY = ["--interval", "0", "--phantom-shape", "8x64x64", "--size", "48x40",
        "--overview-size", "40x32", "--quiet"]


def test_acquire_auto_writes_the_section(tmp_path, capsys):
    from lscem.phantom import phantom

    out = tmp_path / "out"
    assert cli.main(["acquire", *TINY, "--attenuation", "auto", "--out", str(out)]) == 0
    assert "attenuation auto: mu" in capsys.readouterr().out
    rep = json.loads((out / "session.json").read_text())
    att = rep["attenuation"]
    assert att["mode"] == "auto" and len(att["gains"]) == 8 and att["fit"]["ok"]
    assert [r["gain"] for r in rep["slices"]] == att["gains"]
    assert rep["config"]["attenuation"] == "auto"
    data, _, _, _ = read_recording(out / "recording.tif")
    np.testing.assert_array_equal(data, phantom((8, 64, 64)))      # raw


def test_acquire_default_is_off(tmp_path):
    out = tmp_path / "out"
    assert cli.main(["acquire", *TINY, "--slices", "3", "--out", str(out)]) == 0
    rep = json.loads((out / "session.json").read_text())
    assert rep["attenuation"]["mode"] == "off" and rep["attenuation"]["gains"] == [1.0] * 3


@pytest.mark.parametrize("command", ["acquire", "render"])
@pytest.mark.parametrize("bad", ["-1", "nan", "foo", "inf", ""])
def test_bad_attenuation_is_a_usage_error(tmp_path, capsys, command, bad):
    with pytest.raises(SystemExit) as e:
        cli.main([command, "--attenuation", bad, "--phantom-shape", "4x8x8",
                  *(["--out", str(tmp_path / "o")] if command == "acquire" else
                    ["-o", str(tmp_path / "x.png")])])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "--attenuation" in err and "auto, off or MU" in err
    assert not (tmp_path / "o").exists() and not (tmp_path / "x.png").exists()


def test_render_fixed_mu_renders_the_compensated_stack(tmp_path, capsys):
    stack, _ = attenuated_stack(0.01, n=12, shape=(32, 40), seed=4)
    np.save(tmp_path / "s.npy", stack)
    common = ["--spacing", "3,0.5,0.5", "--size", "40x32", "--rotate", "20,10,0",
              "--window", "0,8000", "--json"]
    assert cli.main(["render", str(tmp_path / "s.npy"), "-o", str(tmp_path / "a.npy"),
                     "--attenuation", "0.01", *common]) == 0
    rec = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    att = rec["attenuation"]
    assert att["mode"] == "fixed" and att["causal"] is False
    assert att["gains"] == [math.exp(0.01 * 3.0 * k) for k in range(12)]
    # the same as rendering the stack compensated by hand (uint16: no clip below 65535)
    manual = np.stack([np.rint(stack[k] * math.exp(0.03 * k)) for k in range(12)]).astype(
        np.uint16)
    np.save(tmp_path / "m.npy", manual)
    assert cli.main(["render", str(tmp_path / "m.npy"), "-o", str(tmp_path / "m-out.npy"),
                     *common]) == 0
    rec_m = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rec_m["attenuation"] == {"mode": "off"}
    a, m = np.load(tmp_path / "a.npy"), np.load(tmp_path / "m-out.npy")
    np.testing.assert_array_equal(a, m)
    # and unlike the raw render
    assert cli.main(["render", str(tmp_path / "s.npy"), "-o", str(tmp_path / "r.npy"),
                     *common]) == 0
    capsys.readouterr()
    assert np.load(tmp_path / "r.npy").max() < a.max()


def test_render_auto_text_line(tmp_path, capsys):
    stack, _ = attenuated_stack(0.01, n=12, shape=(32, 40), seed=5)
    np.save(tmp_path / "s.npy", stack)
    assert cli.main(["render", str(tmp_path / "s.npy"), "--spacing", "3,0.5,0.5", "--size",
                     "40x32", "-o", str(tmp_path / "a.png"), "--attenuation", "auto"]) == 0
    out = capsys.readouterr().out
    assert "attenuation auto: mu 0.0" in out


# --------------------------------------------------------------------------
# MPI acquisition composites the compensated slices
# --------------------------------------------------------------------------
@pytest.mark.mpi
def test_mpi_acquire_with_attenuation_equals_one_process(tmp_path):
    from PIL import Image

    from lscem.phantom import phantom
    from test_mpi_render import _env, _mpiexec

    args = ["acquire", "--interval", "0", "--phantom-shape", "9x32x40", "--size", "40x32",
            "--overview-size", "40x32", "--mode", "average", "--attenuation", "0.02", "--quiet"]
    out = tmp_path / "mpi"
    code, so, se = _mpiexec(2, [sys.executable, "-m", "lscem.cli", *args[:1], "--mpi",
                                *args[1:], "--out", out], timeout=120.0, env=_env())
    assert code == 0, f"stdout:\n{so[-3000:]}\nstderr:\n{se[-3000:]}"
    data, _, _, _ = read_recording(out / "recording.tif")
    np.testing.assert_array_equal(data, phantom((9, 32, 40)))
    rep = json.loads((out / "session.json").read_text())
    assert rep["attenuation"]["gains"] == [math.exp(0.02 * 3.0 * k) for k in range(9)]
    assert cli.main([*args, "--out", str(tmp_path / "one")]) == 0
    assert cli.main([*args[:-3], "--quiet", "--out", str(tmp_path / "raw")]) == 0
    for k in (1, 5, 9):
        a = np.asarray(Image.open(out / "slices" / f"acc-{k:04d}.png"), int)
        b = np.asarray(Image.open(tmp_path / "one" / "slices" / f"acc-{k:04d}.png"), int)
        assert np.abs(a - b).max() <= 1, k
    raw = np.asarray(Image.open(tmp_path / "raw" / "slices" / "acc-0009.png"), int)
    assert raw.mean() < a.mean()                          # compensated is brighter
