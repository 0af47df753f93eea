"""Traversal index: hand-built roads with known answers, and random road networks
against the brute-force twin (the same rule written with plain loops)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from modest_bench.converters.traversals import (TraversalParams, build_traversal_index,
                                                traversal_index_bruteforce)
from modest_bench.errors import ConfigError


def straight(name, n, y=0.0, x0=0.0, spacing=2.0, reverse=False):
    """A sequence driving along +x (or -x) at height y: (xy, yaw, seq, ts)."""
    x = x0 + spacing * np.arange(n)
    if reverse:
        x = x[::-1]
    xy = np.column_stack([x, np.full(n, y)])
    yaw = np.full(n, math.pi if reverse else 0.0)
    return xy, yaw, np.array([name] * n), np.arange(n, dtype=float)


def stack(*parts):
    return tuple(np.concatenate(p) for p in zip(*parts))


def as_plain(index):
    return {o: [(s, f.tolist()) for s, f in t] for o, t in index.items()}


def test_parallel_lanes_known_answer():
    # origin sequence a, traversals b (1 m to the side, offset by 1 m) and c; d drives the
    # opposite way, e is 4 m away, f stops after 40 m: only b and c count
    a = straight("a", 60)
    b = straight("b", 60, y=1.0, x0=1.0)
    c = straight("c", 100, y=-1.0, x0=-20.0, spacing=1.0)
    d = straight("d", 60, y=0.5, reverse=True)
    e = straight("e", 60, y=4.0)
    f = straight("f", 20, y=0.2)
    xy, yaw, seq, ts = stack(a, b, c, d, e, f)
    index = build_traversal_index(xy, yaw, seq, ts, [0], window=(0.0, 70.0), step=2.0)
    assert list(index) == [0]
    got = dict((s, fr) for s, fr in index[0])
    assert sorted(got) == ["b", "c"]
    # b: frames at x = 1, 3, 5, ...: the station at x = 0 is nearest x = 1 (arc 0 at the
    # projection x = 0 -> frame 0 of b is 1 m ahead), each station 2k takes frame k - 0.5
    # rounded to the earlier one on ties: x = 1 (k=0), 1 (k=1: |2-1| = |2-3|, earlier), ...
    off_b = 60
    expect_b = [off_b + k for k in range(0, 35)]
    assert got["b"].tolist() == expect_b
    # c: 1 m spacing starting at x = -20: station x = 2k is frame 20 + 2k
    off_c = 120
    assert got["c"].tolist() == [off_c + 20 + 2 * k for k in range(36)]


def test_min_traversals_and_heading_tolerance():
    a = straight("a", 50)
    b = straight("b", 50, y=1.0)
    xy, yaw, seq, ts = stack(a, b)
    assert build_traversal_index(xy, yaw, seq, ts, [0], window=(0, 30)) == {}
    assert list(build_traversal_index(xy, yaw, seq, ts, [0], window=(0, 30), min_traversals=1)) == [0]
    # a 50 deg turn of b's heading is beyond the default 45 deg tolerance
    yaw2 = yaw.copy()
    yaw2[50:] = math.radians(50)
    assert build_traversal_index(xy, yaw2, seq, ts, [0], window=(0, 30), min_traversals=1) == {}
    assert build_traversal_index(xy, yaw2, seq, ts, [0], window=(0, 30), min_traversals=1,
                                 heading_tol=60) != {}


def test_standing_car_takes_first_of_equal_positions():
    a = straight("a", 40)
    xb = np.r_[np.arange(0, 20, 2.0), np.full(5, 20.0), np.arange(22, 80, 2.0)]
    b = (np.column_stack([xb, np.ones_like(xb)]), np.zeros(len(xb)), np.array(["b"] * len(xb)),
         np.arange(len(xb), dtype=float))
    c = straight("c", 40, y=-1.0)
    xy, yaw, seq, ts = stack(a, b, c)
    index = build_traversal_index(xy, yaw, seq, ts, [0], window=(0, 60))
    frames_b = dict(index[0])["b"].tolist()
    assert 40 + 10 in frames_b and not any(40 + k in frames_b for k in (11, 12, 13, 14))
    assert frames_b == sorted(set(frames_b))
    assert as_plain(index) == as_plain(traversal_index_bruteforce(xy, yaw, seq, ts, [0], window=(0, 60)))


def road_network(n_seq, n_frames, seed):
    """Sequences on three ring roads, in both directions, with noise and random speed."""
    rng = np.random.default_rng(seed)
    parts = []
    for s in range(n_seq):
        ring = rng.integers(3)
        centre = np.array([[0.0, 0.0], [150.0, 0.0], [0.0, 170.0]][ring])
        radius = 60.0 + 15 * ring + rng.normal(0, 1.0)
        rev = rng.random() < 0.3
        arc = rng.uniform(0, 60) + np.cumsum(rng.uniform(0.5, 3.5, n_frames))
        th = arc / radius * (-1 if rev else 1)
        xy = centre + radius * np.column_stack([np.cos(th), np.sin(th)]) + rng.normal(0, 0.1, (n_frames, 2))
        yaw = th + (-1 if rev else 1) * math.pi / 2 + rng.normal(0, 0.05, n_frames)
        parts.append((xy, yaw, np.array([f"s{s:02d}"] * n_frames), rng.uniform(0, 1) + np.arange(n_frames)))
    return stack(*parts)


@pytest.mark.parametrize("seed,window,step,radius", [
    (0, (0.0, 70.0), 2.0, 3.0), (1, (0.0, 30.0), 2.0, 3.0), (2, (-10.0, 40.0), 1.5, 2.0),
    (3, (0.0, 70.0), 5.0, 4.0),
])
def test_agrees_with_bruteforce(seed, window, step, radius):
    xy, yaw, seq, ts = road_network(14, 70, seed)
    origins = np.arange(0, len(xy), 4)
    fast = build_traversal_index(xy, yaw, seq, ts, origins, window=window, step=step, match_radius=radius)
    slow = traversal_index_bruteforce(xy, yaw, seq, ts, origins, window=window, step=step, match_radius=radius)
    assert len(fast) > 10, f"seed {seed}: the test world has too few indexed frames"
    assert as_plain(fast) == as_plain(slow), f"seed {seed} window {window}: fast and brute force differ"


def test_every_frame_lies_in_the_window():
    xy, yaw, seq, ts = road_network(14, 70, 5)
    lo, hi, r, step = 0.0, 70.0, 3.0, 2.0
    index = build_traversal_index(xy, yaw, seq, ts, np.arange(len(xy)))
    assert index
    for o, travs in index.items():
        assert len(travs) >= 2
        h = np.array([math.cos(yaw[o]), math.sin(yaw[o])])
        for s, frames in travs:
            assert s != seq[o] and np.all(seq[frames] == s)
            d = xy[frames] - xy[o]
            # the arc length along the other path bounds the straight-line distance
            assert np.all(np.hypot(d[:, 0], d[:, 1]) <= hi + r + step), (o, s)
            assert d[0] @ h >= lo - r - step
            assert np.all(np.diff(ts[frames]) > 0)  # path order, no repeats


def test_bad_parameters():
    xy, yaw, seq, ts = stack(straight("a", 5))
    with pytest.raises(ConfigError, match="'window' parameter"):
        build_traversal_index(xy, yaw, seq, ts, [0], window=(10, 0))
    with pytest.raises(ConfigError, match="'step' parameter"):
        build_traversal_index(xy, yaw, seq, ts, [0], step=0)
    assert TraversalParams().stations().tolist() == [2.0 * k for k in range(36)]
    assert build_traversal_index(xy, yaw, seq, ts, []) == {}
