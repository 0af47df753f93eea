"""Traversal index: hand-built roads with known answers, and random road networks
against the brute-force twin (the same rule over whole sequences, mark by mark). The
authors' own split_traintest.py runs in test_authors_code.py."""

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
    # origin sequence a at x = 0; b (1 m to the side, shifted 1 m) and c drive the same
    # way, d the opposite way; e is 4 m away, f stops after 40 m
    a = straight("a", 60)
    b = straight("b", 60, y=1.0, x0=1.0)
    c = straight("c", 100, y=-1.0, x0=-20.0, spacing=1.0)
    d = straight("d", 60, y=0.5, reverse=True)
    e = straight("e", 60, y=4.0)
    f = straight("f", 20, y=0.2)
    xy, yaw, seq, ts = stack(a, b, c, d, e, f)
    index = build_traversal_index(xy, yaw, seq, ts, [0], window=(0.0, 70.0), step=2.0)
    assert list(index) == [0]
    got = dict((s, fr.tolist()) for s, fr in index[0])
    assert sorted(got) == ["b", "c", "d"]
    # b: x = 1 + 2k, nearest k = 0 (|(1, 1)| = 1.41 m); the first frame beyond the mark 2m
    # (distance sqrt(x^2 + 1) > 2m) is x = 2m + 1 (k = m) up to the last mark 70
    off_b = 60
    assert got["b"] == [off_b + 0] + [off_b + k for k in range(1, 36)]
    # c: x = -20 + k, y = -1, nearest x = 0 (k = 20); beyond the mark 2m: x = 2m (k = 20 + 2m)
    off_c = 120
    assert got["c"] == [off_c + 20] + [off_c + 20 + 2 * m for m in range(1, 36)]
    # d drives -x (frame k at x = 118 - 2k): nearest x = 0 (k = 59), walked backwards in
    # time: beyond the mark 2m the last earlier frame is x = 2m (k = 59 - m)
    off_d = 220
    assert got["d"] == [off_d + 59] + [off_d + 59 - m for m in range(1, 36)]
    assert as_plain(index) == as_plain(traversal_index_bruteforce(xy, yaw, seq, ts, [0], window=(0.0, 70.0)))


def test_a_scan_beyond_two_marks_counts_twice():
    # b's scans every 3 m: the scan at x = 6 is the first beyond 4 m and 5 m... with marks
    # every 2 m, the scan at x = 3k serves each mark it is the first beyond
    a = straight("a", 40)
    b = straight("b", 30, y=1.0, spacing=3.0)
    c = straight("c", 30, y=-1.0, spacing=3.0)
    xy, yaw, seq, ts = stack(a, b, c)
    index = build_traversal_index(xy, yaw, seq, ts, [0], window=(0.0, 30.0))
    frames_b = dict(index[0])["b"].tolist()
    expect = [0]
    for m in range(2, 31, 2):  # first x = 3k with sqrt(x^2 + 1) > m
        expect.append(next(k for k in range(30) if math.hypot(3.0 * k, 1.0) > m))
    assert frames_b == [40 + k for k in expect]
    assert len(frames_b) == 16 and len(set(frames_b)) < len(frames_b)  # repeats kept


def test_min_traversals_and_coverage():
    a = straight("a", 50)
    b = straight("b", 50, y=1.0)
    xy, yaw, seq, ts = stack(a, b)
    assert build_traversal_index(xy, yaw, seq, ts, [0], window=(0, 30)) == {}
    assert list(build_traversal_index(xy, yaw, seq, ts, [0], window=(0, 30), min_traversals=1)) == [0]
    # the heading of b does not decide whether it matches, only the walking direction:
    # turned around, b is walked backwards from its nearest frame and runs out of frames
    yaw2 = yaw.copy()
    yaw2[50:] = math.pi
    assert build_traversal_index(xy, yaw2, seq, ts, [0], window=(0, 30), min_traversals=1) == {}
    # an origin at b's far end: walked backwards, b covers the window again
    got = build_traversal_index(xy, yaw2, seq, ts, [49], window=(0, 30), min_traversals=1)
    assert [s for s, _ in got[49]] == ["b"] and dict(got[49])["b"][0] == 99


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
        th = arc / radius if not rev else (200.0 - arc) / radius  # reversed: the same arc, clockwise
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


def test_every_frame_passes_its_mark():
    xy, yaw, seq, ts = road_network(14, 70, 5)
    index = build_traversal_index(xy, yaw, seq, ts, np.arange(len(xy)))
    assert index
    opposite = 0
    for o, travs in index.items():
        assert len(travs) >= 2
        h = np.array([math.cos(yaw[o]), math.sin(yaw[o])])
        for s, frames in travs:
            assert s != seq[o] and np.all(seq[frames] == s) and len(frames) == 36
            d = np.hypot(*(xy[frames] - xy[o]).T)
            assert d[0] <= 3.0 and np.all(d[1:] > np.arange(2.0, 71.0, 2.0))
            way = np.sign(np.diff(ts[frames]))
            back = h @ np.array([math.cos(yaw[frames[0]]), math.sin(yaw[frames[0]])]) <= 0
            assert np.all(way <= 0) if back else np.all(way >= 0)  # walked backwards when opposite
            opposite += back
    assert opposite, "the random world has no opposite-direction traversal"


def test_bad_parameters():
    xy, yaw, seq, ts = stack(straight("a", 5))
    with pytest.raises(ConfigError, match="'window' parameter"):
        build_traversal_index(xy, yaw, seq, ts, [0], window=(10, 0))
    with pytest.raises(ConfigError, match="'step' parameter"):
        build_traversal_index(xy, yaw, seq, ts, [0], step=0)
    assert TraversalParams().marks().tolist() == [2.0 * k for k in range(1, 36)]
    assert build_traversal_index(xy, yaw, seq, ts, []) == {}
