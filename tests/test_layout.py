"""Cubic-bricked layout: round trip, slice-by-slice build, corner order, memory cost."""

from __future__ import annotations

import numpy as np
import pytest

from lscem.layout import CubicBricked, LayoutError, cubic_from_stack, cubic_to_stack
from lscem.params import PRESETS, resolve


BRICKS = sorted({resolve(p)["BRICK"] for p in PRESETS})


@pytest.mark.parametrize("brick", BRICKS)
@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.float32])
@pytest.mark.parametrize("shape", [(2, 2, 2), (5, 9, 17), (11, 20, 13)])
def test_round_trip_recovers_every_voxel(brick, dtype, shape):
    rng = np.random.default_rng(7)
    stack = (rng.random(shape) * 250).astype(dtype)
    cb = cubic_from_stack(stack, brick)
    np.testing.assert_array_equal(cubic_to_stack(cb), stack)


@pytest.mark.parametrize("brick", BRICKS)
def test_slice_by_slice_equals_whole_build(brick):
    rng = np.random.default_rng(8)
    stack = rng.integers(0, 4096, (9, 14, 19)).astype(np.uint16)
    whole = cubic_from_stack(stack, brick)
    grown = CubicBricked(stack.shape[1:], stack.shape[0], stack.dtype, brick)
    written = [grown.append(s) for s in stack]
    assert written == [0] + list(range(stack.shape[0] - 1))
    np.testing.assert_array_equal(grown.cells, whole.cells)


def test_append_touches_only_its_cell_layer():
    rng = np.random.default_rng(9)
    stack = rng.integers(1, 255, (6, 10, 12)).astype(np.uint8)
    cb = CubicBricked(stack.shape[1:], 6, np.uint8, 4)
    for s in stack[:4]:
        cb.append(s)
    before = cb.cells.copy()
    k = cb.append(stack[4])
    assert k == 3
    changed = np.argwhere(np.any(before != cb.cells, axis=-1))
    # every changed cell belongs to cell layer 3 (brick z 0, in-brick z 3)
    assert len(changed) > 0
    assert np.all(changed[:, 0] == 0) and np.all(changed[:, 3] == 3)


def test_corners_are_the_2x2x2_neighbourhood():
    """Independent check of the documented corner order and brick addressing."""
    rng = np.random.default_rng(10)
    stack = rng.integers(0, 60000, (7, 11, 13)).astype(np.uint16)
    b = 4
    cb = cubic_from_stack(stack, b)
    flat = cb.flat()
    nbz, nby, nbx = cb.nb
    for (k, j, i) in [(0, 0, 0), (5, 9, 11), (3, 4, 7), (2, 8, 1)]:
        brick = ((k // b) * nby + j // b) * nbx + i // b
        inner = ((k % b) * b + j % b) * b + i % b
        cell = flat[brick * b ** 3 + inner]
        want = [stack[k + dz, j + dy, i + dx] for dz in (0, 1) for dy in (0, 1) for dx in (0, 1)]
        np.testing.assert_array_equal(cell, want)


def test_memory_cost_is_about_eight_times_raw():
    shape = (40, 1024, 1024)
    raw = np.prod(shape) * 2
    cubic = CubicBricked.nbytes_for(shape, np.uint16, 8)
    assert 7.5 < cubic / raw < 8.5


def test_bad_slices_are_rejected():
    cb = CubicBricked((4, 5), 3, np.uint16, 2)
    with pytest.raises(LayoutError, match="shape"):
        cb.append(np.zeros((5, 4), np.uint16))
    with pytest.raises(LayoutError, match="dtype"):
        cb.append(np.zeros((4, 5), np.uint8))
    for _ in range(3):
        cb.append(np.zeros((4, 5), np.uint16))
    with pytest.raises(LayoutError, match="full"):
        cb.append(np.zeros((4, 5), np.uint16))
    with pytest.raises(LayoutError, match="power of two"):
        CubicBricked((4, 5), 3, np.uint16, 3)
    with pytest.raises(LayoutError, match="at least 2"):
        CubicBricked((1, 5), 3, np.uint16, 2)
