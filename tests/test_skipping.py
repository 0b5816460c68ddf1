"""The empty-space-skipping table against a brute-force loop over blocks."""

from __future__ import annotations

import numpy as np
import pytest

from lscem.skipping import block_keys, block_ranges, table_shape
from lscem.transfer import TransferFunction


@pytest.mark.parametrize("shape,block", [((9, 10, 11), 4), ((17, 5, 33), 8), ((2, 2, 2), 2)])
def test_block_ranges_brute_force(shape, block):
    rng = np.random.default_rng(4)
    data = rng.integers(0, 1000, shape).astype(np.uint16)
    lo, hi = block_ranges(data, block)
    assert lo.shape == table_shape(shape, block)
    for bz, by, bx in np.ndindex(*lo.shape):
        sub = data[bz * block: bz * block + block + 1, by * block: by * block + block + 1,
                   bx * block: bx * block + block + 1]
        assert lo[bz, by, bx] == sub.min() and hi[bz, by, bx] == sub.max()


def test_alpha_key_is_max_opacity_over_the_range():
    tf = TransferFunction(np.array([[1, 1, 1, 0.0], [1, 1, 1, 0.0], [1, 1, 1, 0.5], [1, 1, 1, 0.2]]),
                          lo=0.0, hi=3.0)
    table = tf.kernel_table(4, 1.0)
    lo = np.array([[[0.0, 0.0, 2.5]]], np.float32)
    hi = np.array([[[0.0, 0.9, 3.0]]], np.float32)
    key = block_keys("alpha", lo, hi, tf_table=table, tf_lo=tf.lo, tf_scale=tf.scale)
    assert key[0, 0, 0] == 0.0                      # exactly at row 0: transparent
    assert key[0, 0, 1] == pytest.approx(0.5)       # margin row 2 reached: conservative
    assert key[0, 0, 2] == pytest.approx(0.5)
