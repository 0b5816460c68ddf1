"""Online accumulation over MPI (lscem.cluster.online, ``lscem acquire --mpi``).

``mpi_scripts/acquire_check.py`` runs, on 1, 2 and 3 ranks, cases of 5 modes x 2 views
(oblique, and from below: visibility order reversed), plus coalesced updates and a view
change, growing a 9-slice 40x32 volume one batch at a time; rank 0 stores its image after
every update. The test replays each case with a single-process :class:`lscem.Accumulator`
and compares: 1e-5 of the value range (mip, minip, average, nearest), equal hit masks
and average counts, 1e-5 absolute for alpha without early termination (``ert=2``).
The CLI tests run ``mpiexec -n P python -m lscem.cli acquire --mpi`` on the emulator
(recording bit-exact, every output written) and with a hung rank (a clear error, a
non-zero exit, the recording of every slice intact).

Every ``mpiexec`` runs in its own process group with a timeout (see test_mpi_render).
"""

from __future__ import annotations

import json
import re
import sys

import numpy as np
import pytest

import lscem
from lscem.accumulate import Accumulator
from lscem.cluster.online import SlabAccumulator, online_bounds
from lscem.phantom import PHANTOM_SPACING, phantom
from lscem.recording import read_recording
from lscem.render import Renderer

from conftest import smooth_volume
from test_mpi_render import SCRIPTS, _mpiexec

sys.path.insert(0, str(SCRIPTS))
import acquire_check as ac  # noqa: E402  (the case list: one source of truth)

TOL = 1e-5
NZ = 9


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    d = tmp_path_factory.mktemp("mpi_acquire")
    data = smooth_volume((NZ, 32, 40), np.uint16, seed=11)
    np.save(d / "stack.npy", data)
    return d / "stack.npy", data


@pytest.fixture(scope="module")
def references(stack, runtime):
    """case -> list of (image, partial, nz) of a single-process Accumulator."""
    _, data = stack
    r = Renderer(runtime=runtime)
    refs = {}
    for name, mode, vi, kw, batches, switch in ac.cases(NZ):
        vol = lscem.Volume.growing(data.shape[1:], NZ, data.dtype, ac.SPACING)
        acc = Accumulator(r, vol, ac.view(vi), mode, **kw)
        steps = []
        for b in batches:
            for _ in range(b):
                vol.append(data[vol.nz])
            up = acc.update()
            steps.append((up.image, up.partial, up.nz))
            if len(steps) in switch:
                up = acc.set_view(ac.view(switch[len(steps)]))
                steps.append((up.image, up.partial, up.nz))
        acc.close()
        refs[name] = steps
    return refs


# ----------------------------------------------------------------------- in-process


def test_online_bounds_and_growing_slab_volume():
    assert online_bounds(9, 3) == [(0, 3), (3, 6), (6, 8)]
    assert online_bounds(3, 4) == [(0, 1), (1, 2)]      # fewer cells than ranks
    assert online_bounds(1, 2) == [(0, 1)]              # one slice: a capacity of 2
    v = lscem.Volume.growing((4, 5), 3, np.uint8, (1, 1, 1), z_offset=6, global_nz=9)
    assert (v.z_offset, v.global_nz, v.capacity, v.nz) == (6, 9, 3, 0)
    assert lscem.Volume.growing((4, 5), 3, np.uint8, (1, 1, 1)).global_nz == 3


@pytest.mark.parametrize("rotate", [(30, 20, 0), (180, 0, 0)])
def test_slab_accumulators_composite_to_the_whole(runtime, rotate):
    """Without MPI: slab accumulators composited in visibility order equal one
    accumulator on the whole volume after every slice (the core of the MPI path)."""
    from lscem.cluster import composite_reference, empty_image, visibility_order
    from lscem.render import finish

    data = smooth_volume((NZ, 32, 40), np.uint16, seed=11)
    r = Renderer(runtime=runtime)
    view = lscem.View(rotate=rotate, size=(40, 32))
    whole = lscem.Volume.growing(data.shape[1:], NZ, data.dtype, ac.SPACING)
    ref = Accumulator(r, whole, view, "alpha", ert=2.0, tf=r.default_tf(lscem.Volume(data[:1], ac.SPACING)))
    bounds = online_bounds(NZ, 3)
    slabs = []
    for z0, z1 in bounds:
        v = lscem.Volume.growing(data.shape[1:], z1 - z0 + 1, data.dtype, ac.SPACING,
                                 z_offset=z0, global_nz=NZ)
        slabs.append((v, SlabAccumulator(r, v, view, "alpha", ert=2.0, tf=ref._kw["tf"])))
    g = lscem.ray_geometry(view, data.shape, ac.SPACING)
    order = visibility_order(bounds, float(g.dstep[2]))
    assert order == ([0, 1, 2] if rotate[0] == 30 else [2, 1, 0])
    for k in range(NZ):
        whole.append(data[k])
        want = ref.update()
        parts = []
        for (v, a), (z0, z1) in zip(slabs, bounds):
            if z0 <= k <= z1:
                v.append(data[k])
            up = a.update()
            parts.append(up.partial if a.nz_done else empty_image(up.partial.shape, "over"))
        got, _ = finish("alpha", composite_reference(parts, "over", order).astype(np.float32))
        assert np.abs(got - want.image).max() <= TOL, k
    assert want.image[..., 3].max() > 0.1


# ----------------------------------------------------------------------- MPI


def _compare(name, step, ref, got):
    mode = name.split("/")[0]
    img_ref, par_ref, nz_ref = ref
    img = got[f"{name}/{step}/img"]
    par = got[f"{name}/{step}/par"]
    assert int(got[f"{name}/{step}/nz"]) == nz_ref, (name, step)
    assert img.shape == img_ref.shape, (name, step)
    if mode == "alpha":
        err = float(np.max(np.abs(img - img_ref)))
        assert err <= TOL, f"{name} step {step}: alpha max abs error {err:.3g}"
        return err
    vrange = 4095.0
    both = np.isfinite(img_ref) & np.isfinite(img)
    np.testing.assert_array_equal(np.isfinite(img), np.isfinite(img_ref), err_msg=f"{name} {step}")
    err = float(np.max(np.abs(img[both].astype(np.float64) - img_ref[both]), initial=0.0)) / vrange
    assert err <= TOL, f"{name} step {step}: max error {err:.3g} of the value range"
    if mode == "average":
        np.testing.assert_array_equal(par[..., 1], par_ref[..., 1], err_msg=f"{name} {step}")
    if mode == "nearest":
        np.testing.assert_array_equal(par[..., 2] > 0, par_ref[..., 2] > 0, err_msg=f"{name} {step}")
    if mode in ("mip", "minip"):
        # the depth of the extremum (ray depth, µm) travels with its value
        some = par_ref[..., 1] > 0
        same = par[..., 2][some] == par_ref[..., 2][some]
        assert not some.any() or same.mean() > 0.99, f"{name} step {step}: {same.mean():.1%} of depths as one process"
    return err


@pytest.mark.mpi
@pytest.mark.parametrize("p", [1, 2, 3])
def test_mpi_accumulation_equals_single_process(p, stack, references, tmp_path):
    path, _ = stack
    out = tmp_path / f"acc-{p}.npz"
    code, so, se = _mpiexec(p, [sys.executable, SCRIPTS / "acquire_check.py", path, out],
                            timeout=150.0)
    assert code == 0, f"rc={code}\nstdout:\n{so[-3000:]}\nstderr:\n{se[-3000:]}"
    got = np.load(out)
    meta = json.loads(str(got["meta"]))
    assert meta["p"] == p
    worst = {}
    for name, steps in references.items():
        assert meta["bounds"][name] == [list(b) for b in online_bounds(NZ, p)]
        for i, ref in enumerate(steps):
            err = _compare(name, i, ref, got)
            worst[name.split("/")[0]] = max(worst.get(name.split("/")[0], 0.0), err)
    # from below the deep slab is in front
    assert meta["order"]["mip/1/each"] == list(range(p))[::-1]
    assert meta["order"]["mip/0/each"] == list(range(p))
    log = meta["log"][-1]
    assert len(log["ranks"]) == p and all(r["error"] is None for r in log["ranks"])
    if p > 1:
        assert log["composite_bytes"] > 0
    print(f"p={p} worst: " + ", ".join(f"{k} {v:.2g}" for k, v in sorted(worst.items())))


@pytest.mark.mpi
def test_cases_are_not_vacuous(references):
    for name, steps in references.items():
        img = steps[-1][0]
        if name.startswith("alpha"):
            assert img[..., 3].max() > 0.1, name
        if name.startswith("nearest"):
            assert (steps[-1][1][..., 2] > 0).any(), name
    # the image really changes as slices arrive
    assert not np.array_equal(references["mip/0/each"][1][0], references["mip/0/each"][-1][0])


# ----------------------------------------------------------------------- CLI

TINY = ["--interval", "0", "--phantom-shape", f"{NZ}x32x40", "--size", "40x32",
        "--overview-size", "40x32", "--rotate", "30,20,0"]


def _acquire(p, out, *extra, timeout=120.0, script=None, env_extra=None):
    from test_mpi_render import _env

    argv = [sys.executable, "-m", "lscem.cli"] if script is None else [sys.executable, script]
    return _mpiexec(p, [*argv, "acquire", "--mpi", *TINY, "--out", out, *extra],
                    timeout=timeout, env=_env(**(env_extra or {})))


@pytest.mark.mpi
def test_cli_acquire_mpi_writes_every_output(tmp_path):
    from PIL import Image

    from lscem.cli import main

    out = tmp_path / "mpi"
    code, so, se = _acquire(3, out, "--mode", "average")
    assert code == 0, f"stdout:\n{so[-3000:]}\nstderr:\n{se[-3000:]}"
    assert len([ln for ln in so.splitlines() if ln.startswith("slice ")]) == NZ
    assert "MPI: 3 ranks" in so
    data, spacing, depths, _ = read_recording(out / "recording.tif")
    np.testing.assert_array_equal(data, phantom((NZ, 32, 40)))
    assert spacing == pytest.approx(PHANTOM_SPACING)
    for k in range(1, NZ + 1):
        with Image.open(out / "slices" / f"acc-{k:04d}.png") as im:
            assert im.size == (40, 32)
    with Image.open(out / "accumulation.gif") as gif:
        assert gif.n_frames == NZ
    assert (out / "overview.png").stat().st_size > 0
    rep = json.loads((out / "session.json").read_text())
    assert rep["error"] is None and rep["render_error"] is None and rep["totals"]["complete"]
    m = rep["mpi"]
    assert m["ranks"] == 3 and m["bounds"] == [[0, 3], [3, 6], [6, 8]]
    assert m["operator"] == "sum" and m["error"] is None and not m["aborted"]
    assert sorted(s["index"] for s in m["per_slice"]) == list(range(NZ))
    assert all(s["composite_ms"] >= 0 and s["composite_bytes"] > 0 for s in m["per_slice"])
    assert all(len(u["ranks"]) == 3 for u in m["log"])
    # the live images equal one process's (8-bit PNGs: allow one level)
    assert main(["acquire", *TINY, "--mode", "average", "--quiet",
                 "--out", str(tmp_path / "one")]) == 0
    for k in (1, 4, NZ):
        a = np.asarray(Image.open(out / "slices" / f"acc-{k:04d}.png"), int)
        b = np.asarray(Image.open(tmp_path / "one" / "slices" / f"acc-{k:04d}.png"), int)
        assert np.abs(a - b).max() <= 1, k


@pytest.mark.mpi
def test_cli_hung_rank_clear_error_recording_intact(tmp_path):
    out = tmp_path / "hang"
    code, so, se = _acquire(3, out, "--mode", "mip", script=SCRIPTS / "acquire_fail.py",
                            env_extra={"LSCEM_MPI_TIMEOUT": "3", "ACQUIRE_FAIL": "sleep:2:7"},
                            timeout=120.0)
    assert code != 0, f"stdout:\n{so[-3000:]}\nstderr:\n{se[-3000:]}"
    assert re.search(r"lscem: error: rendering failed: ClusterError: rank 0: .*rank 2", se), se[-3000:]
    assert "aborted after a compositing failure" in se
    # every slice was still captured and recorded, bit for bit
    data, _, _, _ = read_recording(out / "recording.tif")
    np.testing.assert_array_equal(data, phantom((NZ, 32, 40)))
    rep = json.loads((out / "session.json").read_text())
    assert rep["render_error"]["type"] == "ClusterError"
    assert rep["mpi"]["aborted"] and "rank 2" in rep["mpi"]["error"]
    assert rep["totals"]["slices"] == NZ


@pytest.mark.mpi
def test_cli_rank_error_reported_without_hang(tmp_path):
    out = tmp_path / "raise"
    code, so, se = _acquire(2, out, script=SCRIPTS / "acquire_fail.py",
                            env_extra={"LSCEM_MPI_TIMEOUT": "20", "ACQUIRE_FAIL": "raise:1:6"})
    assert code == 1, f"stdout:\n{so[-3000:]}\nstderr:\n{se[-3000:]}"
    assert "rank 1: RuntimeError: planted failure" in se
    data, _, _, _ = read_recording(out / "recording.tif")
    assert data.shape[0] == NZ
    rep = json.loads((out / "session.json").read_text())
    assert not rep["mpi"]["aborted"] and "planted failure" in rep["mpi"]["error"]


@pytest.mark.mpi
def test_cli_acquire_mpi_serves_the_page(tmp_path):
    """``mpiexec -n 2 lscem acquire --mpi --serve 0 --quiet``: rank 0 serves the page (its
    URL the first line), the session's report names it; the live images are the MPI
    composite, as without the page."""
    out = tmp_path / "mpi"
    code, so, se = _acquire(2, out, "--serve", "0", "--quiet")
    assert code == 0, f"stdout:\n{so[-3000:]}\nstderr:\n{se[-3000:]}"
    first = so.splitlines()[0]
    assert first.startswith("http://127.0.0.1:") and first.endswith("/")
    rep = json.loads((out / "session.json").read_text())
    assert rep["totals"]["complete"] and rep["mpi"]["ranks"] == 2
    assert rep["live_page"]["url"] == first
    assert [r["index"] for r in rep["quality"]["rows"]] == list(range(NZ))


@pytest.mark.mpi
def test_cli_acquire_mpi_motion_correct_equals_one_process(tmp_path):
    """Rank 0 registers each slice before the ranks get it: the MPI live images and the
    shifts are those of one process (injected probe motion, --motion-correct)."""
    from PIL import Image

    from lscem.cli import main

    extra = ["--inject-motion", "1.5,-1", "--motion-correct", "--quiet"]
    out = tmp_path / "mpi"
    code, so, se = _acquire(2, out, *extra)
    assert code == 0, f"stdout:\n{so[-3000:]}\nstderr:\n{se[-3000:]}"
    assert main(["acquire", *TINY, *extra, "--out", str(tmp_path / "one")]) == 0
    a_rep = json.loads((out / "session.json").read_text())
    b_rep = json.loads((tmp_path / "one" / "session.json").read_text())
    assert a_rep["motion"]["corrected"] and a_rep["motion"]["shifts_px"] == b_rep["motion"]["shifts_px"]
    assert any(any(s) for s in a_rep["motion"]["shifts_px"][1:])     # it did move them
    for k in (2, 5, NZ):
        a = np.asarray(Image.open(out / "slices" / f"acc-{k:04d}.png"), int)
        b = np.asarray(Image.open(tmp_path / "one" / "slices" / f"acc-{k:04d}.png"), int)
        assert np.abs(a - b).max() <= 1, k
