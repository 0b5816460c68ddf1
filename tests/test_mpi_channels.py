"""Multi-channel sort-last rendering over MPI (``MPIRenderer.render_channels``,
``mpiexec ... lscem render --mpi --channels``).

One ``mpiexec`` launch per rank count (2, 4) renders 2- and 3-channel stacks (uneven slabs:
24 and 20 slices) in the grey modes and alpha, four views (``mpi_scripts/channels_check.py``); the
test renders the same in this process with :func:`lscem.multichannel.render_channels` and
compares to the standard of tests/test_mpi_render.py: per channel 1e-5 of the value range,
exact sample counts and hit masks (every sample taken by exactly one rank); the resolved
settings (default windows, Otsu thresholds) exactly; the composited partial of each
channel bit for bit that of the channel rendered alone over MPI (one swap carrying all
channels is C swaps); the blend against a float64 blend written here from the rule in
lscem.colour's docstring. Alpha with several channels (each rank one launch of its slab's
channels merged per sample, one RGBA partial through the alpha swap) against the
single-process one-launch render to the one-channel MPI alpha standard: 1e-5 absolute
with ``ert > 1``, plus ``1 - ert`` with early termination; the 8-bit picture within one
level; the resolved transfer functions equal; one image's bytes in the swap.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

import lscem
from lscem.cluster import simulate_composite, stack_partials, unstack_partials
from lscem.multichannel import render_channels
from lscem.render import Renderer

from conftest import smooth_volume

SCRIPTS = Path(__file__).parent / "mpi_scripts"
sys.path.insert(0, str(SCRIPTS))
import channels_check as cc  # noqa: E402  (the case list)
from test_mpi_render import _mpiexec  # noqa: E402

TOL = 1e-5


def _blend_reference(images, colours, windows):
    """The additive rule, written out in float64: each channel windowed to [0, 1] (NaN
    -> 0), times its colour, summed, clipped."""
    out = np.zeros(images.shape[1:] + (3,))
    for img, k, (lo, hi) in zip(images.astype(np.float64), colours, windows):
        w = (img - lo) / (hi - lo)
        w = np.where(np.isfinite(w), np.minimum(np.maximum(w, 0.0), 1.0), 0.0)
        out += w[..., None] * np.asarray(k, np.float64)
    return np.minimum(np.maximum(out, 0.0), 1.0)


def _rows_sent(p, rank, height, order):
    """Rows a rank sends in the fold and the swap rounds of the schedule."""
    from lscem.cluster import plan_binary_swap

    pl = plan_binary_swap(p, order.index(rank), height)
    rows = height if pl.fold is not None and pl.fold[0] == "send" else 0
    return rows + sum(rd.send[1] - rd.send[0] for rd in pl.rounds)


# ----------------------------------------------------------------------- in-process


@pytest.mark.parametrize("op", ["max", "min", "sum", "nearest", "over"])
@pytest.mark.parametrize("p", [1, 2, 3, 4, 5])
def test_stacked_swap_is_per_channel_swaps(op, p):
    # the binary-swap schedule (simulate_composite: the same plan and in-place kernels as
    # composite) on C images side by side equals it on each channel alone, bit for bit
    rng = np.random.default_rng(p)
    c, h, w = 3, 7, 5
    imgs = rng.random((p, c, h, w, 4)).astype(np.float32)
    imgs[..., 1] = np.round(imgs[..., 1] * 4)      # ties in nearest's depth and counts
    imgs[..., 0] = np.round(imgs[..., 0] * 8)      # ties in max / min
    if op == "over":
        imgs[..., :3] *= imgs[..., 3:4]
    order = list(rng.permutation(p))
    stacked = simulate_composite([stack_partials(list(imgs[r])) for r in range(p)], op, order)
    got = unstack_partials(stacked, c)
    for k in range(c):
        alone = simulate_composite([imgs[r, k] for r in range(p)], op, order)
        assert got[k].tobytes() == alone.tobytes(), (op, p, k)
    # and the reference of the exact operators (any grouping gives the same pixels)
    if op in ("max", "min", "nearest"):
        from lscem.cluster import composite_reference

        for k in range(c):
            ref = composite_reference([imgs[r, k] for r in range(p)], op, order,
                                      dtype=np.float32)
            np.testing.assert_array_equal(got[k], ref)


def test_stack_unstack_round_trip_and_errors():
    a = np.arange(2 * 3 * 4 * 4, dtype=np.float32).reshape(2, 3, 4, 4)
    s = stack_partials(list(a))
    assert s.shape == (3, 8, 4) and s.flags.c_contiguous
    np.testing.assert_array_equal(s[1, 4:], a[1, 1])       # row 1 of channel 1
    np.testing.assert_array_equal(unstack_partials(s, 2), a)
    with pytest.raises(ValueError, match="width 8 does not hold 3"):
        unstack_partials(s, 3)
    with pytest.raises(ValueError, match="one \\(H, W, K\\) shape"):
        stack_partials([a[0], a[1, :2]])


# ----------------------------------------------------------------------- MPI


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("mpi_channels")
    c2 = np.stack([smooth_volume((24, 40, 36), np.uint16, seed=s) for s in (11, 12)], axis=1)
    c3 = np.stack([smooth_volume((20, 30, 44), np.float32, seed=s) for s in (21, 22, 23)],
                  axis=1)
    np.save(d / "c2.npy", c2)     # (z, c, y, x)
    np.save(d / "c3.npy", c3)
    return d


@pytest.fixture(scope="module")
def references(data_dir, runtime):
    """Single-process multi-channel renders of every case: key -> (ChannelFrame, value
    range per channel)."""
    r = Renderer(runtime=runtime)
    refs = {}
    for name in ("c2", "c3"):
        data = np.load(data_dir / f"{name}.npy").transpose(1, 0, 2, 3)
        vols = [lscem.Volume(np.ascontiguousarray(d), cc.SPACING[name]) for d in data]
        ranges = [float(d.max()) - float(d.min()) for d in data]
        for vi in range(len(cc.VIEWS)):
            for mode in cc.MODES:
                refs[f"{name}/{mode}/{vi}"] = (
                    render_channels(r, vols, cc.view(vi), mode, cc.settings_for(name)), ranges)
    return refs


@pytest.fixture(scope="module")
def alpha_references(data_dir, runtime):
    """Single-process one-launch alpha renders (lscem.multichannel.render_channels of
    the channels interleaved, merged per sample) of every alpha case: key -> ChannelFrame."""
    r = Renderer(runtime=runtime)
    refs = {}
    for name in ("c2", "c3"):
        data = np.load(data_dir / f"{name}.npy").transpose(1, 0, 2, 3)
        vols = [lscem.Volume(np.ascontiguousarray(d), cc.SPACING[name]) for d in data]
        for vi in range(len(cc.VIEWS)):
            for ert in cc.ALPHA_ERTS:
                kw = {} if ert is None else {"ert": ert}
                refs[f"{name}/alpha/{vi}/{ert}"] = render_channels(
                    r, vols, cc.view(vi), "alpha", cc.alpha_settings_for(name), **kw)
    return refs


@pytest.fixture(scope="module")
def mpi_runs(data_dir, tmp_path_factory):
    """channels_check.py on 2 and 4 ranks: p -> (npz, meta)."""
    runs = {}

    def run(p):
        if p not in runs:
            out = tmp_path_factory.mktemp(f"channels-{p}") / "out.npz"
            code, so, se = _mpiexec(p, [sys.executable, SCRIPTS / "channels_check.py",
                                        data_dir, out], timeout=200.0)
            assert code == 0, f"rc={code}\nstdout:\n{so[-3000:]}\nstderr:\n{se[-3000:]}"
            got = np.load(out)
            runs[p] = (got, json.loads(str(got["meta"])))
        return runs[p]

    return run


@pytest.mark.mpi
@pytest.mark.parametrize("p", [2, 4])
def test_mpi_channels_equal_single_process(p, references, alpha_references, mpi_runs):
    got, meta = mpi_runs(p)
    assert meta["p"] == p
    assert set(meta["settings"]) == set(references) | set(alpha_references)
    # uneven slabs: 23 and 19 cells over p ranks
    for name, nz in (("c2", 24), ("c3", 20)):
        cells = [b[1] - b[0] for b in meta["bounds"][name]]
        assert sum(cells) == nz - 1 and len(cells) == p
        assert len(set(cells)) == 2, (name, cells)
    for key, (ref, ranges) in references.items():
        mode = key.split("/")[1]
        st = ref.settings
        used = meta["settings"][key]["channels"]
        # the whole-volume defaults (windows, thresholds) are exactly one process's
        assert [tuple(u["window"]) for u in used] == [tuple(w) for w in st.windows], key
        assert [u["threshold"] for u in used] == list(st.thresholds), key
        assert [u["rgb"] for u in used] == st.colours.tolist(), key
        imgs = []
        for c, (f, vr) in enumerate(zip(ref.frames, ranges)):
            k = f"{key}/{c}"
            img = got[k + "/img"]
            imgs.append(img)
            assert img.dtype == np.float32 and img.shape == f.image.shape, k
            assert int(got[k + "/n"]) == f.samples > 0, k      # no sample lost or doubled
            err = float(np.max(np.abs(img.astype(np.float64) - f.image))) / vr
            assert err <= TOL, f"{k}: {err:.3g} of the value range > {TOL}"
            par = got[k + "/par"]
            # one swap of all channels = this channel's own swap, bit for bit
            assert par.tobytes() == got[k + "/one"].tobytes(), k
            if mode == "average":
                np.testing.assert_array_equal(par[..., 1], f.partial[..., 1], err_msg=k)
            if mode in ("mip", "minip"):
                np.testing.assert_array_equal(par[..., 1] > 0, f.partial[..., 1] > 0, err_msg=k)
            if mode == "nearest":
                hit = f.partial[..., 2] > 0
                np.testing.assert_array_equal(par[..., 2] > 0, hit, err_msg=k)
                dep = got[k + "/dep"]
                np.testing.assert_allclose(dep[hit], f.depth[hit], rtol=1e-6, err_msg=k)
        # the blend on the root: the rule applied to the root's images ...
        imgs = np.stack(imgs)
        rgb = got[key + "/rgb"]
        want = _blend_reference(imgs, st.colours, st.windows)
        assert rgb.dtype == np.float32 and rgb.shape == imgs.shape[1:] + (3,), key
        assert np.max(np.abs(rgb - want)) <= 1e-6, key
        np.testing.assert_array_equal(got[key + "/rgb8"], np.rint(want * 255).astype(np.uint8))
        # ... and what one process shows: within the images' tolerance through the windows
        slack = sum(TOL * vr / (w[1] - w[0]) for vr, w in zip(ranges, st.windows)) + 1e-6
        assert np.max(np.abs(rgb.astype(np.float64) - ref.rgb)) <= slack, key
        assert np.abs(got[key + "/rgb8"].astype(int) - ref.rgb8).max() <= 1, key
        sw = meta["swap"][key]
        assert sw["path"] == "per-channel launches"
        assert sw["channel_samples"] == [f.samples for f in ref.frames]
        # one swap: each step's message holds the rows of all C channels (C times the
        # bytes of one channel's swap, by the schedule), not C messages of one channel
        n = len(ref.frames)
        h, w = ref.frames[0].image.shape
        assert sw["bytes_sent"] == [n * w * 16 * _rows_sent(p, cc_rank, h, meta["order"][key])
                                    for cc_rank in range(p)], key
    # views from below reverse the visibility order
    assert meta["order"]["c2/mip/2"] == list(range(p))[::-1]
    errs = meta["errors_all_ranks"]
    assert len(errs) == p
    for e in errs:
        assert "shading takes one channel" in e["alpha_shade"]
        assert "2 channel setting(s) for 3 distributed channel(s)" in e["count"]


@pytest.fixture(scope="module")
def alpha_one_refs(data_dir, runtime, alpha_references):
    """key -> each channel of the alpha case rendered alone in one process (one-channel
    alpha with the transfer function the merged render used)."""
    from lscem.render import ERT_DEFAULT

    r = Renderer(runtime=runtime)
    refs = {}
    for key, ref in alpha_references.items():
        name, _, vi, ert = key.split("/")
        data = np.load(data_dir / f"{name}.npy").transpose(1, 0, 2, 3)
        refs[key] = [r.render(lscem.Volume(np.ascontiguousarray(d), cc.SPACING[name]),
                              cc.view(int(vi)), "alpha", tf=st.tf,
                              ert=ERT_DEFAULT if ert == "None" else float(ert))
                     for d, st in zip(data, ref.settings)]
    return refs


@pytest.mark.mpi
@pytest.mark.parametrize("p", [2, 4])
def test_mpi_alpha_channels_equal_single_process(p, alpha_references, alpha_one_refs,
                                                 mpi_runs):
    """Alpha with 2 and 3 channels: each rank one launch of its slab's channels merged
    per sample, the one RGBA partial through the alpha swap; the composite equals the
    single-process one-launch render to the one-channel MPI alpha standard
    (tests/test_mpi_render.py: 1e-5 absolute with ert > 1, plus 1 - ert with early
    termination), the 8-bit picture within one level."""
    from lscem.colour import composite as blend
    from lscem.render import ERT_DEFAULT

    got, meta = mpi_runs(p)
    one_refs = alpha_one_refs
    worst_one: dict = {}
    for name, nz in (("c2", 24), ("c3", 20)):       # uneven slabs
        cells = [b[1] - b[0] for b in meta["bounds"][name]]
        assert sum(cells) == nz - 1 and len(cells) == p and len(set(cells)) == 2, cells
    worst = {}
    for key, ref in alpha_references.items():
        ert = key.split("/")[3]
        n = len(ref.frames)
        img, par = got[key + "/img"], got[key + "/par"]
        want = ref.frames[0].image
        assert img.dtype == np.float32 and img.shape == want.shape == want.shape[:2] + (4,), key
        np.testing.assert_array_equal(par, img)                  # alpha's image is its partial
        assert int(got[key + "/n"]) == ref.samples > 0, key      # no sample lost or doubled
        # the one-channel standard, on this case: 1e-5, or what each channel alone over
        # MPI differs from it alone in one process where this data and view take more
        # (float32 positions of each slab's march: c2 from view 3 reaches 1.1e-5)
        one_err = max(float(np.max(np.abs(got[f"{key}/{c}/one"].astype(np.float64)
                                          - one_refs[key][c].image))) for c in range(n))
        base = max(TOL, one_err)
        tol = base if ert == "2.0" else (1.0 - ERT_DEFAULT) + base
        err = float(np.max(np.abs(img.astype(np.float64) - want)))
        assert err <= tol, f"{key}: alpha max abs error {err:.3g} > {tol:.3g}"
        worst[ert] = max(worst.get(ert, 0.0), err)
        worst_one[ert] = max(worst_one.get(ert, 0.0), one_err)
        # the defaults (each channel's ramp from the whole channel) are one process's
        assert meta["settings"][key] == ref.settings.as_dict(), key
        # the picture: the blend rule of the root's merged image, within a level of one
        # process's
        rgb, rgb8 = blend("alpha", img, ref.settings)
        np.testing.assert_array_equal(got[key + "/rgb"], rgb, err_msg=key)
        np.testing.assert_array_equal(got[key + "/rgb8"], rgb8, err_msg=key)
        assert np.abs(got[key + "/rgb8"].astype(int) - ref.rgb8).max() <= 1, key
        sw = meta["swap"][key]
        assert sw["path"] == "one launch (CHANNELS=C), merged RGBA" and sw["operator"] == "over"
        assert sw["channel_samples"] == [f.samples for f in ref.frames], key
        # one launch per rank, its time shared by the channels
        assert all(len(ms) == n and len(set(ms)) == 1 for ms in sw["channel_kernel_ms"]), key
        # ONE RGBA image travels (not C side by side)
        h, w = want.shape[:2]
        assert sw["bytes_sent"] == [w * 16 * _rows_sent(p, r, h, meta["order"][key])
                                    for r in range(p)], key
    assert meta["order"]["c2/alpha/2/2.0"] == list(range(p))[::-1]      # from below
    assert meta["order"]["c3/alpha/1/None"] == list(range(p))
    print(f"p={p} alpha worst: merged {worst}, one channel alone {worst_one}")


def test_alpha_channel_cases_are_not_vacuous(alpha_references):
    for key, ref in alpha_references.items():
        a = ref.frames[0].image[..., 3]
        assert a.max() > 0.3 and (a < 0.99).any(), key
        rgb8 = ref.rgb8
        if key.startswith("c2"):                  # green and magenta both show
            assert rgb8[..., 1].max() > 50 and rgb8[..., 0].max() > 50, key
    # the transfer functions used are recorded: the defaults resolved, the given kept
    assert all(t is not None for ref in alpha_references.values() for t in ref.settings.tfs)
    assert alpha_references["c3/alpha/0/2.0"].settings.tfs[1].lo == 0.3


# ----------------------------------------------------------------------- CLI


def _cli(n, *args, timeout=120.0):
    return _mpiexec(n, [sys.executable, "-m", "lscem.cli", "render", "--mpi", *args],
                    timeout=timeout)


@pytest.fixture(scope="module")
def two_tif(tmp_path_factory):
    import tifffile

    d = tmp_path_factory.mktemp("mpi_channels_cli")
    c = np.stack([smooth_volume((13, 30, 34), np.uint16, seed=s) for s in (1, 2)], axis=1)
    tif = d / "two.tif"
    tifffile.imwrite(tif, c, imagej=True, resolution=(2.0, 2.0),
                     metadata={"spacing": 1.5, "unit": "um", "axes": "ZCYX"})
    return tif


@pytest.mark.mpi
def test_cli_channels_tiff_png_json(two_tif, tmp_path, capsys):
    from skimage.io import imread

    from lscem.cli import main

    common = ["--channels", "1,0", "--colors", "cyan,yellow", "--window", "0,4095",
              "--window", "100,3000", "--size", "34x30", "--rotate", "30,20,0", "--json"]
    code, so, se = _cli(2, two_tif, "-o", tmp_path / "mpi.png", *common)
    assert code == 0, f"stdout:\n{so[-3000:]}\nstderr:\n{se[-3000:]}"
    lines = [ln for ln in so.splitlines() if ln.strip()]
    assert len(lines) == 1, so                       # rank 0 alone prints
    rec = json.loads(lines[0])
    capsys.readouterr()
    assert main(["render", str(two_tif), "-o", str(tmp_path / "one.png"), *common]) == 0
    one = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    # the record names the channels, as one process's does, plus the MPI fields
    assert rec["n_channels"] == 2 and rec["channel_indices"] == [1, 0]
    assert [c["index"] for c in rec["channels"]] == [1, 0]
    assert [c["colour"] for c in rec["channels"]] == ["cyan", "yellow"]
    assert [c["window"] for c in rec["channels"]] == [[0.0, 4095.0], [100.0, 3000.0]]
    assert rec["settings"] == one["settings"]
    assert rec["samples"] == one["samples"] == sum(c["samples"] for c in rec["channels"])
    assert [c["samples"] for c in rec["channels"]] == [c["samples"] for c in one["channels"]]
    assert rec["ranks"] == 2 and rec["reader"] == "rank0-scatter" and rec["mode"] == "mip"
    assert rec["channel_path"] == "per-channel launches" and rec["blend"] == "additive"
    assert rec["shape"] == [2, 13, 30, 34] and rec["spacing"] == [1.5, 0.5, 0.5]
    for k in ("device", "kernel_ms", "msamples_per_s", "frame_ms", "per_rank", "order",
              "operator", "bytes_per_rank", "outputs"):
        assert k in rec, k
    assert all(len(p["channel_samples"]) == 2 for p in rec["per_rank"])
    a = imread(tmp_path / "mpi.png").astype(int)
    b = imread(tmp_path / "one.png").astype(int)
    assert a.shape == b.shape == (30, 34, 3) and np.abs(a - b).max() <= 1
    assert a.max() > 100                       # not vacuous: the channels show


@pytest.mark.mpi
def test_cli_channels_npy_nearest_four_ranks(data_dir, tmp_path, capsys):
    from lscem.cli import main

    src = data_dir / "c3.npy"                # (z, c, y, x): memory-mapped by every rank
    common = ["--channels", "2,0,1", "--mode", "nearest", "--spacing", "1.5,0.6,0.6",
              "--size", "40x32", "--rotate", "200,30,10", "--json"]
    code, so, se = _cli(4, src, "-o", tmp_path / "mpi.npy", *common)
    assert code == 0, f"stdout:\n{so[-3000:]}\nstderr:\n{se[-3000:]}"
    rec = json.loads(so.strip().splitlines()[-1])
    capsys.readouterr()
    assert main(["render", str(src), "-o", str(tmp_path / "one.npy"), *common]) == 0
    one = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rec["reader"] == "npy-mmap" and rec["ranks"] == 4 and rec["order"] == [3, 2, 1, 0]
    # default windows and Otsu thresholds: one process's, exactly
    assert rec["settings"] == one["settings"]
    got, ref = np.load(tmp_path / "mpi.npy"), np.load(tmp_path / "one.npy")
    assert got.shape == ref.shape == (2, 3, 32, 40)
    data = np.load(src)
    for k, c in enumerate((2, 0, 1)):
        vr = float(data[:, c].max() - data[:, c].min())
        hit = np.isfinite(ref[1, k])
        assert hit.any() and (~hit).any()
        np.testing.assert_array_equal(np.isfinite(got[1, k]), hit)
        assert np.max(np.abs(got[0, k] - ref[0, k])) <= TOL * vr
        np.testing.assert_allclose(got[1, k][hit], ref[1, k][hit], rtol=1e-6)


@pytest.mark.mpi
def test_cli_channels_alpha_tiff_png_json(two_tif, tmp_path, capsys):
    """``render --mpi --channels 0,1 --mode alpha`` on 2 ranks: the picture within one
    level of one process's (default early termination: up to 1 - ert in the floats), the
    same record fields and settings (each channel's default ramp from the whole channel)."""
    from skimage.io import imread

    from lscem.cli import main

    common = ["--channels", "0,1", "--mode", "alpha", "--size", "34x30", "--rotate",
              "30,20,0", "--json"]
    code, so, se = _cli(2, two_tif, "-o", tmp_path / "mpi.png", *common)
    assert code == 0, f"stdout:\n{so[-3000:]}\nstderr:\n{se[-3000:]}"
    lines = [ln for ln in so.splitlines() if ln.strip()]
    assert len(lines) == 1, so
    rec = json.loads(lines[0])
    capsys.readouterr()
    assert main(["render", str(two_tif), "-o", str(tmp_path / "one.png"), *common]) == 0
    one = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rec["settings"] == one["settings"]
    assert all(c["tf"] is not None for c in rec["settings"]["channels"])
    assert rec["blend"] == one["blend"] == "alpha (merged per sample)"
    assert rec["channel_path"] == "one launch (CHANNELS=C), merged RGBA"
    assert rec["operator"] == "over" and rec["ranks"] == 2 and rec["n_channels"] == 2
    assert rec["samples"] == one["samples"]
    assert rec["params"]["CHANNELS"] == 2
    a = imread(tmp_path / "mpi.png").astype(int)
    b = imread(tmp_path / "one.png").astype(int)
    assert a.shape == b.shape == (30, 34, 3) and np.abs(a - b).max() <= 1
    assert a[..., 1].max() > 50 and a[..., 0].max() > 50       # green and magenta


@pytest.mark.mpi
def test_cli_channels_alpha_npy_four_ranks_from_below(data_dir, tmp_path, capsys):
    """4 ranks, 3 memory-mapped channels, a transfer function per channel, from below:
    the merged RGBA floats to the MPI alpha standard, the PNG within one level."""
    from lscem.cli import main
    from lscem.render import ERT_DEFAULT

    src = data_dir / "c3.npy"
    common = ["--channels", "2,0,1", "--mode", "alpha", "--spacing", "1.5,0.6,0.6",
              "--tf", "0.2,0.9", "--tf", "0.3,0.8,0.2", "--tf", "0.25,0.95,0.1",
              "--colors", "cyan,yellow,red", "--size", "40x32", "--rotate", "200,30,10"]
    for ext in ("npy", "png"):
        code, so, se = _cli(4, src, "-o", tmp_path / f"mpi.{ext}", *common)
        assert code == 0, f"stdout:\n{so[-3000:]}\nstderr:\n{se[-3000:]}"
        assert main(["render", str(src), "-o", str(tmp_path / f"one.{ext}"), *common]) == 0
    got, ref = np.load(tmp_path / "mpi.npy"), np.load(tmp_path / "one.npy")
    assert got.shape == ref.shape == (32, 40, 4) and ref[..., 3].max() > 0.3
    assert np.max(np.abs(got.astype(np.float64) - ref)) <= (1.0 - ERT_DEFAULT) + TOL
    from skimage.io import imread

    a = imread(tmp_path / "mpi.png").astype(int)
    b = imread(tmp_path / "one.png").astype(int)
    assert a.shape == b.shape == (32, 40, 3) and np.abs(a - b).max() <= 1


CLI_ERRORS = [
    # (ranks, arguments, expected in stderr)
    (2, ["TIF", "--channels", "0,5"], "channel 5 out of range"),
    (4, ["NPY", "--spacing", "1,1,1", "--channels", "0,3"], "out of range"),
    (2, ["TIF", "--channels", "0,1", "--mode", "alpha", "--shade"], "--shade"),
    (2, ["TIF", "--channels", "0,1", "--mode", "alpha", "--skip"], "empty-space skipping"),
    (2, ["TIF", "--channels", "0,1", "--colors", "red"], "--colors gives 1 colour(s) for 2"),
    (2, ["TIF", "--channels", "0,1", "--window", "0,1", "--window", "0,2", "--window", "0,3"],
     "--window given 3 times for 2 channel(s)"),
    (2, ["--phantom-shape", "6x20x20", "--channels", "0,1"], "the built-in phantom has one"),
    (3, ["TIF", "--channels", "0,0"], "channel 0 is given twice"),
]


@pytest.mark.mpi
@pytest.mark.parametrize("p, argv, pattern", CLI_ERRORS,
                         ids=[f"p{p}-{'-'.join(a[1:3])}" for p, a, _ in CLI_ERRORS])
def test_cli_channel_errors_stop_every_rank(p, argv, pattern, two_tif, data_dir, tmp_path):
    argv = [{"TIF": str(two_tif), "NPY": str(data_dir / "c3.npy")}.get(a, a) for a in argv]
    code, so, se = _cli(p, *argv, "-o", tmp_path / "x.png", timeout=120.0)
    assert code == 2, f"rc={code}\nstderr:\n{se[-3000:]}"       # every rank, no hang
    assert pattern in se, se[-3000:]
    assert not (tmp_path / "x.png").exists()
    if "twice" not in pattern:                   # argparse's own errors print on each rank
        assert se.count("lscem: error") == 1, se
