"""The accumulator's device ring (Accumulator(device="ring"), the default): an update
reads only the slices its slab touches, and gives the image that reading the whole
volume gives (MARCH=fixed: the same bits; MARCH=float: the positions along a ray
accumulate from a start a whole number of slices lower, so the last bits may differ).
The whole volume is never on the device for an accumulating view."""

from __future__ import annotations

import numpy as np
import pytest

import lscem
from lscem.accumulate import Accumulator
from lscem.render import Renderer
from lscem.volume import VolumeError

from conftest import smooth_volume

SPACING = (2.0, 0.6, 0.5)


def _kw(mode):
    if mode == "nearest":
        return {"threshold": 0.6 * 4095}
    if mode == "alpha":
        return {"tf": lscem.TransferFunction.ramp(0.3 * 4095, 0.9 * 4095, opacity=0.25), "ert": 0.99}
    return {}


def _run(r, stack, view, mode, device, chunks=None, **kw):
    """Accumulate ``stack`` slice by slice (or in ``chunks``); the partial after each
    update and the ring's (or whole volume's) device bytes after each."""
    vol = lscem.Volume.growing(stack.shape[1:], stack.shape[0], stack.dtype, SPACING)
    acc = Accumulator(r, vol, view, mode, device=device, **kw)
    parts, held, whole = [], [], []
    k = 0
    for n in chunks or [1] * stack.shape[0]:
        for _ in range(n):
            vol.append(stack[k])
            k += 1
        parts.append(acc.update().partial)
        held.append(acc.device_bytes)
        whole.append(r.device_bytes(vol))
    acc.close()
    return np.stack(parts), held, whole


@pytest.fixture(scope="module", params=["float", "fixed"])
def renderer(request, runtime):
    return Renderer(runtime=runtime, MARCH=request.param)


@pytest.mark.parametrize("mode", ["mip", "minip", "average", "nearest", "alpha"])
@pytest.mark.parametrize("rot", [(30, 20, 0), (0, 0, 0), (160, 25, 5)], ids=["behind", "axis", "in-front"])
def test_ring_gives_the_whole_volumes_image(renderer, mode, rot):
    stack = smooth_volume((10, 27, 31), np.uint16, seed=5)
    view = lscem.View(rotate=rot, size=(33, 25))
    ring, held, whole = _run(renderer, stack, view, mode, "ring", **_kw(mode))
    full, held_v, _ = _run(renderer, stack, view, mode, "volume", **_kw(mode))
    if renderer.base_params["MARCH"] == "fixed":
        np.testing.assert_array_equal(ring, full)
    else:
        np.testing.assert_allclose(ring, full, rtol=2e-6, atol=1e-6 * 4095)
        assert np.array_equal(ring[..., 1] > 0, full[..., 1] > 0)
    slice_bytes = stack[0].nbytes
    assert max(held[1:]) == 2 * slice_bytes          # two slices on the device, never more
    assert not any(whole)                             # the whole volume never uploaded
    assert held_v[-1] == stack.nbytes                 # device="volume": all of it


def test_shaded_ring_holds_the_gradients_neighbours(runtime):
    stack = smooth_volume((9, 22, 24), np.uint16, seed=2)
    view = lscem.View(rotate=(25, 30, 0), size=(26, 20))
    r = Renderer(runtime=runtime, MARCH="fixed")
    kw = {**_kw("alpha"), "shading": lscem.Shading()}
    ring, held, whole = _run(r, stack, view, "alpha", "ring", **kw)
    full, _, _ = _run(r, stack, view, "alpha", "volume", **kw)
    np.testing.assert_array_equal(ring, full)
    assert max(held[2:]) <= 4 * stack[0].nbytes and not any(whole)


def test_several_slices_per_update_and_a_view_change(runtime):
    """An update that absorbs three slices sizes the ring to them; a view change
    re-renders from all slices so far, then the ring shrinks back."""
    stack = smooth_volume((12, 20, 23), np.uint16, seed=9)
    view = lscem.View(rotate=(20, 15, 0), size=(24, 21))
    r = Renderer(runtime=runtime, MARCH="fixed")
    ring, held, _ = _run(r, stack, view, "mip", "ring", chunks=[2, 3, 1, 4, 2])
    full, _, _ = _run(r, stack, view, "mip", "volume", chunks=[2, 3, 1, 4, 2])
    np.testing.assert_array_equal(ring, full)
    assert held[1] == 4 * stack[0].nbytes           # slices 1..4 for the slab (1, 4]
    for device in ("ring", "volume"):
        vol = lscem.Volume.growing(stack.shape[1:], stack.shape[0], stack.dtype, SPACING)
        acc = Accumulator(r, vol, view, "mip", device=device)
        out = []
        for k in range(stack.shape[0]):
            vol.append(stack[k])
            acc.update()
            if k == 6:
                out.append(acc.set_view(view.replace(rotate=(-25, 10, 0))).partial)
                if device == "ring":
                    assert acc.device_bytes == 7 * stack[0].nbytes
        out.append(acc.update().partial)
        if device == "ring":
            assert acc.device_bytes == 2 * stack[0].nbytes and r.device_bytes(vol) == 0
        acc.close()
        if device == "ring":
            ring_out = out
    for a, b in zip(ring_out, out):
        np.testing.assert_array_equal(a, b)


def test_a_view_without_z_component_keeps_the_whole_volume(runtime):
    stack = smooth_volume((6, 18, 20), np.uint16, seed=1)
    view = lscem.View(rotate=(90, 0, 0), size=(20, 18))
    r = Renderer(runtime=runtime)
    ring, held, whole = _run(r, stack, view, "mip", "ring")
    full = r.render(lscem.Volume(stack, SPACING), view, "mip").partial
    np.testing.assert_allclose(ring[-1], full, rtol=1e-6, atol=1e-6 * 4095)
    assert whole[-1] == held[-1] == stack.nbytes


def test_an_mpi_slab_with_ghost_slices(runtime):
    """A rank's slab (z_offset, z_limits) through the ring equals it through the whole
    slab volume."""
    stack = smooth_volume((14, 19, 21), np.uint16, seed=3)
    view = lscem.View(rotate=(30, 25, 0), size=(22, 20))
    r = Renderer(runtime=runtime, MARCH="fixed")
    outs = {}
    for device in ("ring", "volume"):
        vol = lscem.Volume.growing(stack.shape[1:], 7, stack.dtype, SPACING, z_offset=5,
                                   global_nz=stack.shape[0])
        acc = Accumulator(r, vol, view, "mip", z_limits=(5, 10), device=device)
        seq = []
        for k in range(5, 12):
            vol.append(stack[k])
            seq.append(acc.update().partial)
        acc.close()
        outs[device] = np.stack(seq)
    np.testing.assert_array_equal(outs["ring"], outs["volume"])


def test_refill_checks_its_slices():
    v = lscem.Volume.growing((4, 5), 3, np.uint16, SPACING)
    with pytest.raises(VolumeError, match=r"refill takes \(n, 4, 5\) uint16"):
        v.refill(np.zeros((2, 4, 6), np.uint16), 3)
    with pytest.raises(VolumeError, match="1..3 slices"):
        v.refill(np.zeros((4, 4, 5), np.uint16), 3)
    with pytest.raises(VolumeError, match="z_offset"):
        v.refill(np.zeros((2, 4, 5), np.uint16), -1)
    g = v.generation
    v.refill(np.ones((2, 4, 5), np.uint16), 7)
    assert (v.nz, v.z_offset, v.generation) == (2, 7, g + 1) and v.data.sum() == 40


def test_unknown_device_is_refused(runtime):
    vol = lscem.Volume.growing((4, 5), 3, np.uint16, SPACING)
    with pytest.raises(lscem.RenderError, match="'ring' or 'volume'"):
        Accumulator(Renderer(runtime=runtime), vol, lscem.View(size=(5, 4)), "mip", device="gpu")


def test_update_without_read_feeds_the_display(runtime):
    """update(read=False) returns no image; display() catches up with the image that
    update() returns, without a second read for it."""
    import time

    stack = smooth_volume((6, 18, 20), np.uint16, seed=6)
    view = lscem.View(rotate=(30, 20, 0), size=(20, 18))
    r = Renderer(runtime=runtime)
    vols = [lscem.Volume.growing(stack.shape[1:], 6, stack.dtype, SPACING) for _ in range(2)]
    a, b = (Accumulator(r, v, view, "mip") for v in vols)
    for s in stack:
        for v in vols:
            v.append(s)
        up = a.update(read=False)
        assert up.image is None and up.partial is None and up.slices
        want = b.update().image
        assert b.display()[1] == vols[1].nz and np.array_equal(b.display()[0], want)
        t = time.monotonic()
        while a.display()[1] != vols[0].nz and time.monotonic() - t < 10:
            time.sleep(0.005)
        img, nz = a.display()
        assert nz == vols[0].nz and np.array_equal(img, want)
    a.close()
    b.close()


def test_session_report_names_the_live_images_device_bytes(tmp_path, runtime):
    """A session's live image holds the slices of its updates' slabs on the device
    (renders.live_device_bytes), and the session's renderer holds no copy of the whole
    volume without an overview."""
    from lscem.session import Session, SessionConfig, open_emulated

    stack = smooth_volume((5, 24, 20), np.uint16, seed=2)
    cfg = SessionConfig(slices=5, interval_s=0.0, step_um=2.0, pixel_um=(0.6, 0.5),
                        view=lscem.View(rotate=(30, 20, 0), size=(20, 16)), overview_view=None)
    r = Renderer(runtime=runtime)
    rig = open_emulated(stack, interval_s=0.0, step_um=2.0, imager_opts={"timeout_ms": 100},
                        relay_opts={"ack_margin_s": 0.02, "poll_s": 0.001})
    with rig:
        s = Session(rig.imager, rig.relay, tmp_path / "rec.tif", cfg, renderer=r,
                    backend=rig.backend)
        rep = s.run()
    held, one = rep["renders"]["live_device_bytes"], stack[0].nbytes
    # two slices per update; one that absorbs a batch of b slices reads b + 1
    assert 2 * one <= held <= max(2, rep["renders"]["max_batch"] + 1) * one
    assert r.device_bytes(s.volume) == 0


@pytest.mark.parametrize("rot", [(30, 20, 0), (160, 25, 5)], ids=["behind", "in-front"])
@pytest.mark.parametrize("lanes", [8, 16])
def test_full_and_partial_packets_load_and_store_the_image(runtime, lanes, rot):
    """Accumulation reads and writes the partial image a packet at a time (composite.h:
    whole float4 and a transpose for full packets of 8 or 16, lane by lane for the
    right edge's): a 35-pixel-wide image has both, and equals the full render of one
    ray per work-item."""
    stack = smooth_volume((7, 22, 35), np.uint16, seed=12)
    view = lscem.View(rotate=rot, size=(35, 19))
    r = Renderer(runtime=runtime, LANES=lanes, MARCH="fixed")
    seq, _, _ = _run(r, stack, view, "alpha", "ring", **_kw("alpha"))
    if rot[0] > 90:          # looking from below: early termination would cut the full ray
        kw = {**_kw("alpha"), "ert": 2.0}
        seq, _, _ = _run(r, stack, view, "alpha", "ring", **kw)
    else:
        kw = _kw("alpha")
    # against one ray per work-item (LANES=1: no packets, no transposes); with the
    # fixed-point march the samples are the same whatever the packet width
    one = Renderer(runtime=runtime, LANES=1, MARCH="fixed")
    full = one.render(lscem.Volume(stack, SPACING), view, "alpha", **kw).partial
    np.testing.assert_allclose(seq[-1], full, rtol=0, atol=2e-6)
    np.testing.assert_allclose(r.render(lscem.Volume(stack, SPACING), view, "alpha", **kw).partial,
                               full, rtol=0, atol=2e-6)
