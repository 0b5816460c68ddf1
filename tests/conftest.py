"""Shared fixtures: one OpenCL runtime (PoCL CPU device) for the whole session."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage

from lscem.runtime import Runtime


_SHM = Path("/dev/shm")


def _mpich_segments() -> set:
    """MPICH's shared-memory segments of this user (a rank that is killed or calls
    MPI_Abort leaves its segment behind: ~3 MiB of RAM each)."""
    try:
        return {p.name for p in _SHM.glob("mpich_shm_*") if p.stat().st_uid == os.getuid()}
    except OSError:
        return set()


def pytest_sessionstart(session):
    session.config._lscem_shm_before = _mpich_segments()


def pytest_sessionfinish(session, exitstatus):
    """Remove the segments the MPI tests' aborted jobs left (only those that appeared
    during this session; a live job keeps its mapping even once the name is gone)."""
    before = getattr(session.config, "_lscem_shm_before", None)
    if before is None:
        return
    for name in _mpich_segments() - before:
        try:
            (_SHM / name).unlink()
        except OSError:
            pass


@pytest.fixture(scope="session")
def runtime():
    """The default device (PoCL CPU unless PYOPENCL_CTX says otherwise)."""
    return Runtime()


def shared_data_dir() -> Path:
    env = os.environ.get("LSCEM_SHARED_DATA")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[1].parent / "shared" / "data"


def smooth_volume(shape, dtype, seed=0):
    """A smooth random volume (gradients small enough that float32 position rounding
    stays far below the tolerances), scaled to the dtype's usual range."""
    rng = np.random.default_rng(seed)
    a = ndimage.gaussian_filter(rng.random(shape), 1.5)
    a = (a - a.min()) / (a.max() - a.min())
    dtype = np.dtype(dtype)
    if dtype == np.uint8:
        return (a * 255).round().astype(np.uint8)
    if dtype == np.uint16:
        return (a * 4095).round().astype(np.uint16)
    return a.astype(np.float32)


def value_range(dtype) -> float:
    return {np.dtype(np.uint8): 255.0, np.dtype(np.uint16): 4095.0}.get(np.dtype(dtype), 1.0)


def mode_kw(mode, dtype) -> dict:
    """Mode parameters for smooth_volume data of ``dtype``, for tests that compare two
    builds of one render: nearest's threshold and alpha's ramp within the value range."""
    rng = value_range(dtype)
    if mode == "nearest":
        return {"threshold": 0.55 * rng}
    if mode == "alpha":
        import lscem

        return {"tf": lscem.TransferFunction.ramp(0.2 * rng, 0.9 * rng, opacity=0.3), "ert": 0.97}
    return {}
