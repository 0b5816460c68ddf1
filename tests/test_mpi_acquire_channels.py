"""Online accumulation of several channels over MPI (``lscem acquire --mpi --channels``,
lscem.cluster.online.MPIChannelAccumulator).

``mpi_scripts/acquire_channels_check.py`` runs, on 2 and 4 ranks, 2-channel cases of the
grey modes x 2 views (oblique, from below), coalesced updates, a view change, a given and
a resolved nearest threshold, default windows, shading, and alpha (each rank one ChannelVolume
merged per sample, one RGBA partial through the alpha swap; ert 2 and the default, a
view change), growing a 9-slice 40x32
volume per channel one batch at a time. The test replays each case with a
single-process :class:`lscem.multichannel.ChannelAccumulator` and compares, to the
standard of tests/test_mpi_acquire.py for one channel: each channel's image within 1e-5
of the value range, hit masks and average counts equal, extrema depths as one process's
on > 99 % of pixels; the resolved settings equal; the 8-bit blend within one level.

The CLI tests run ``mpiexec -n P python -m lscem.cli acquire --mpi --channels 0,1`` on
the emulator replaying a 2-channel ImageJ hyperstack and compare with the single-process
``lscem acquire --channels 0,1`` of the same acquisition (the recording voxel for voxel,
an ImageJ hyperstack of both channels; the live PNGs within one level), then the usage
errors (exit 2 on every rank, one message, nothing recorded) and the failures: a hung
rank, a rank's own error, an imager that stalls for good and one that starts lying about
its channels mid-session -- each a clear error with every slice completed before it kept,
in both channels.
"""

from __future__ import annotations

import json
import re
import sys

import numpy as np
import pytest
from PIL import Image

import lscem
from lscem.cluster.online import online_bounds
from lscem.io import read_channels
from lscem.multichannel import ChannelAccumulator
from lscem.render import Renderer

from conftest import smooth_volume
from test_mpi_render import SCRIPTS, _mpiexec

sys.path.insert(0, str(SCRIPTS))
import acquire_channels_check as acc_cases  # noqa: E402  (the case list)
from acquire_check import SPACING, view  # noqa: E402

TOL = 1e-5
NZ = 9
VRANGE = 4095.0


@pytest.fixture(scope="module")
def cstack(tmp_path_factory):
    d = tmp_path_factory.mktemp("mpi_acquire_channels")
    data = np.stack([smooth_volume((NZ, 32, 40), np.uint16, seed=s) for s in (11, 12)])
    np.save(d / "c2.npy", data)
    return d / "c2.npy", data


@pytest.fixture(scope="module")
def references(cstack, runtime):
    """case -> list of (images, partials, rgb8, nz) of a single-process ChannelAccumulator,
    and case -> its resolved settings."""
    _, data = cstack
    r = Renderer(runtime=runtime)
    refs, settings = {}, {}
    for name, mode, vi, skw, kw, batches, switch in acc_cases.cases(NZ):
        vols = [lscem.Volume.growing(data.shape[2:], NZ, data.dtype, SPACING)
                for _ in range(data.shape[0])]
        acc = ChannelAccumulator(r, vols, view(vi), mode,
                                 acc_cases.settings_of(skw, data.shape[0]), **kw)
        steps = []
        for b in batches:
            for _ in range(b):
                k = vols[0].nz
                for c in range(data.shape[0]):
                    vols[c].append(data[c, k])
            up = acc.update()
            steps.append((up.images, up.partial, up.rgb8, up.nz))
            if len(steps) in switch:
                up = acc.set_view(view(switch[len(steps)]))
                steps.append((up.images, up.partial, up.rgb8, up.nz))
        settings[name] = acc.settings.as_dict()
        acc.close()
        refs[name] = steps
    return refs, settings


def _compare(name, step, ref, got):
    mode = name.split("/")[0]
    imgs_ref, pars_ref, rgb8_ref, nz_ref = ref
    imgs = got[f"{name}/{step}/img"]
    pars = got[f"{name}/{step}/par"]
    assert int(got[f"{name}/{step}/nz"]) == nz_ref, (name, step)
    assert imgs.shape == imgs_ref.shape and pars.shape == pars_ref.shape, (name, step)
    if mode == "alpha":
        return _compare_alpha(name, step, ref, got)
    worst = 0.0
    for c in range(imgs_ref.shape[0]):
        img, img_ref, par, par_ref = imgs[c], imgs_ref[c], pars[c], pars_ref[c]
        where = f"{name} step {step} channel {c}"
        np.testing.assert_array_equal(np.isfinite(img), np.isfinite(img_ref), err_msg=where)
        both = np.isfinite(img_ref) & np.isfinite(img)
        err = float(np.max(np.abs(img[both].astype(np.float64) - img_ref[both]),
                           initial=0.0)) / VRANGE
        assert err <= TOL, f"{where}: max error {err:.3g} of the value range"
        worst = max(worst, err)
        if mode == "average":
            np.testing.assert_array_equal(par[..., 1], par_ref[..., 1], err_msg=where)
        if mode == "nearest":
            np.testing.assert_array_equal(par[..., 2] > 0, par_ref[..., 2] > 0, err_msg=where)
        if mode in ("mip", "minip"):
            some = par_ref[..., 1] > 0
            same = par[..., 2][some] == par_ref[..., 2][some]
            assert not some.any() or same.mean() > 0.99, f"{where}: {same.mean():.1%} depths"
    rgb8 = got[f"{name}/{step}/rgb8"]
    assert rgb8.shape == rgb8_ref.shape and rgb8.dtype == np.uint8
    assert np.abs(rgb8.astype(int) - rgb8_ref.astype(int)).max() <= 1, f"{name} {step} blend"
    return worst


def _compare_alpha(name, step, ref, got):
    """Alpha: every channel's update holds the one merged RGBA image; to the one-channel
    online standard (tests/test_mpi_acquire.py): 1e-5 absolute with ert > 1, plus
    1 - ert with the default early termination."""
    from lscem.render import ERT_DEFAULT

    imgs_ref, _, rgb8_ref, _ = ref
    imgs = got[f"{name}/{step}/img"]
    assert imgs.shape[-1] == 4 and imgs.shape[0] == 2, (name, step)
    for c in range(1, imgs.shape[0]):
        np.testing.assert_array_equal(imgs[c], imgs[0])           # one merged image
    tol = TOL if "each" in name or "batch" in name else (1.0 - ERT_DEFAULT) + TOL
    err = float(np.max(np.abs(imgs[0].astype(np.float64) - imgs_ref[0])))
    assert err <= tol, f"{name} step {step}: alpha max abs error {err:.3g} > {tol:.3g}"
    rgb8 = got[f"{name}/{step}/rgb8"]
    assert rgb8.shape == rgb8_ref.shape and rgb8.dtype == np.uint8
    assert np.abs(rgb8.astype(int) - rgb8_ref.astype(int)).max() <= 1, f"{name} {step} blend"
    return err


# ----------------------------------------------------------------------- MPI


@pytest.mark.mpi
@pytest.mark.parametrize("p", [2, 4])
def test_mpi_channel_accumulation_equals_single_process(p, cstack, references, tmp_path):
    path, data = cstack
    refs, settings = references
    out = tmp_path / f"acc-{p}.npz"
    code, so, se = _mpiexec(p, [sys.executable, SCRIPTS / "acquire_channels_check.py", path,
                                out], timeout=200.0)
    assert code == 0, f"rc={code}\nstdout:\n{so[-3000:]}\nstderr:\n{se[-3000:]}"
    got = np.load(out)
    meta = json.loads(str(got["meta"]))
    assert meta["p"] == p and meta["spec_channels"] == 2
    assert meta["report"]["channels"] == 2
    assert meta["report"]["channel_path"] == "one launch (CHANNELS=C), merged RGBA"  # last: alpha
    assert meta["paths"]["mip/0/each"] == "per-channel launches"
    assert all(meta["paths"][n] == "one launch (CHANNELS=C), merged RGBA"
               for n in refs if n.startswith("alpha"))
    worst = {}
    for name, steps in refs.items():
        assert meta["bounds"][name] == [list(b) for b in online_bounds(NZ, p)]
        assert meta["settings"][name] == settings[name], name
        for i, ref in enumerate(steps):
            m = name.split("/")[0] + ("-ert" if name == "alpha/2/view" else "")
            worst[m] = max(worst.get(m, 0.0), _compare(name, i, ref, got))
        # every rank reported both channels' kernel times
        assert all(len(r["channel_kernel_ms"]) == 2 and r["error"] is None
                   for r in meta["ranks"][name])
        # the partial that travels: one (H, W, 4) RGBA image for alpha, C side by side
        h, w = refs[name][0][0].shape[1:3]
        assert meta["partial_shape"][name] == [h, (1 if name.startswith("alpha") else 2) * w, 4]
    # from below the deep slab is in front
    assert meta["order"]["mip/1/each"] == list(range(p))[::-1]
    assert meta["order"]["mip/0/each"] == list(range(p))
    # the resolved defaults are the data's, not placeholders
    s = meta["settings"]["nearest/1/given"]["channels"]
    assert s[1]["threshold"] == 1500.0 and s[0]["threshold"] is not None
    assert meta["settings"]["mip/0/defaultwin"]["channels"][0]["window"] != [0.0, VRANGE]
    print(f"p={p} worst: " + ", ".join(f"{k} {v:.2g}" for k, v in sorted(worst.items())))


@pytest.mark.mpi
def test_channel_cases_are_not_vacuous(references):
    refs, _ = references
    for name, steps in refs.items():
        imgs, pars, rgb8, _ = steps[-1]
        assert rgb8[..., 0].max() > 0 and rgb8[..., 1].max() > 0, name  # both channels show
        if name.startswith("alpha"):
            assert imgs[0][..., 3].max() > 0.3, name                      # merged, opaque
            continue
        assert not np.array_equal(imgs[0], imgs[1]), name                # and they differ
        if name.startswith("nearest"):
            assert (pars[:, ..., 2] > 0).any(), name
    assert not np.array_equal(refs["mip/0/each"][1][2], refs["mip/0/each"][-1][2])


# ----------------------------------------------------------------------- CLI

TINY = ["--interval", "0", "--size", "40x32", "--overview-size", "40x32",
        "--rotate", "30,20,0", "--channels", "0,1"]


@pytest.fixture(scope="module")
def two_tif(cstack, tmp_path_factory):
    from test_multichannel_cli import write_hyperstack

    _, data = cstack
    path = tmp_path_factory.mktemp("mpi_acquire_channels_cli") / "two.tif"
    write_hyperstack(path, data)
    return path


def _acquire(p, out, *extra, source, timeout=150.0, script=None, env_extra=None):
    from test_mpi_render import _env

    argv = [sys.executable, "-m", "lscem.cli"] if script is None else [sys.executable, script]
    return _mpiexec(p, [*argv, "acquire", "--mpi", "--source", source, *TINY, "--out", out,
                        *extra], timeout=timeout, env=_env(**(env_extra or {})))


def _live(folder, k):
    with Image.open(folder / "slices" / f"acc-{k:04d}.png") as im:
        assert im.mode == "RGB"
        return np.asarray(im, int)


@pytest.fixture(scope="module")
def single(two_tif, tmp_path_factory):
    """The single-process ``lscem acquire --channels 0,1`` of the same acquisition."""
    from lscem.cli import main

    out = tmp_path_factory.mktemp("one") / "one"
    assert main(["acquire", "--source", str(two_tif), *TINY, "--mode", "nearest",
                 "--interval", "0.05", "--quiet", "--out", str(out)]) == 0
    return out


@pytest.mark.mpi
@pytest.mark.parametrize("p", [2, 4])
def test_cli_acquire_mpi_channels_equals_one_process(p, two_tif, single, cstack, tmp_path):
    import tifffile

    _, data = cstack
    out = tmp_path / "mpi"
    # a cadence the ranks keep up with, so most live images are composited over MPI
    code, so, se = _acquire(p, out, "--mode", "nearest", "--interval", "0.05", "--no-backfill",
                            source=two_tif)
    assert code == 0, f"stdout:\n{so[-3000:]}\nstderr:\n{se[-3000:]}"
    assert f"MPI: {p} ranks" in so and "channels 0,1" in so
    assert len([ln for ln in so.splitlines() if ln.startswith("slice ")]) == NZ
    # the recording: both channels, voxel for voxel, an ImageJ hyperstack as one process's
    rec, one_rec = out / "recording.tif", single / "recording.tif"
    np.testing.assert_array_equal(read_channels(rec).data, data)
    np.testing.assert_array_equal(read_channels(rec).data, read_channels(one_rec).data)
    with tifffile.TiffFile(rec) as t, tifffile.TiffFile(one_rec) as u:
        assert t.is_imagej and t.imagej_metadata["channels"] == 2
        assert t.series[0].shape == u.series[0].shape == (NZ, 2, 32, 40)
        assert len(t.pages) == len(u.pages) == 2 * NZ
    rep = json.loads((out / "session.json").read_text())
    one = json.loads((single / "session.json").read_text())
    assert rep["error"] is None and rep["render_error"] is None and rep["totals"]["complete"]
    assert rep["channels"] == one["channels"]            # colours, windows, Otsu thresholds
    assert rep["channels"]["channels"][0]["window"] == [0.0, VRANGE]   # fixed: full scale
    m = rep["mpi"]
    assert m["ranks"] == p and m["channels"] == 2 and m["channel_path"] == "per-channel launches"
    assert m["bounds"] == [list(b) for b in online_bounds(NZ, p)]
    assert m["error"] is None and not m["aborted"]
    assert sorted(s["index"] for s in m["per_slice"]) == list(range(NZ))
    # one swap per update carries both channels: (H, 2W, 4) float32 in the swap
    assert all(len(r["channel_kernel_ms"]) == 2 for u in m["log"] for r in u["ranks"])
    assert all(s["composite_bytes"] > 0 for s in m["per_slice"])
    # the live images composited over MPI (no backfill: every PNG is an MPI update's)
    made = sorted(int(f.stem[4:]) for f in (out / "slices").glob("acc-*.png"))
    assert NZ in made and len(made) >= 3, made
    for k in made:
        assert np.abs(_live(out, k) - _live(single, k)).max() <= 1, k
    for name in ("overview.png", "newest.png", "side.png", "montage.png", "accumulation.gif"):
        assert (out / name).is_file(), name


@pytest.mark.mpi
def test_cli_acquire_mpi_channels_coalesced_and_backfilled(two_tif, tmp_path):
    """At interval 0 the updates coalesce; the live images of every count are written
    (the MPI ones and those replayed on rank 0) and equal one process's."""
    from lscem.cli import main

    out = tmp_path / "mpi"
    code, so, se = _acquire(2, out, "--mode", "average", "--quiet", source=two_tif)
    assert code == 0, f"stdout:\n{so[-3000:]}\nstderr:\n{se[-3000:]}"
    assert main(["acquire", "--source", str(two_tif), *TINY, "--mode", "average", "--quiet",
                 "--out", str(tmp_path / "one")]) == 0
    for k in range(1, NZ + 1):
        assert np.abs(_live(out, k) - _live(tmp_path / "one", k)).max() <= 1, k


@pytest.fixture(scope="module")
def single_alpha(two_tif, tmp_path_factory):
    """The single-process ``lscem acquire --channels 0,1 --mode alpha``."""
    from lscem.cli import main

    out = tmp_path_factory.mktemp("one_alpha") / "one"
    assert main(["acquire", "--source", str(two_tif), *TINY, *ALPHA, "--interval", "0.05",
                 "--quiet", "--out", str(out)]) == 0
    return out


#: alpha's transfer functions given: left out, each channel's default ramp comes from the
#: slices present at the first update, which the cadence decides (as in one process)
ALPHA = ["--mode", "alpha", "--tf", "1700,3400", "--tf", "2100,3900,0.2"]


@pytest.mark.mpi
def test_cli_acquire_mpi_channels_alpha_equals_one_process(two_tif, single_alpha, cstack,
                                                           tmp_path):
    """``acquire --mpi --channels 0,1 --mode alpha`` on 2 ranks: each rank one
    ChannelVolume of its slab, one merged RGBA partial per update through the alpha swap;
    the recording voxel-equal, every live image and the final one within one level of
    the single-process session's, the same settings."""
    _, data = cstack
    out = tmp_path / "mpi"
    code, so, se = _acquire(2, out, *ALPHA, "--interval", "0.05", "--no-backfill",
                            source=two_tif)
    assert code == 0, f"stdout:\n{so[-3000:]}\nstderr:\n{se[-3000:]}"
    assert "MPI: 2 ranks" in so and "channels 0,1" in so
    np.testing.assert_array_equal(read_channels(out / "recording.tif").data, data)
    np.testing.assert_array_equal(read_channels(out / "recording.tif").data,
                                  read_channels(single_alpha / "recording.tif").data)
    rep = json.loads((out / "session.json").read_text())
    one = json.loads((single_alpha / "session.json").read_text())
    assert rep["error"] is None and rep["render_error"] is None and rep["totals"]["complete"]
    assert rep["channels"] == one["channels"]
    m = rep["mpi"]
    assert m["channels"] == 2 and m["operator"] == "over"
    assert m["channel_path"] == "one launch (CHANNELS=C), merged RGBA"
    assert m["error"] is None and not m["aborted"]
    assert sorted(s["index"] for s in m["per_slice"]) == list(range(NZ))
    # one RGBA image in the swap: (H, W, 4) float32, not two side by side
    h, w = 32, 40
    assert all(sum(r["bytes_sent"] for r in u["ranks"]) == h * w * 16 for u in m["log"]), \
        [sum(r["bytes_sent"] for r in u["ranks"]) for u in m["log"]]
    made = sorted(int(f.stem[4:]) for f in (out / "slices").glob("acc-*.png"))
    assert NZ in made and len(made) >= 3, made
    for k in made:
        assert np.abs(_live(out, k) - _live(single_alpha, k)).max() <= 1, k
    last = _live(out, NZ)
    assert last[..., 1].max() > 50 and last[..., 0].max() > 50          # green and magenta
    for name in ("overview.png", "montage.png"):
        with Image.open(out / name) as a, Image.open(single_alpha / name) as b:
            assert a.size == b.size
            assert np.abs(np.asarray(a, int) - np.asarray(b, int)).max() <= 1, name


CLI_ERRORS = [
    # checked on every rank at start-up
    (2, ["--mode", "alpha", "--shade"], "--shade with --mode alpha takes one channel"),
    (4, ["--colors", "green"], "--colors gives 1 colour(s) for 2 channel(s)"),
    (2, ["--window", "0,10", "--window", "0,20", "--window", "0,30"],
     "--window given 3 times for 2 channel(s)"),
    # checked by rank 0's session set-up, every rank ends with its status
    (4, ["--channels", "0,2"], "channel 2 out of range"),
    (2, ["--channels", "0,1", "--inject-motion", "1,1"], "--inject-motion moves one channel"),
]


@pytest.mark.mpi
@pytest.mark.parametrize("p, argv, pattern", CLI_ERRORS,
                         ids=[f"p{p}-{a[0].lstrip('-')}" for p, a, _ in CLI_ERRORS])
def test_cli_channel_usage_errors_stop_every_rank(p, argv, pattern, two_tif, tmp_path):
    out = tmp_path / "x"
    code, so, se = _acquire(p, out, *argv, source=two_tif, timeout=120.0)
    assert code == 2, f"rc={code}\nstdout:\n{so[-3000:]}\nstderr:\n{se[-3000:]}"
    assert pattern in se, se[-3000:]
    assert se.count("lscem: error") == 1, se                # printed once, by rank 0
    assert not (out / "recording.tif").exists()


@pytest.mark.mpi
def test_cli_channels_phantom_is_a_usage_error(tmp_path):
    from test_mpi_render import _env

    code, so, se = _mpiexec(2, [sys.executable, "-m", "lscem.cli", "acquire", "--mpi",
                                "--phantom-shape", "6x20x20", "--interval", "0",
                                "--channels", "0,1", "--out", tmp_path / "x"],
                            timeout=120.0, env=_env())
    assert code == 2 and "the built-in phantom has one channel" in se, se[-3000:]
    assert se.count("lscem: error") == 1, se


def _kept(out, n, data):
    """The recording holds exactly the first n slices of both channels, and every live
    image up to n is there."""
    cs = read_channels(out / "recording.tif")
    np.testing.assert_array_equal(cs.data, data[:, :n])
    rep = json.loads((out / "session.json").read_text())
    assert rep["totals"]["slices"] == n
    return rep


#: the failures' modes: a grey mode (C partials side by side) and alpha (one merged one)
FAIL_MODES = {"mip": ["--mode", "mip"], "alpha": ALPHA}


@pytest.mark.mpi
@pytest.mark.parametrize("mode", list(FAIL_MODES))
def test_cli_channels_hung_rank_clear_error_recording_intact(mode, two_tif, cstack, tmp_path):
    _, data = cstack
    out = tmp_path / "hang"
    code, so, se = _acquire(3, out, *FAIL_MODES[mode], script=SCRIPTS / "acquire_fail.py",
                            source=two_tif,
                            env_extra={"LSCEM_MPI_TIMEOUT": "3", "ACQUIRE_FAIL": "sleep:2:7"})
    assert code != 0, f"stdout:\n{so[-3000:]}\nstderr:\n{se[-3000:]}"
    assert re.search(r"lscem: error: rendering failed: ClusterError: rank 0: .*rank 2", se), \
        se[-3000:]
    assert "aborted after a compositing failure" in se
    rep = _kept(out, NZ, data)                  # capture went on: every slice of both
    assert rep["render_error"]["type"] == "ClusterError"
    assert rep["mpi"]["aborted"] and "rank 2" in rep["mpi"]["error"]
    assert (out / "slices" / "acc-0001.png").is_file()


@pytest.mark.mpi
@pytest.mark.parametrize("mode", list(FAIL_MODES))
def test_cli_channels_rank_error_reported_without_hang(mode, two_tif, cstack, tmp_path):
    _, data = cstack
    out = tmp_path / "raise"
    code, so, se = _acquire(2, out, *FAIL_MODES[mode], script=SCRIPTS / "acquire_fail.py",
                            source=two_tif,
                            env_extra={"LSCEM_MPI_TIMEOUT": "20", "ACQUIRE_FAIL": "raise:1:6"})
    assert code == 1, f"stdout:\n{so[-3000:]}\nstderr:\n{se[-3000:]}"
    assert "rank 1: RuntimeError: planted failure" in se
    rep = _kept(out, NZ, data)
    assert not rep["mpi"]["aborted"] and "planted failure" in rep["mpi"]["error"]


@pytest.mark.mpi
@pytest.mark.parametrize("mode", list(FAIL_MODES))
def test_cli_channels_imager_stalls_for_good(mode, two_tif, cstack, tmp_path):
    """The imager's bulk endpoint stalls on frame 4 at every re-request: a clear device
    error, exit 1, the 4 slices before it kept in both channels and composited over MPI."""
    _, data = cstack
    out = tmp_path / "stall"
    code, so, se = _acquire(2, out, *FAIL_MODES[mode], "--fault", "stall=4", "--fault-repeat",
                            "99", source=two_tif)
    assert code == 1, f"stdout:\n{so[-3000:]}\nstderr:\n{se[-3000:]}"
    line = [ln for ln in se.splitlines() if ln.startswith("lscem: error:")]
    assert len(line) == 1 and "kept the 4 completed slice(s) of 9" in line[0], se[-3000:]
    rep = _kept(out, 4, data)
    assert rep["error"]["slices_kept"] == 4 and rep["render_error"] is None
    assert rep["mpi"]["error"] is None and not rep["mpi"]["aborted"]
    assert sorted(s["index"] for s in rep["mpi"]["per_slice"]) == [0, 1, 2, 3]
    assert [f.name for f in sorted((out / "slices").glob("acc-*.png"))] == [
        f"acc-{k:04d}.png" for k in range(1, 5)]


@pytest.mark.mpi
def test_cli_channels_imager_lies_mid_session(two_tif, cstack, tmp_path):
    """From frame 5 on the imager's headers claim one channel of the two configured: the
    driver refuses those frames (a clear FrameError), exit 1, slices 0..4 kept."""
    _, data = cstack
    out = tmp_path / "lie"
    code, so, se = _acquire(2, out, script=SCRIPTS / "acquire_lie.py", source=two_tif,
                            env_extra={"ACQUIRE_LIE": "5:header_channels:1"})
    assert code == 1, f"stdout:\n{so[-3000:]}\nstderr:\n{se[-3000:]}"
    line = [ln for ln in se.splitlines() if ln.startswith("lscem: error:")]
    assert len(line) == 1, se[-3000:]
    assert re.search(r"FrameError: .*frame 5.*1 channel\(s\), configured 2", line[0]), line[0]
    assert "kept the 5 completed slice(s) of 9" in line[0]
    rep = _kept(out, 5, data)
    assert rep["error"]["type"] == "FrameError" and rep["render_error"] is None
    assert not rep["mpi"]["aborted"]
