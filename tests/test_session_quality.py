"""The quality monitor and motion correction inside an acquisition session.

The emulator replays the phantom with injected probe motion (lscem.quality.inject_motion:
the truth is known), the session estimates each slice's shift on the capture thread,
records the raw slice with its shift, and composites the registered slice.  The
references are independent: the motionless phantom's full render, the injected truth,
and the recording's raw pixels against the moved source.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

import lscem
from lscem.phantom import PHANTOM_SPACING, phantom
from lscem.quality import inject_motion
from lscem.recording import read_recording, read_slice_info
from lscem.render import Renderer
from lscem.session import Session, SessionConfig, open_emulated

SHAPE = (12, 512, 512)      # smaller slices hold too little structure to register well
DRIFT = (1.5, -1.0)          # px per slice


@pytest.fixture(scope="module")
def renderer(runtime):
    return Renderer(runtime=runtime)


@pytest.fixture(scope="module")
def still():
    return phantom(SHAPE)


@pytest.fixture(scope="module")
def moved(still):
    return inject_motion(still, drift=DRIFT, jitter=0.3, seed=4)


def _session(tmp_path, stack, renderer, name, **kw):
    cfg = SessionConfig(slices=len(stack), interval_s=0.0, step_um=PHANTOM_SPACING[0],
                        pixel_um=PHANTOM_SPACING[1:], view=lscem.View(size=SHAPE[1:][::-1]),
                        overview_view=None, **kw)
    rig = open_emulated(stack, interval_s=0.0, step_um=PHANTOM_SPACING[0],
                        imager_opts={"timeout_ms": 200},
                        relay_opts={"ack_margin_s": 0.02, "poll_s": 0.001})
    rows = []
    with rig:
        s = Session(rig.imager, rig.relay, tmp_path / name, cfg, renderer=renderer,
                    backend=rig.backend, on_quality=rows.append)
        rep = s.run()
    json.dumps(rep, allow_nan=False)
    return s, rep, rows


def test_motion_correction_in_a_session(tmp_path, renderer, still, moved):
    stack, truth = moved
    truth = np.asarray(truth, float)
    s_fix, rep_fix, rows = _session(tmp_path, stack, renderer, "fix.tif", motion_correct=True)
    s_raw, rep_raw, _ = _session(tmp_path, stack, renderer, "raw.tif", motion_correct=False)
    n = SHAPE[0]
    # the recording keeps the raw (moved) slices, and each slice's cumulative shift
    data, *_ = read_recording(tmp_path / "fix.tif")
    np.testing.assert_array_equal(data, stack)
    shifts = np.array([i["shift_px"] for i in read_slice_info(tmp_path / "fix.tif")])
    assert shifts.shape == (n, 2) and np.all(shifts[0] == 0)
    np.testing.assert_allclose(shifts, [r.shift_px for r in s_fix.records], atol=1e-3)
    assert rep_fix["motion"]["corrected"] and not rep_raw["motion"]["corrected"]
    # the estimated shifts follow the truth: each pair within 0.5 px (measured 0.31: the
    # tissue's structure itself changes between slices 3 µm apart), their sum, which
    # accumulates those errors, within 2 px after 11 pairs (measured 1.21)
    step = np.array([r.step_shift_px for r in s_fix.records])
    assert np.abs(step[1:] - np.diff(truth, axis=0)).max() < 0.5
    assert np.abs(shifts - (truth - truth[0])).max() < 2.0
    # the live image: registered slices give a MIP closer to the motionless one
    ref = renderer.render(lscem.Volume(still, PHANTOM_SPACING), s_fix.config.view, "mip").image
    fix, nz = s_fix.display()
    raw, _ = s_raw.display()
    assert nz == n
    m = int(np.ceil(np.abs(truth).max())) + 2          # borders the motion uncovers
    inner = (slice(m, -m), slice(m, -m))

    def rms(a):
        return float(np.sqrt(np.mean((a[inner] - ref[inner]) ** 2)))

    assert rms(fix) < 0.6 * rms(raw), (rms(fix), rms(raw))
    # the quality monitor saw every slice, in order, and the report carries its rows
    q = rep_fix["quality"]
    assert [r["index"] for r in q["rows"]] == list(range(n))
    assert sorted(r["index"] for r in rows) == list(range(n))
    assert q["dropped"] == 0


def test_quality_can_be_off_and_flags_reach_the_records(tmp_path, renderer, still):
    _, rep, rows = _session(tmp_path, still, renderer, "off.tif", quality=False)
    assert rep["quality"] is None and rows == []
    # a saturated slice: the monitor flags it, and the slice's record names the warning
    bad = still.copy()
    bad[5, :80, :80] = 4095
    s, rep, rows = _session(tmp_path, bad, renderer, "sat.tif", bits=12)
    flagged = {r["index"] for r in rows if any(w["kind"] == "saturated" for w in r["warnings"])}
    assert flagged == {5}
    assert any(w["kind"] == "saturated" for w in rep["slices"][5]["warnings"])
    assert not any(rep["slices"][k]["warnings"] for k in range(SHAPE[0]) if k != 5)
