"""The PP count's lane kernels: one template, its checked-in output, and the counts of
every lane width against a brute-force NumPy count."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from modest_bench.reference import count_lanes, lanes_template

KERNELS = {1: count_lanes._range_count, 2: count_lanes._range_count2, 4: count_lanes._range_count4,
           8: count_lanes._range_count8}


def test_count_lanes_is_the_templates_output():
    path = Path(count_lanes.__file__)
    assert path.read_text() == lanes_template.module_source(), (
        f"{path} is stale: python -m modest_bench.reference.lanes_template > {path}")


@pytest.mark.parametrize("lanes", sorted(KERNELS))
def test_lane_counts_equal_brute_force(lanes):
    rng = np.random.default_rng(lanes)
    pts = rng.uniform(-1, 1, (5000, 3)).astype(np.float32)
    q = rng.uniform(-0.5, 0.5, (lanes, 3)).astype(np.float32)
    r2_lo, r2_hi = np.float32(0.09), np.float32(0.25)
    c = np.zeros(lanes, np.int32)
    KERNELS[lanes](pts[:, 0], pts[:, 1], pts[:, 2], q[:, 0].copy(), q[:, 1].copy(), q[:, 2].copy(), r2_lo, r2_hi, c)
    d2 = ((pts[None, :, :].astype(np.float64) - q[:, None, :]) ** 2).sum(-1)
    np.testing.assert_array_equal(c & 0xFFFF, (d2 <= 0.09).sum(1))
    np.testing.assert_array_equal(c >> 16, (d2 <= 0.25).sum(1))
