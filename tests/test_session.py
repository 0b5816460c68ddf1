"""Tests of lscem.session: emulated acquisition sessions with online rendering.

Every session replays a random stack through the emulated imager and relay
(:mod:`lscem.devices`), so a wrong, missing or reordered slice cannot pass; the
recording is compared with that *source* stack, and live images with an independent
full :meth:`Renderer.render` of the slices so far.
"""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest

import lscem
from lscem.accumulate import Accumulator
from lscem.devices import Faults
from lscem.recording import read_recording
from lscem.render import Renderer
from lscem.session import (Session, SessionConfig, open_emulated, replay_accumulation)

STEP_UM = 2.5
PIXEL_UM = (0.5, 0.4)
SPACING = (STEP_UM,) + PIXEL_UM


def make_stack(n=10, h=48, w=64, seed=0):
    rng = np.random.default_rng(seed)
    return rng.integers(0, 4096, (n, h, w), dtype=np.uint16)


@pytest.fixture(scope="module")
def renderer(runtime):
    return Renderer(runtime=runtime)


def config(n, *, view=None, overview=True, **kw):
    view = view or lscem.View(size=(40, 32))
    return SessionConfig(slices=n, interval_s=kw.pop("interval_s", 0.0), step_um=STEP_UM,
                         pixel_um=PIXEL_UM, view=view,
                         overview_view=lscem.View(rotate=(30, 20, 0), size=(32, 24))
                         if overview else None, **kw)


def run_session(tmp_path, stack, renderer, cfg, *, faults=None, name="rec.tif",
                imager_opts=None, relay_opts=None, fifo_depth=4, **session_kw):
    rig = open_emulated(stack, interval_s=cfg.interval_s, step_um=STEP_UM, faults=faults,
                        fifo_depth=fifo_depth,
                        imager_opts={"timeout_ms": 100} | (imager_opts or {}),
                        relay_opts={"ack_margin_s": 0.02, "poll_s": 0.001} | (relay_opts or {}))
    with rig:
        s = Session(rig.imager, rig.relay, tmp_path / name, cfg, renderer=renderer,
                    backend=rig.backend, **session_kw)
        report = s.run()
    json.dumps(report, allow_nan=False)             # plain JSON
    return s, report, rig.backend


def full_render(renderer, stack, n, view, mode="mip", capacity=None, **kw):
    part = lscem.Volume(stack[:n], SPACING, global_nz=capacity or len(stack))
    return renderer.render(part, view, mode, **kw)


def assert_recording(path, stack, n):
    data, spacing, depths, stamps = read_recording(path)
    assert data.shape == (n,) + stack.shape[1:] and data.dtype == stack.dtype
    np.testing.assert_array_equal(data, stack[:n])
    assert spacing == pytest.approx(SPACING)
    assert depths == pytest.approx([k * STEP_UM for k in range(n)])
    assert np.all(np.diff(stamps) >= 0)


# --------------------------------------------------------------------------
# fault-free sessions
# --------------------------------------------------------------------------
@pytest.mark.parametrize("pacing", ["host", "stream"])
def test_session_records_the_source_bit_exact(tmp_path, renderer, pacing):
    stack = make_stack(n=12, seed=1)
    cfg = config(12, pacing=pacing)
    s, rep, backend = run_session(tmp_path, stack, renderer, cfg)
    assert_recording(tmp_path / "rec.tif", stack, 12)
    np.testing.assert_array_equal(s.volume.data, stack)
    assert rep["error"] is None and rep["render_error"] is None
    assert rep["injected"] == []
    # streaming at cadence 0 the device outpaces any host: it holds capture (reported
    # as slow_consumer back-pressure) rather than dropping a frame
    assert {f["kind"] for f in rep["faults"]} <= ({"slow_consumer"} if pacing == "stream"
                                                 else set())
    t = rep["totals"]
    assert t["slices"] == 12 and t["complete"] and t["rendered"] == 12 and t["slices_per_s"] > 0
    assert [r["index"] for r in rep["slices"]] == list(range(12))
    assert [r["sequence"] for r in rep["slices"]] == list(range(12))
    assert [r["depth_um"] for r in rep["slices"]] == pytest.approx([k * STEP_UM for k in range(12)])
    for r in rep["slices"]:
        # handed over in order: captured, then durable on disk, then in the volume
        assert r["t_request"] <= r["t_frame"] <= r["t_received"] <= r["t_recorded"] \
            <= r["t_appended"] <= r["t_rendered"]
        for k in ("capture_ms", "transfer_ms", "record_ms", "render_ms", "render_wall_ms"):
            assert r[k] is not None and r[k] >= 0
        assert (r["step_ms"] is not None) == (pacing == "host")
        if r["step_ms"] is not None:
            assert r["step_ms"] >= 0          # the step follows the slice's recording
    # every update's slices, in order, are every slice once
    absorbed = [k for u in rep["renders"]["log"] for k in u["slices"]]
    assert absorbed == list(range(12))
    assert rep["config"]["pacing"] == pacing and rep["config"]["slices"] == 12
    assert rep["devices"]["imager"]["config"] == {"width": 64, "height": 48, "bits": 12}
    assert rep["devices"]["emulated"] is True
    assert rep["renders"]["overviews"] >= 1 and rep["renders"]["overview_slices"] == 12


def test_recording_comes_first(tmp_path, renderer):
    """When a slice is handed on, it is already durable in the recording."""
    stack = make_stack(n=6, seed=2)
    seen = []

    def on_slice(rec):
        data, _, depths, _ = read_recording(tmp_path / "rec.tif")
        seen.append((rec.index, len(data), np.array_equal(data[-1], stack[rec.index])))

    run_session(tmp_path, stack, renderer, config(6, overview=False), on_slice=on_slice)
    assert seen == [(k, k + 1, True) for k in range(6)]


def test_live_image_equals_full_render(tmp_path, renderer):
    stack = make_stack(n=9, h=40, w=44, seed=3)
    view = lscem.View(rotate=(25, -15, 0), size=(40, 36))
    images = {}
    s, rep, _ = run_session(tmp_path, stack, renderer, config(9, view=view),
                            on_render=lambda ev: images.__setitem__(ev.nz, ev.image.copy()))
    assert max(images) == 9
    for n, img in images.items():
        if n < 2:
            continue
        full = full_render(renderer, stack, n, view)
        np.testing.assert_allclose(img, full.image, rtol=1e-5, atol=1e-5 * 4095)
    final, nz = s.display()
    assert nz == 9
    np.testing.assert_allclose(final, full_render(renderer, stack, 9, view).image, rtol=1e-5,
                               atol=1e-5 * 4095)
    # the overview: a full render of the whole volume in its own view
    ov = full_render(renderer, stack, 9, s.config.overview_view)
    np.testing.assert_allclose(s.overview_frame.image, ov.image, rtol=1e-5, atol=1e-5 * 4095)
    # after the session: view changes re-render the final volume
    other = lscem.View(rotate=(-30, 10, 0), size=(30, 30))
    up = s.set_view(other)
    np.testing.assert_allclose(up.image, full_render(renderer, stack, 9, other).image,
                               rtol=1e-5, atol=1e-5 * 4095)
    np.testing.assert_allclose(s.render(other, "average").image,
                               full_render(renderer, stack, 9, other, "average").image,
                               rtol=1e-5, atol=1e-5 * 4095)
    # replaying gives the live image after any slice count (coalesced ones included)
    replay = replay_accumulation(renderer, s.volume.data, s.volume.spacing, 9, view, "mip",
                                 [2, 5, 9])
    for n, img in replay.items():
        np.testing.assert_allclose(img, full_render(renderer, stack, n, view).image,
                                   rtol=1e-5, atol=1e-5 * 4095)


def test_nearest_threshold_is_resolved_once_and_reported(tmp_path, renderer):
    stack = make_stack(n=5, seed=4)
    s, rep, _ = run_session(tmp_path, stack, renderer, config(5, mode="nearest"))
    thr = rep["mode_kw"]["threshold"]
    assert isinstance(thr, float) and 0 < thr < 4095
    final, nz = s.display()
    full = full_render(renderer, stack, 5, s.config.view, "nearest", threshold=thr)
    np.testing.assert_allclose(final, full.image, rtol=1e-5, atol=1e-5 * 4095)


# --------------------------------------------------------------------------
# rendering falls behind
# --------------------------------------------------------------------------
class SlowAccumulator(Accumulator):
    """The real accumulator, slowed down: every update sleeps first."""

    delay_s = 0.03

    def update(self):
        time.sleep(self.delay_s)
        return super().update()


def test_slow_renderer_loses_nothing_and_coalesces(tmp_path, renderer):
    stack = make_stack(n=20, h=32, w=32, seed=5)
    cfg = config(20, view=lscem.View(size=(32, 32)), interval_s=0.004)
    s, rep, _ = run_session(tmp_path, stack, renderer, cfg, accumulator_factory=SlowAccumulator)
    assert_recording(tmp_path / "rec.tif", stack, 20)
    np.testing.assert_array_equal(s.volume.data, stack)
    ren = rep["renders"]
    assert ren["coalesced_updates"] >= 1 and ren["coalesced_slices"] >= 1
    assert ren["updates"] < 20 and ren["max_batch"] >= 2
    assert ren["coalesced_slices"] == 20 - ren["updates"]
    assert rep["totals"]["rendered"] == 20
    batches = [r["render_batch"] for r in rep["slices"]]
    assert any(len(b) > 1 for b in batches)
    final, nz = s.display()
    assert nz == 20
    np.testing.assert_allclose(final, full_render(renderer, stack, 20, cfg.view).image,
                               rtol=1e-5, atol=1e-5 * 4095)


# --------------------------------------------------------------------------
# stop and unrecoverable faults
# --------------------------------------------------------------------------
@pytest.mark.parametrize("pacing", ["host", "stream"])
def test_stop_mid_session_keeps_every_captured_slice(tmp_path, renderer, pacing):
    stack = make_stack(n=30, h=32, w=32, seed=6)
    holder = {}

    def on_slice(rec):
        if rec.index == 4:
            holder["s"].stop()

    cfg = config(30, pacing=pacing, interval_s=0.003, overview=False)
    rig = open_emulated(stack, interval_s=cfg.interval_s, step_um=STEP_UM, fifo_depth=4,
                        imager_opts={"timeout_ms": 100})
    with rig:
        s = Session(rig.imager, rig.relay, tmp_path / "rec.tif", cfg, renderer=renderer,
                    on_slice=on_slice)
        holder["s"] = s
        rep = s.run()
    n = rep["totals"]["slices"]
    if pacing == "host":
        assert n == 5                 # stopped after the slice in progress
    else:
        assert 5 <= n <= 5 + 4 + 1    # plus the frames the device had already captured
    assert rep["stopped"] and rep["error"] is None and not rep["totals"]["complete"]
    assert_recording(tmp_path / "rec.tif", stack, n)
    assert s.volume.nz == n and rep["totals"]["rendered"] == n
    assert s.display()[1] == n


def test_stop_from_another_thread(tmp_path, renderer):
    stack = make_stack(n=40, h=32, w=32, seed=7)
    cfg = config(40, interval_s=0.01, overview=False)
    rig = open_emulated(stack, interval_s=cfg.interval_s, step_um=STEP_UM)
    with rig:
        s = Session(rig.imager, rig.relay, tmp_path / "rec.tif", cfg, renderer=renderer)
        with s:
            while len(s.records) < 3:
                time.sleep(0.002)
            threading.Thread(target=s.stop).start()
            assert s.wait(timeout=30)
        rep = s.report()
    n = rep["totals"]["slices"]
    assert 3 <= n < 40 and rep["stopped"]
    assert_recording(tmp_path / "rec.tif", stack, n)


def test_disconnect_keeps_every_completed_slice(tmp_path, renderer):
    stack = make_stack(n=10, seed=8)
    s, rep, backend = run_session(tmp_path, stack, renderer, config(10),
                                  faults=Faults(disconnect=4))
    assert ("disconnect", 4) in [(f["kind"], f["number"]) for f in rep["injected"]]
    err = rep["error"]
    assert err["type"] == "DeviceDisconnectedError" and err["device_error"]
    assert "disconnected" in err["message"] and "\n" not in err["message"]
    assert err["slice"] == 4 and err["slices_kept"] == 4
    assert rep["totals"]["slices"] == 4 and not rep["totals"]["complete"]
    assert_recording(tmp_path / "rec.tif", stack, 4)           # readable, all four
    np.testing.assert_array_equal(s.volume.data, stack[:4])
    assert rep["totals"]["rendered"] == 4 and s.display()[1] == 4
    np.testing.assert_allclose(s.display()[0], full_render(renderer, stack, 4, s.config.view,
                                                           capacity=10).image,
                               rtol=1e-5, atol=1e-5 * 4095)
    assert rep["renders"]["overview_slices"] == 4


def test_relay_that_never_acks_ends_the_capture(tmp_path, renderer):
    stack = make_stack(n=8, seed=9)
    s, rep, _ = run_session(tmp_path, stack, renderer, config(8, overview=False),
                            faults=Faults(relay_no_ack={2}, repeat=100),
                            relay_opts={"max_retries": 1})
    err = rep["error"]
    assert err["type"] == "RelayError" and "did not acknowledge" in err["message"]
    # slices 0..2 were captured; the step after slice 2 never completed
    assert rep["totals"]["slices"] == 3 and err["slices_kept"] == 3
    assert_recording(tmp_path / "rec.tif", stack, 3)
    relay = [f for f in rep["faults"] if f["device"] == "relay"]
    assert [f["action"] for f in relay] == ["re-sent", "raised"]
    assert all(f["slice"] == 2 for f in relay)
    assert [f["kind"] for f in rep["slices"][2]["faults"]] == ["relay_no_ack"] * 2


def test_persistent_frame_error_ends_the_capture(tmp_path, renderer):
    stack = make_stack(n=8, seed=10)
    s, rep, _ = run_session(tmp_path, stack, renderer, config(8, overview=False),
                            faults=Faults(crc={5}, repeat=100), imager_opts={"max_retries": 2})
    assert rep["error"]["type"] == "FrameError" and rep["error"]["slice"] == 5
    assert_recording(tmp_path / "rec.tif", stack, 5)
    bad = [f for f in rep["faults"] if f["slice"] == 5]
    assert [f["action"] for f in bad] == ["re-requested", "re-requested", "raised"]
    assert not any(f["slice_completed"] for f in bad)


# --------------------------------------------------------------------------
# recovered faults are reported
# --------------------------------------------------------------------------
def test_recovered_faults_appear_in_the_report(tmp_path, renderer):
    stack = make_stack(n=10, seed=11)
    faults = Faults(crc={1}, stall={3}, duplicate={5}, short={6}, relay_no_ack={7})
    s, rep, backend = run_session(tmp_path, stack, renderer, config(10, overview=False),
                                  faults=faults)
    assert rep["error"] is None and rep["totals"]["complete"]
    assert_recording(tmp_path / "rec.tif", stack, 10)
    got = {(f["device"], f["kind"], f["slice"]) for f in rep["faults"]}
    # each is listed with the slice being captured when it was met: the second copy of
    # frame 5 is drained while slice 6 is awaited
    assert {("imager", "crc", 1), ("imager", "stall", 3), ("imager", "duplicate", 6),
            ("imager", "short", 6), ("relay", "relay_no_ack", 7)} <= got
    assert [f["sequence"] for f in rep["faults"] if f["kind"] == "duplicate"] == [5]
    assert all(f["slice_completed"] for f in rep["faults"])
    by_kind = rep["totals"]["faults_by_kind"]
    assert by_kind["crc"] == 1 and by_kind["relay_no_ack"] == 1
    assert rep["totals"]["faults"] == len(rep["faults"])
    assert [f["kind"] for f in rep["slices"][1]["faults"]] == ["crc"]
    assert {(f["kind"], f["number"]) for f in rep["injected"]} >= {("crc", 1), ("stall", 3)}


def test_slow_consumer_back_pressure_is_reported(tmp_path, renderer):
    """Stream pacing with a tiny device FIFO and a slow disk: the imager holds capture
    instead of dropping frames; the report shows it and nothing is lost."""
    stack = make_stack(n=8, h=32, w=32, seed=12)

    def slow(rec):
        time.sleep(0.02)

    s, rep, _ = run_session(tmp_path, stack, renderer, config(8, pacing="stream",
                                                              overview=False),
                            fifo_depth=1, on_slice=slow)
    assert_recording(tmp_path / "rec.tif", stack, 8)
    assert "slow_consumer" in rep["totals"]["faults_by_kind"]


def test_config_is_checked():
    for bad in ({"slices": 0}, {"interval_s": -1}, {"step_um": 0}, {"bits": 10},
                {"pacing": "fast"}, {"mode": "nope"}, {"mode_kw": {"gain": 2}}):
        with pytest.raises(ValueError):
            SessionConfig(**bad).check()


def test_recording_is_not_overwritten_by_accident(tmp_path, renderer):
    stack = make_stack(n=3, seed=13)
    run_session(tmp_path, stack, renderer, config(3, overview=False))
    from lscem.recording import RecordingError

    with pytest.raises(RecordingError, match="exists"):
        run_session(tmp_path, stack, renderer, config(3, overview=False))
    _, rep, _ = run_session(tmp_path, stack[::-1].copy(), renderer, config(3, overview=False),
                            overwrite=True)
    assert_recording(tmp_path / "rec.tif", stack[::-1], 3)


def test_view_change_during_the_session(tmp_path, renderer):
    stack = make_stack(n=14, h=32, w=32, seed=14)
    cfg = config(14, view=lscem.View(size=(32, 32)), interval_s=0.01, overview=False)
    other = lscem.View(rotate=(20, 30, 0), size=(28, 30))
    rig = open_emulated(stack, interval_s=cfg.interval_s, step_um=STEP_UM)
    with rig:
        s = Session(rig.imager, rig.relay, tmp_path / "rec.tif", cfg, renderer=renderer)
        with s:
            while s.display()[1] < 4:
                time.sleep(0.002)
            up = s.set_view(other)
            assert up is not None and up.image.shape == (30, 28)
            s.wait()
        rep = s.report()
    assert rep["totals"]["rendered"] == 14 and rep["renders"]["view_changes"] == 1
    final, nz = s.display()
    assert nz == 14
    np.testing.assert_allclose(final, full_render(renderer, stack, 14, other).image,
                               rtol=1e-5, atol=1e-5 * 4095)
