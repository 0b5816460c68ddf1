"""Sort-last rendering over MPI (lscem.cluster.render, ``lscem render --mpi``).

One ``mpiexec`` launch per rank count (1, 2, 3, 4) renders every case (3 sources x 5
modes x 7 views, alpha with and without early ray termination) with MPIRenderer and
writes the root's images to an .npz (``mpi_scripts/render_check.py``); the test renders
the same cases in this process with a plain :class:`lscem.Renderer` on the whole volume
and compares. Tolerances: 1e-5 of the volume's value range (max - min) for mip, minip,
average and nearest values, exact hit masks, sample counts and average counts (every
sample is taken by exactly one rank); 1e-5 absolute for alpha's premultiplied RGBA
without early termination, and ``1 - ERT_DEFAULT`` (+1e-5) with it (a slab behind an
opaque one renders on). The differences that remain come from float32 rounding of the
sample positions: the kernel marches from each slab's first sample (``pos = p + n0 * dstep``
then ``pos += dstep``), so a rank's positions differ from the single render's by a few
ulps; on these smooth volumes that is at most ~6e-6. On the noisy phantom the same rounding
gives ~1e-5 of the range, which is why the phantom is checked through the CLI (8-bit PNG)
and :func:`test_slab_source_phantom_is_the_phantom` instead.

Every ``mpiexec`` runs in its own process group with a timeout, so a hung job is killed
and fails the test rather than hanging the suite.
"""

from __future__ import annotations

import importlib.util
import json
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import lscem
from lscem.cluster.render import SlabSource, global_parameters, sample_step, split_threads
from lscem.phantom import phantom
from lscem.render import ERT_DEFAULT, Renderer

from conftest import smooth_volume

SCRIPTS = Path(__file__).parent / "mpi_scripts"
MPIEXEC = Path(sys.executable).with_name("mpiexec")
sys.path.insert(0, str(SCRIPTS))
import render_check as rc  # noqa: E402  (the case list: one source of truth)

TOL = 1e-5
#: perspective rays start each slab at P + first*D (one multiply-add) where the single
#: render has added D that many times: a few more ulps of position (measured 1.1e-5)
TOL_PERSPECTIVE = 3e-5


def _env(**extra):
    env = dict(os.environ)
    pkg_parent = str(Path(lscem.__file__).parent.parent)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [pkg_parent, env.get("PYTHONPATH")]))
    env.pop("POCL_MAX_PTHREAD_COUNT", None)  # let MPIRenderer split the cores
    env.update(extra)
    return env


def _mpiexec(n, argv, *, timeout=120.0, env=None):
    """Run ``mpiexec -n n argv...`` in a new process group; kill the group on timeout."""
    if not MPIEXEC.exists():
        pytest.skip(f"no mpiexec next to {sys.executable} (pip install mpich)")
    if importlib.util.find_spec("mpi4py") is None:
        pytest.skip("mpi4py is not installed")
    cmd = [str(MPIEXEC), "-n", str(n), *map(str, argv)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=env or _env(), start_new_session=True)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
        pytest.fail(f"{' '.join(cmd)} still running after {timeout} s (killed)\n"
                    f"stdout:\n{out[-3000:]}\nstderr:\n{err[-3000:]}")
    return proc.returncode, out, err


# ----------------------------------------------------------------------- in-process


def test_split_threads_respects_user_choice():
    env = {}
    assert split_threads(3, 8, env=env) == 2 and env["POCL_MAX_PTHREAD_COUNT"] == "2"
    env = {}
    assert split_threads(4, 2, env=env) == 1
    env = {"POCL_MAX_PTHREAD_COUNT": "7"}
    assert split_threads(2, 8, env=env) is None and env["POCL_MAX_PTHREAD_COUNT"] == "7"


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.float32])
def test_global_parameters_equal_renderer_defaults(runtime, dtype):
    data = smooth_volume((24, 40, 36), dtype, seed=9)
    vol = lscem.Volume(data, (2.0, 0.7, 0.5))
    s = sample_step(data.size)
    p = global_parameters(data[::s, ::s, ::s], vol.spacing)
    r = Renderer(runtime=runtime)
    assert p["threshold"] == r.default_threshold(vol)
    tf = r.default_tf(vol)
    assert (p["tf_lo"], p["tf_hi"], p["tf_unit"]) == (tf.lo, tf.hi, tf.unit)
    assert sample_step(40 * 1024 * 1024) == 3


def test_slab_source_phantom_is_the_phantom():
    src = SlabSource.phantom((9, 20, 24), dtype=np.uint8)
    whole = phantom((9, 20, 24), dtype=np.uint8)
    np.testing.assert_array_equal(src.read(3, 6), whole[3:7])
    with pytest.raises(ValueError, match="expected"):
        SlabSource((4, 5, 6), np.uint8, lambda z0, z1: np.zeros((2, 5, 6), np.uint16)).read(0, 1)


# ----------------------------------------------------------------------- MPI


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("mpi_data")
    np.save(d / "u16.npy", smooth_volume((24, 40, 36), np.uint16, seed=3))
    np.save(d / "f32.npy", smooth_volume((21, 36, 40), np.float32, seed=4))
    np.save(d / "u8.npy", smooth_volume((17, 30, 44), np.uint8, seed=5))
    return d


@pytest.fixture(scope="module")
def references(data_dir, runtime):
    """Single-process renders of every case, key -> (Frame, value range), and the
    Renderer's whole-volume defaults per source, name -> (threshold, transfer function)."""
    vols = {
        "npy": np.load(data_dir / "u16.npy"),
        "scatter": np.load(data_dir / "f32.npy"),
        "array": np.load(data_dir / "u8.npy"),
    }
    r = Renderer(runtime=runtime)
    refs, defaults = {}, {}
    for name, data in vols.items():
        vol = lscem.Volume(data, rc.SPACING[name])
        defaults[name] = (r.default_threshold(vol), r.default_tf(vol))
        vrange = float(data.max()) - float(data.min())
        for vi in range(len(rc.VIEWS)):
            for mode in rc.MODES:
                for ert in ([2.0, None] if mode == "alpha" else [None]):
                    kw = {} if ert is None else {"ert": ert}
                    refs[f"{name}/{mode}/{vi}/{ert}"] = (r.render(vol, rc.view(vi), mode, **kw),
                                                         vrange)
    return refs, defaults


def _compare(key, ref, vrange, got):
    mode = key.split("/")[1]
    ert = key.split("/")[3]
    img = got[key + "/img"]
    assert img.shape == ref.image.shape and img.dtype == np.float32, key
    assert int(got[key + "/n"]) == ref.samples > 0, key  # no sample lost or taken twice
    base = TOL_PERSPECTIVE if ref.geometry.perspective else TOL
    if mode == "alpha":
        tol = base if ert == "2.0" else (1.0 - ERT_DEFAULT) + base
        err = float(np.max(np.abs(img - ref.image)))
        assert err <= tol, f"{key}: alpha max abs error {err:.3g} > {tol:.3g}"
        return err
    err = float(np.max(np.abs(img.astype(np.float64) - ref.image))) / vrange
    assert err <= base, f"{key}: max error {err:.3g} of the value range > {base}"
    par = got[key + "/par"]
    if mode == "average":
        np.testing.assert_array_equal(par[..., 1], ref.partial[..., 1], err_msg=key)
    if mode in ("mip", "minip"):
        np.testing.assert_array_equal(par[..., 1] > 0, ref.partial[..., 1] > 0, err_msg=key)
        # the depth of the extremum crosses the binary swap with its value
        dep, some = got[key + "/dep"], ref.partial[..., 1] > 0
        assert np.isnan(dep[~some]).all(), key
        same = np.rint(dep[some] / ref.geometry.dt) == np.rint(ref.depth[some] / ref.geometry.dt)
        assert same.mean() > 0.99, f"{key}: {same.mean():.1%} of the depths as one process"
    if mode == "nearest":
        hit = ref.partial[..., 2] > 0
        np.testing.assert_array_equal(par[..., 2] > 0, hit, err_msg=key)
        dep = got[key + "/dep"]
        np.testing.assert_allclose(dep[hit], ref.depth[hit], rtol=1e-6, err_msg=key)
        assert np.isnan(dep[~hit]).all(), key
    return err


@pytest.mark.mpi
@pytest.mark.parametrize("p", [1, 2, 3, 4])
def test_mpi_render_equals_single_process(p, data_dir, references, tmp_path):
    references, defaults = references
    out = tmp_path / f"render-{p}.npz"
    code, so, se = _mpiexec(p, [sys.executable, SCRIPTS / "render_check.py", data_dir, out],
                            timeout=150.0)
    assert code == 0, f"rc={code}\nstdout:\n{so[-3000:]}\nstderr:\n{se[-3000:]}"
    got = np.load(out)
    meta = json.loads(str(got["meta"]))
    assert meta["p"] == p
    assert meta["threads"] == max(1, len(os.sched_getaffinity(0)) // p)
    assert set(meta["params"]) == set(references)
    for name, b in meta["bounds"].items():
        assert len(b) == p and b[0][0] == 0 and all(b[i][1] == b[i + 1][0] for i in range(p - 1))
    worst = {}
    for key, (ref, vrange) in references.items():
        err = _compare(key, ref, vrange, got)
        m = key.split("/")[1] + ("" if key.endswith("None") or "alpha" not in key else "-noert")
        worst[m] = max(worst.get(m, 0.0), err)
    # gradient shading: each slab reads a ghost slice either side, so its gradients are
    # the single render's (tolerances of tests/test_shading.py)
    r = Renderer()
    vols = {"npy": np.load(data_dir / "u16.npy"), "scatter": np.load(data_dir / "f32.npy"),
            "array": np.load(data_dir / "u8.npy")}
    for name, data in vols.items():
        vol = lscem.Volume(data, rc.SPACING[name])
        vrange = float(data.max()) - float(data.min())
        thr, tf = defaults[name]
        for vi, mode in rc.SHADED:
            kw = {"ert": 2.0, "tf": tf} if mode == "alpha" else {"threshold": thr}
            ref = r.render(vol, rc.view(vi), mode, shading=rc.SHADING, **kw)
            key = f"shaded:{name}/{mode}/{vi}"
            assert int(got[key + "/n"]) == ref.samples > 0, key
            err = float(np.max(np.abs(got[key + "/img"].astype(np.float64) - ref.image)))
            tol = 5e-5 if mode == "alpha" else 1e-4 * vrange
            assert err <= tol, f"{key}: {err:.3g} > {tol:.3g}"
    # views from below reverse the visibility order; parallel to the slabs: ascending
    assert meta["order"]["npy/alpha/3/2.0"] == list(range(p))[::-1]
    assert meta["order"]["npy/alpha/4/2.0"] == list(range(p))
    # the whole-volume defaults (rank 0's, sent to all) equal the one-process defaults
    for key, used in meta["params"].items():
        name, mode = key.split("/")[:2]
        thr, tf = defaults[name]
        if mode == "nearest":
            assert used == {"threshold": thr}, key
        if mode == "alpha":
            assert (used["tf_lo"], used["tf_hi"]) == (tf.lo, tf.hi), key
    # error cases: the same clear message on every rank
    errs = meta["errors_all_ranks"]
    assert len(errs) == p
    for e in errs:
        assert "NaN" in e["nan_on_root"]
        if p >= 2:
            assert re.search(rf"cannot split a stack of {p} slices .* over {p} MPI ranks.*"
                             rf"at most {p - 1} ranks", e["too_many_ranks"])
    print(f"p={p} worst errors: " + ", ".join(f"{k} {v:.2g}" for k, v in sorted(worst.items())))


@pytest.mark.mpi
def test_alpha_cases_are_not_vacuous(references):
    references, _ = references
    # guards the comparisons above: real opacity, hits and misses, samples in every view
    alphas = [f.image[..., 3].max() for k, (f, _) in references.items() if "/alpha/" in k]
    assert max(alphas) > 0.3
    for k, (f, _) in references.items():
        if "/nearest/" in k:
            hit = f.partial[..., 2] > 0
            assert hit.any(), k


# ----------------------------------------------------------------------- CLI


def _cli(n, *args, timeout=120.0):
    return _mpiexec(n, [sys.executable, "-m", "lscem.cli", "render", "--mpi", *args],
                    timeout=timeout)


@pytest.mark.mpi
def test_cli_phantom_png_and_json(tmp_path):
    from skimage.io import imread

    from lscem.cli import main

    common = ["--mode", "nearest", "--rotate", "30,20,0", "--size", "40x32",
              "--phantom-shape", "24x40x36", "--json"]
    code, so, se = _cli(3, "-o", tmp_path / "mpi.png", *common)
    assert code == 0, f"stdout:\n{so[-3000:]}\nstderr:\n{se[-3000:]}"
    lines = [ln for ln in so.splitlines() if ln.strip()]
    assert len(lines) == 1, so  # rank 0 alone prints
    rec = json.loads(lines[0])
    assert main(["render", "-o", str(tmp_path / "one.png"), *common]) == 0
    for k in ("device", "platform", "mode", "variant", "layout", "image", "samples", "kernel_ms",
              "msamples_per_s", "repeat", "wall_s", "output", "depth_png", "input", "shape",
              "dtype", "spacing", "view", "params"):
        assert k in rec, k
    assert rec["ranks"] == 3 and rec["mode"] == "nearest" and rec["image"] == [40, 32]
    assert rec["input"] == "phantom" and rec["shape"] == [24, 40, 36]
    assert len(rec["render_ms"]) == len(rec["composite_ms"]) == len(rec["bytes_per_rank"]) == 3
    assert [p["slices"] for p in rec["per_rank"]] == [[0, 8], [8, 16], [16, 23]]
    image_bytes = 40 * 32 * 16
    # fold: one whole image; swap: half an image from each of 2 survivors; gather: a half
    assert sum(p["bytes_sent"] + p["gather_bytes_sent"] for p in rec["per_rank"]) == 2.5 * image_bytes
    # the same picture as one process (PNG: 8 bits; allow one level for rounding at a step)
    a = imread(tmp_path / "mpi.png").astype(int)
    b = imread(tmp_path / "one.png").astype(int)
    assert a.shape == b.shape == (32, 40) and np.abs(a - b).max() <= 1
    assert np.abs(imread(tmp_path / "mpi-depth.png").astype(int)
                  - imread(tmp_path / "one-depth.png")).max() <= 1


@pytest.mark.mpi
def test_cli_tiff_read_by_rank0_and_errors(tmp_path):
    import tifffile

    data = smooth_volume((10, 30, 34), np.uint16, seed=7)
    tif = tmp_path / "stack.tif"
    tifffile.imwrite(tif, data, imagej=True, resolution=(2.0, 2.0),
                     metadata={"spacing": 1.5, "unit": "um", "axes": "ZYX"})
    code, so, se = _cli(2, tif, "-o", tmp_path / "t.png", "--mode", "alpha", "--size", "34x30",
                        "--rotate", "180,0,0", "--json")
    assert code == 0, f"stdout:\n{so[-3000:]}\nstderr:\n{se[-3000:]}"
    rec = json.loads(so.strip().splitlines()[-1])
    assert rec["reader"] == "rank0-scatter" and rec["spacing"] == [1.5, 0.5, 0.5]
    assert rec["order"] == [1, 0]  # from below: the deep slab is in front
    assert (tmp_path / "t.png").stat().st_size > 0
    # more ranks than cells: one clear message (rank 0), exit status 2 on every rank
    code, so, se = _cli(4, "--phantom-shape", "4x20x20", "-o", tmp_path / "x.png")
    assert code == 2, se
    assert se.count("lscem: error:") == 1
    assert "cannot split a stack of 4 slices (3 cells between slices) over 4 MPI ranks" in se
    assert not (tmp_path / "x.png").exists()
    # a flag the MPI render does not apply is refused, not ignored
    code, so, se = _cli(2, "--phantom-shape", "4x20x20", "--attenuation", "auto", "-o",
                        tmp_path / "a.png")
    assert code == 2 and se.count("lscem: error:") == 1, se
    assert "--attenuation is not supported with render --mpi" in se
    code, so, se = _cli(2, "--phantom-shape", "6x20x20", "--mode", "alpha", "--shade", "-o",
                        tmp_path / "s.png", "--json")
    assert code == 0, se                      # shaded over MPI: slabs with ghost slices
    assert (tmp_path / "s.png").is_file()


# ----------------------------------------------------------------------- failures

FAILURES = [
    # (ranks, victim's misbehaviour, victim, stage, mode, expected in stderr)
    (4, "sleep", 2, "render", "mip", r"rank \d: no message from rank 2 within [\d.]+ s during round"),
    (3, "exit0", 1, "render", "nearest",
     r"rank 0: no message from rank 1 during the subsample gather within"),
    (2, "sleep", 0, "distribute", "mip", r"rank 1: no message from rank 0 during the stack header"),
    (3, "raise", 2, "render", "mip", r"planted failure"),
]


@pytest.mark.mpi
@pytest.mark.parametrize("p, how, victim, stage, mode, pattern", FAILURES,
                         ids=[f"{h}-{s}-p{p}-r{v}" for p, h, v, s, _, _ in FAILURES])
def test_failed_rank_ends_job(p, how, victim, stage, mode, pattern):
    # bounded: the subprocess timeout (90 s) is the bound, the deadline 5 s per phase (slack for a loaded machine)
    code, so, se = _mpiexec(p, [sys.executable, SCRIPTS / "render_fail.py", how, "--victim",
                                victim, "--stage", stage, "--render-mode", mode,
                                "--timeout", 5.0], timeout=90.0)
    assert code != 0, f"stdout:\n{so}\nstderr:\n{se}"
    assert re.search(pattern, se), se[-3000:]
    assert f"rank {victim}: done" not in so
