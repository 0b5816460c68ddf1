"""Tests of lscem.cluster: compositing operators, binary-swap schedule, MPI runs, slabs.

In-process tests need no MPI: the operators against hand-computed values, the reference,
and the binary-swap schedule run sequentially (``simulate_composite``) for many rank
counts. Tests marked ``mpi`` start ``mpiexec`` (found next to ``sys.executable``) on the
scripts in ``tests/mpi_scripts/`` in a new process group with a timeout, so a hung job is
killed and fails the test instead of hanging the suite.
"""

from __future__ import annotations

import importlib.util
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import lscem
from lscem.cluster import (
    OPERATORS,
    ClusterError,
    combine,
    composite,
    composite_reference,
    empty_image,
    finish_average,
    get_operator,
    plan_binary_swap,
    simulate_composite,
    slab_bounds,
    visibility_order,
)
from lscem.cluster.testing import random_partials

INF = np.inf
SCRIPTS = Path(__file__).parent / "mpi_scripts"
MPIEXEC = Path(sys.executable).with_name("mpiexec")


def px(*values):
    """A 1x1 image with the given channels (padded with 0 to 4), float64."""
    v = list(values) + [0.0] * (4 - len(values))
    return np.array(v, dtype=np.float64).reshape(1, 1, 4)


# ----------------------------------------------------------------------- operators


@pytest.mark.parametrize(
    "front, back, expected",
    [
        # premultiplied: front (0.2, 0.1, 0, a=0.5) over back (0.4, 0.8, 0.6, a=0.8)
        ((0.2, 0.1, 0.0, 0.5), (0.4, 0.8, 0.6, 0.8), (0.4, 0.5, 0.3, 0.9)),
        ((0.3, 0.2, 0.1, 1.0), (0.9, 0.9, 0.9, 1.0), (0.3, 0.2, 0.1, 1.0)),  # opaque front
        ((0.0, 0.0, 0.0, 0.0), (0.9, 0.5, 0.1, 0.7), (0.9, 0.5, 0.1, 0.7)),  # empty front
        ((0.1, 0.2, 0.3, 0.4), (0.0, 0.0, 0.0, 0.0), (0.1, 0.2, 0.3, 0.4)),  # empty back
    ],
)
def test_over_closed_form(front, back, expected):
    np.testing.assert_allclose(combine(px(*front), px(*back), "over"), px(*expected), rtol=1e-12)


@pytest.mark.parametrize(
    "op, front, back, expected",
    [
        ("max", (0.5, 1.0), (0.7, 2.0), (0.7, 2.0)),  # the whole fragment of the max wins
        ("max", (0.7, 1.0), (0.5, 2.0), (0.7, 1.0)),
        ("max", (0.5, 1.0), (0.5, 2.0), (0.5, 1.0)),  # tie: front
        ("max", (-INF, 1.0), (-INF, 2.0), (-INF, 1.0)),  # both empty
        ("max", (-INF, 1.0), (-3.0, 2.0), (-3.0, 2.0)),
        ("min", (0.5, 1.0), (0.7, 2.0), (0.5, 1.0)),
        ("min", (0.5, 1.0), (0.5, 2.0), (0.5, 1.0)),  # tie: front
        ("min", (INF, 1.0), (0.9, 2.0), (0.9, 2.0)),
        ("nearest", (5.0, 0.3), (7.0, 0.2), (7.0, 0.2)),  # smaller depth wins
        ("nearest", (5.0, 0.2), (7.0, 0.3), (5.0, 0.2)),
        ("nearest", (5.0, 0.25), (7.0, 0.25), (5.0, 0.25)),  # depth tie: front
        ("nearest", (0.0, INF), (7.0, 0.9), (7.0, 0.9)),  # empty front
        ("sum", (1.5, 2.0), (0.25, 1.0), (1.75, 3.0)),
    ],
)
def test_select_and_sum_closed_form(op, front, back, expected):
    got = combine(px(*front), px(*back), op)
    np.testing.assert_array_equal(got, px(*expected))
    # the same through the reference fold and the in-place kernel with "mine" at the back
    np.testing.assert_array_equal(composite_reference([px(*front), px(*back)], op), px(*expected))
    mine, other = px(*back), px(*front)
    get_operator(op).into(mine, other, False)
    np.testing.assert_array_equal(mine, px(*expected))


def test_over_three_layers_in_order():
    # alpha 0.5 each, colours 1, 2, 3 (premultiplied 0.5, 1, 1.5): 0.5 + 0.5*1 + 0.25*1.5
    layers = [px(0.5 * c, 0, 0, 0.5) for c in (1.0, 2.0, 3.0)]
    got = composite_reference(layers, "over", order=[0, 1, 2])
    np.testing.assert_allclose(got[0, 0, [0, 3]], [1.375, 0.875], rtol=1e-12)
    got = composite_reference(layers, "over", order=[2, 1, 0])  # 1.5 + 0.5*1 + 0.25*0.5
    np.testing.assert_allclose(got[0, 0, [0, 3]], [2.125, 0.875], rtol=1e-12)


@pytest.mark.parametrize("op", sorted(OPERATORS))
def test_empty_is_identity(op):
    (img,) = random_partials(1, (5, 7), op, seed=3)
    empty = empty_image(img.shape, op)
    ch = 1 if op == "nearest" else 0
    hole = img[..., ch] == empty[..., ch]  # empty pixels of img: other channels canonical
    if op in ("max", "min", "nearest"):
        assert hole.any()
        img[hole] = empty[hole]
    np.testing.assert_array_equal(combine(empty, img, op), img)
    np.testing.assert_array_equal(combine(img, empty, op), img)


@pytest.mark.parametrize("op", ["max", "min", "nearest"])
def test_selection_is_exactly_associative(op):
    a, b, c = random_partials(3, (9, 11), op, seed=5)
    left = combine(combine(a, b, op), c, op)
    right = combine(a, combine(b, c, op), op)
    np.testing.assert_array_equal(left, right)


def test_over_associative_to_rounding():
    a, b, c = random_partials(3, (9, 11), "over", seed=6)
    np.testing.assert_allclose(combine(combine(a, b, "over"), c, "over"),
                               combine(a, combine(b, c, "over"), "over"), rtol=1e-6, atol=1e-7)


def test_finish_average():
    img = np.zeros((1, 3, 4), np.float32)
    img[0, :, 0] = [3.0, 1.0, 0.0]
    img[0, :, 1] = [2.0, 4.0, 0.0]
    np.testing.assert_array_equal(finish_average(img), [[1.5, 0.25, 0.0]])
    assert np.isnan(finish_average(img, fill=np.nan)[0, 2])
    assert finish_average(img).dtype == np.float32


def test_aliases_and_errors():
    assert get_operator("mip") is OPERATORS["max"]
    assert get_operator("minip") is OPERATORS["min"]
    assert get_operator("average") is OPERATORS["sum"]
    with pytest.raises(ValueError, match="unknown compositing operator"):
        get_operator("add")
    with pytest.raises(ValueError, match="permutation"):
        composite_reference([px(1.0)] * 2, "sum", order=[0, 0])
    with pytest.raises(ValueError, match=r"C>=4"):
        empty_image((2, 2, 2), "over")
    with pytest.raises(ValueError, match="shapes differ"):
        combine(np.zeros((2, 2, 4)), np.zeros((2, 3, 4)), "sum")


# ----------------------------------------------------------------------- schedule


@pytest.mark.parametrize("p", [1, 2, 3, 4, 5, 6, 7, 8, 9, 12, 16, 17])
def test_simulated_binary_swap_matches_reference(p):
    rng = np.random.default_rng(p)
    for op in OPERATORS:
        for shape in [(37, 53), (3, 5)]:  # odd height; fewer rows than ranks
            images = random_partials(p, shape, op, seed=p * 10 + shape[0])
            order = [int(r) for r in rng.permutation(p)]
            ref = composite_reference(images, op, order)
            got = simulate_composite(images, op, order)
            assert got.dtype == np.float32
            np.testing.assert_allclose(got, ref, rtol=1e-6, atol=1e-7, err_msg=f"{op} p={p}")


def test_simulation_is_order_sensitive():
    # guards the test above: a wrong order must be visible for over and for tie-breaks
    for op in ("over", "max", "nearest"):
        images = random_partials(4, (37, 53), op, seed=1)
        ref = composite_reference(images, op, [0, 1, 2, 3])
        assert not np.allclose(simulate_composite(images, op, [1, 0, 2, 3]), ref, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("p", [1, 2, 3, 4, 5, 7, 8, 13, 16])
@pytest.mark.parametrize("height", [1, 3, 37, 64])
def test_plan_partitions_rows_and_traffic(p, height):
    plans = [plan_binary_swap(p, v, height) for v in range(p)]
    m = 1 << (p.bit_length() - 1)
    finals = sorted(pl.final for pl in plans if pl.final is not None)
    assert len(finals) == m
    covered = [r for a, b in finals for r in range(a, b)]
    assert covered == list(range(height))  # the final pieces tile the image once
    folded = [pl.vrank for pl in plans if pl.final is None]
    assert folded == list(range(1, 2 * (p - m), 2))
    for pl in plans:
        if pl.final is None:
            assert pl.fold == ("send", pl.vrank - 1) and pl.rounds == []
            continue
        assert len(pl.rounds) == m.bit_length() - 1
        sent = sum(rd.send[1] - rd.send[0] for rd in pl.rounds)
        assert sent == height - (pl.final[1] - pl.final[0])
        for rd in pl.rounds:  # partners agree on the split and on who is in front
            peer = next(r for r in plans[rd.partner].rounds if r.partner == pl.vrank)
            assert (peer.keep, peer.send) == (rd.send, rd.keep)
            assert peer.mine_is_front != rd.mine_is_front
            assert rd.mine_is_front == (pl.vrank < rd.partner)
        if height % m == 0:
            assert sent * m == height * (m - 1)  # (1 - 1/m) of the image


# ----------------------------------------------------------------------- deadlines


class _Req:
    def __init__(self, done):
        self.done, self.cancelled = done, False

    def Test(self):
        return self.done

    def Cancel(self):
        self.cancelled = True

    def Wait(self):
        return None


class _SilentPeerComm:
    """Size-2 stand-in for an MPI communicator whose other rank never answers."""

    def __init__(self, rank=0, recv_done=False, send_done=True):
        self.rank, self.recv_done, self.send_done = rank, recv_done, send_done
        self.aborted, self.reqs = None, []

    def Get_size(self):
        return 2

    def Get_rank(self):
        return self.rank

    def Isend(self, buf, dest, tag):
        self.reqs.append(_Req(self.send_done))
        return self.reqs[-1]

    def Irecv(self, buf, source, tag):
        self.reqs.append(_Req(self.recv_done))
        return self.reqs[-1]

    def Abort(self, code):
        self.aborted = code
        raise SystemExit(code)  # a real Abort does not return


def test_silent_peer_raises_within_timeout():
    img = empty_image((37, 53, 4), "over")
    comm = _SilentPeerComm(rank=0)
    t0 = time.monotonic()
    with pytest.raises(ClusterError, match=r"^rank 0: no message from rank 1 within 0\.2\d* s "
                                           r"during round 0 \(timeout 0\.2 s per phase\)$"):
        composite(comm, img, "over", timeout=0.2, abort=False)
    assert 0.2 <= time.monotonic() - t0 < 2.0
    assert comm.reqs[0].cancelled  # the pending receive was cancelled


def test_peer_not_receiving_is_named():
    comm = _SilentPeerComm(rank=1, recv_done=True, send_done=False)
    with pytest.raises(ClusterError, match=r"rank 1: rank 0 did not take its message"):
        composite(comm, empty_image((4, 3, 4), "sum"), "sum", timeout=0.05, abort=False)


def test_timeout_aborts_by_default(capsys):
    comm = _SilentPeerComm(rank=0)
    with pytest.raises(SystemExit):
        composite(comm, empty_image((4, 3, 4), "max"), "max", timeout=0.05)
    assert comm.aborted == 1
    assert "ClusterError: rank 0: no message from rank 1" in capsys.readouterr().err


def test_composite_rejects_bad_arguments_before_communicating():
    comm = _SilentPeerComm()
    img = empty_image((4, 3, 4), "over")
    with pytest.raises(ValueError, match="permutation"):
        composite(comm, img, "over", order=[1, 1])
    with pytest.raises(ValueError, match="root"):
        composite(comm, img, "over", root=2)
    with pytest.raises(ValueError, match="C>=4"):
        composite(comm, img[..., :2], "over")
    assert comm.reqs == []


# ----------------------------------------------------------------------- decompose


@pytest.mark.parametrize("nz", [2, 3, 7, 8, 64, 101])
def test_slab_bounds_tile_cells(nz):
    for nparts in range(1, min(nz - 1, 9) + 1):
        b = slab_bounds(nz, nparts)
        assert len(b) == nparts
        assert b[0][0] == 0 and b[-1][1] == nz - 1
        assert all(b[r][1] == b[r + 1][0] for r in range(nparts - 1))  # one shared slice
        cells = [c for z0, z1 in b for c in range(z0, z1)]
        assert cells == list(range(nz - 1))  # no gap, no double count
        sizes = [z1 - z0 for z0, z1 in b]
        assert min(sizes) >= 1 and max(sizes) - min(sizes) <= 1
        assert sizes == sorted(sizes, reverse=True)


def test_slab_bounds_examples_and_errors():
    assert slab_bounds(7, 3) == [(0, 2), (2, 4), (4, 6)]
    assert slab_bounds(8, 3) == [(0, 3), (3, 5), (5, 7)]
    assert slab_bounds(2, 1) == [(0, 1)]
    for nz, nparts in [(1, 1), (5, 0), (5, 5)]:
        with pytest.raises(ValueError):
            slab_bounds(nz, nparts)


def test_visibility_order():
    b = slab_bounds(10, 3)
    assert visibility_order(b, 0.3) == [0, 1, 2]
    assert visibility_order(b, -1e-9) == [2, 1, 0]
    assert visibility_order(b, 0.0) == [0, 1, 2]
    shuffled = [b[2], b[0], b[1]]  # rank 0 owns the top slab
    assert visibility_order(shuffled, 1.0) == [1, 2, 0]
    assert visibility_order(shuffled, -1.0) == [0, 2, 1]


def test_import_needs_no_mpi():
    code = "import sys, lscem.cluster, lscem.cluster.testing; print('mpi4py' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], env=_env(), capture_output=True,
                         text=True, timeout=60, check=True)
    assert out.stdout.strip() == "False"


# ----------------------------------------------------------------------- MPI runs


def _env():
    # make the lscem this test imported importable by the scripts (harmless if installed)
    env = dict(os.environ)
    pkg_parent = str(Path(lscem.__file__).parent.parent)  # not resolved: keeps a symlink
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [pkg_parent, env.get("PYTHONPATH")]))
    return env


def _mpiexec(n, script, *args, timeout=120.0):
    """Run ``mpiexec -n n python script args``; kill its process group on timeout."""
    if not MPIEXEC.exists():
        pytest.skip(f"no mpiexec next to {sys.executable} (pip install mpich)")
    if importlib.util.find_spec("mpi4py") is None:
        pytest.skip("mpi4py is not installed")
    cmd = [str(MPIEXEC), "-n", str(n), sys.executable, str(SCRIPTS / script), *map(str, args)]
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=_env(), start_new_session=True)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
        pytest.fail(f"{' '.join(cmd)} still running after {timeout} s (killed)\n"
                    f"stdout:\n{out[-3000:]}\nstderr:\n{err[-3000:]}")
    return proc.returncode, out, err, time.monotonic() - t0


@pytest.mark.mpi
@pytest.mark.parametrize("p", [1, 2, 3, 4, 5, 6])
def test_mpi_composite_matches_reference(p):
    rc, out, err, _ = _mpiexec(p, "composite_check.py", "--seeds", 3)
    assert rc == 0, f"rc={rc}\nstdout:\n{out[-3000:]}\nstderr:\n{err[-3000:]}"
    report = json.loads(out.strip().splitlines()[-1])
    assert report["p"] == p and report["ok"]
    checks = report["checks"]
    assert {c["op"] for c in checks} == set(OPERATORS)
    assert len(checks) == 6 * len(OPERATORS)
    assert all(c["ok"] and c["bytes_ok"] and c["input_untouched"] for c in checks)


FAILURES = [
    # (ranks, mode, victim, expected in stderr)
    (4, "sleep", 1, r"rank \d: no message from rank 1 within [\d.]+ s during round \d"),
    (3, "sleep", 1, r"rank 0: no message from rank 1 within [\d.]+ s during fold"),
    (4, "exit0", 2, r"rank \d: no message from rank 2 within [\d.]+ s during round \d"),
    (3, "crash", 2, r""),  # os._exit(5): mpiexec itself ends the job
    (4, "raise", 3, r"planted failure"),
]


@pytest.mark.mpi
@pytest.mark.parametrize("p, mode, victim, pattern", FAILURES,
                         ids=[f"{m}-p{p}-r{v}" for p, m, v, _ in FAILURES])
def test_mpi_failed_rank_ends_job(p, mode, victim, pattern):
    rc, out, err, elapsed = _mpiexec(p, "composite_fail.py", mode, "--victim", victim,
                                     "--timeout", 1.5, timeout=60.0)
    assert rc != 0, f"stdout:\n{out}\nstderr:\n{err}"
    assert re.search(pattern, err), err[-3000:]
    assert elapsed < 30.0  # a few 1.5 s deadlines plus start-up, not the 60 s kill
