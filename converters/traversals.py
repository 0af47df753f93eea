"""The traversal index: for each train frame, the other passes of the same place.

The rule (PROTOCOL.md), for an *origin* frame ``o`` at world position ``p_o`` with
heading ``yaw_o``:

1. Another sequence ``s`` of the same split *matches* when its nearest pose heading the
   same way (``|yaw - yaw_o| <= heading_tol``, 45 deg by default: wider than a lane
   change, narrower than a turn or the opposite lane) lies within ``match_radius``
   (3.0 m, BEV) of ``p_o``. Taking the nearest *same-direction* pose keeps a sequence
   that drives the street both ways from being matched by its opposite pass.
2. The window ``[lo, hi]`` (Lyft ``[0, 70]`` m, nuScenes ``[0, 30]`` m) is measured along
   ``s``'s own path (arc length), starting at the projection of ``p_o`` onto ``s`` at the
   matched pose: so a curved road keeps its traversals, which a straight line ahead of
   the origin would lose.
3. ``s`` must cover the whole window: its path starts no later than ``lo + step/2`` and
   ends no earlier than ``hi - step/2`` (half a station of slack at each end).
4. One station every ``step`` metres (2 m) from ``lo`` to ``hi``; each takes the frame of
   ``s`` nearest to it in arc length (the first of equals); repeats are dropped, order
   kept.
5. An origin is kept when at least ``min_traversals`` (2) sequences match.

Frames are located with a k-d tree (``scipy.spatial.cKDTree``) and the stations of all
matches are resolved with one vectorised ``searchsorted``, so the index of 20,000
frames takes well under a second. :func:`traversal_index_bruteforce` applies the same
rule with plain loops, as the independent check and the benchmark baseline.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit
from scipy.spatial import cKDTree

from modest_bench.errors import check_param

HEADING_TOL_DEG = 45.0


@dataclass(frozen=True)
class TraversalParams:
    """Parameters of the traversal rule (metres, degrees)."""

    window: tuple = (0.0, 70.0)
    step: float = 2.0
    match_radius: float = 3.0
    heading_tol: float = HEADING_TOL_DEG
    min_traversals: int = 2

    def check(self, owner: str = "build_traversal_index") -> "TraversalParams":
        lo, hi = self.window
        check_param("window", self.window, np.isfinite(lo) and np.isfinite(hi) and lo < hi,
                    "a pair (lo, hi) of floats with lo < hi", owner)
        check_param("step", self.step, self.step > 0, "a float in (0, inf)", owner)
        check_param("match_radius", self.match_radius, self.match_radius > 0, "a float in (0, inf)", owner)
        check_param("heading_tol", self.heading_tol, 0 < self.heading_tol <= 180,
                    "a float in (0, 180] (degrees)", owner)
        check_param("min_traversals", self.min_traversals,
                    isinstance(self.min_traversals, (int, np.integer)) and self.min_traversals >= 1,
                    "an int >= 1", owner)
        return self

    def stations(self) -> np.ndarray:
        lo, hi = self.window
        k = int(math.floor((hi - lo) / self.step + 1e-9))
        return lo + self.step * np.arange(k + 1)

    def to_dict(self) -> dict:
        return {"window": [float(self.window[0]), float(self.window[1])], "step": float(self.step),
                "match_radius": float(self.match_radius), "heading_tol_deg": float(self.heading_tol),
                "min_traversals": int(self.min_traversals),
                "window_along": "arc length of the other traversal's path"}


def _wrap(a):
    return (np.asarray(a, np.float64) + np.pi) % (2 * np.pi) - np.pi


def _prepare(xy, yaw, sequence, timestamp):
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    yaw = np.asarray(yaw, np.float64).reshape(-1)
    sequence = np.asarray(sequence).reshape(-1)
    timestamp = np.asarray(timestamp, np.float64).reshape(-1)
    n = len(xy)
    if not (len(yaw) == len(sequence) == len(timestamp) == n):
        raise ValueError("xy, yaw, sequence and timestamp must have one entry a frame")
    return xy, yaw, sequence, timestamp


def build_traversal_index(xy, yaw, sequence, timestamp, origins, params: TraversalParams | None = None,
                          **kwargs) -> dict:
    """Index the other traversals of every origin frame.

    Parameters
    ----------
    xy : ndarray of shape (F, 2), metres
        World BEV position of every candidate frame (one split, sweeps included).
    yaw : ndarray of shape (F,), radians
        World heading of each frame (the LiDAR x axis).
    sequence : ndarray of shape (F,)
        Sequence label of each frame (any sortable type).
    timestamp : ndarray of shape (F,)
        Orders the frames of a sequence along its path.
    origins : ndarray of int
        Indices (into the F frames) of the frames to index.
    params : TraversalParams, optional
        Or its fields as keyword arguments.

    Returns
    -------
    dict int -> list of (sequence label, ndarray of int)
        For each kept origin (ascending), its traversals sorted by sequence label, each
        with the indices of its window frames in path order.
    """
    params = (params or TraversalParams(**kwargs)).check()
    xy, yaw, sequence, timestamp = _prepare(xy, yaw, sequence, timestamp)
    origins = np.unique(np.asarray(origins, np.int64).reshape(-1))
    if not len(origins) or not len(xy):
        return {}
    seq_labels, seq_code = np.unique(sequence, return_inverse=True)
    order = np.lexsort((np.arange(len(xy)), timestamp, seq_code))  # path order, stable
    rank = np.empty(len(order), np.int64)
    rank[order] = np.arange(len(order))
    sxy, syaw, scode = xy[order], yaw[order], seq_code[order]
    starts = np.searchsorted(scode, np.arange(len(seq_labels)), side="left")
    ends = np.searchsorted(scode, np.arange(len(seq_labels)), side="right")
    d = sxy[1:] - sxy[:-1]
    step_len = np.r_[0.0, np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1])]
    arc = np.empty(len(sxy))
    for a, b in zip(starts, ends):  # arc length from each sequence's first frame
        step_len[a] = 0.0
        arc[a:b] = np.cumsum(step_len[a:b])

    o = rank[origins]  # origins in sorted order
    near = cKDTree(sxy[o]).sparse_distance_matrix(cKDTree(sxy), params.match_radius, output_type="ndarray")
    pair_o, pair_c = o[near["i"].astype(np.int64)], near["j"].astype(np.int64)
    tol = math.radians(params.heading_tol)
    keep = (scode[pair_c] != scode[pair_o]) & (np.abs(_wrap(syaw[pair_c] - syaw[pair_o])) <= tol + 1e-12)
    pair_o, pair_c = pair_o[keep], pair_c[keep]
    if not len(pair_o):
        return {}
    d2 = ((sxy[pair_c] - sxy[pair_o]) ** 2).sum(1)
    # nearest pose per (origin, sequence); ties to the earliest frame. Three stable sorts
    # are several times faster than one lexsort on millions of pairs.
    srt = np.argsort(pair_c, kind="stable")
    srt = srt[np.argsort(d2[srt], kind="stable")]
    group = pair_o * len(seq_labels) + scode[pair_c]
    srt = srt[np.argsort(group[srt], kind="stable")]
    pair_o, pair_c = pair_o[srt], pair_c[srt]
    first = np.r_[True, (pair_o[1:] != pair_o[:-1]) | (scode[pair_c[1:]] != scode[pair_c[:-1]])]
    pair_o, j0 = pair_o[first], pair_c[first]
    s = scode[j0]

    u = np.column_stack([np.cos(syaw[j0]), np.sin(syaw[j0])])
    arc0 = arc[j0] + ((sxy[pair_o] - sxy[j0]) * u).sum(1)
    lo, hi = params.window
    half = params.step / 2
    covers = (arc[starts[s]] <= arc0 + lo + half) & (arc[ends[s] - 1] >= arc0 + hi - half)
    pair_o, s, arc0 = pair_o[covers], s[covers], arc0[covers]

    uniq, counts = np.unique(pair_o, return_counts=True)
    keep = np.isin(pair_o, uniq[counts >= params.min_traversals])
    pair_o, s, arc0 = pair_o[keep], s[keep], arc0[keep]
    first_eq = np.arange(len(arc))
    same = np.r_[False, (arc[1:] == arc[:-1]) & (scode[1:] == scode[:-1])]
    # the first frame among equal arc positions (a car standing still), as argmin picks
    first_eq = np.maximum.accumulate(np.where(same, 0, first_eq))
    stations = params.stations()
    out = np.zeros((len(pair_o), len(stations)), np.int64)
    counts = np.zeros(len(pair_o), np.int64)
    _pick_stations(arc, first_eq, starts[s], ends[s] - 1, arc0, stations, out, counts)
    result: dict = {}
    origin_ids = order[pair_o].tolist()
    out = order[out]
    for p, (po, ss, n) in enumerate(zip(origin_ids, s.tolist(), counts.tolist())):
        result.setdefault(po, []).append((seq_labels[ss], out[p, :n]))
    return dict(sorted(result.items()))


@njit(cache=True)
def _pick_stations(arc, first_eq, first, last, arc0, stations, out, counts):
    """For match p, the frame of [first[p], last[p]] nearest in arc to each station
    (ties and equal arcs: the earliest), repeats dropped; written to out[p, :counts[p]]."""
    for p in range(len(arc0)):
        a, b = first[p], last[p]
        # q = last index with arc <= target (a - 1 when none): bisect for the first station
        lo_i, hi_i = a, b + 1
        target = arc0[p] + stations[0]
        while lo_i < hi_i:
            mid = (lo_i + hi_i) // 2
            if arc[mid] <= target:
                lo_i = mid + 1
            else:
                hi_i = mid
        q = lo_i - 1
        n, prev = 0, -1
        for k in range(len(stations)):
            target = arc0[p] + stations[k]
            while q < b and arc[q + 1] <= target:
                q += 1
            if q < a:
                pick = a
            elif q == b:
                pick = first_eq[q]
            else:
                left = first_eq[q]
                pick = q + 1 if arc[q + 1] - target < target - arc[left] else left
            if pick != prev:
                out[p, n] = pick
                n += 1
                prev = pick
        counts[p] = n


def traversal_index_bruteforce(xy, yaw, sequence, timestamp, origins,
                               params: TraversalParams | None = None, **kwargs) -> dict:
    """The rule of :func:`build_traversal_index` with plain loops, O(origins x frames).

    Same parameters and result; the independent check and the benchmark baseline.
    """
    params = (params or TraversalParams(**kwargs)).check()
    xy, yaw, sequence, timestamp = _prepare(xy, yaw, sequence, timestamp)
    lo, hi = params.window
    tol = math.radians(params.heading_tol)
    by_seq: dict = {}
    for i in range(len(xy)):
        by_seq.setdefault(sequence[i], []).append(i)
    paths = {}
    for name, idx in by_seq.items():
        idx = sorted(idx, key=lambda i: (timestamp[i], i))
        arc = [0.0]
        for a, b in zip(idx[:-1], idx[1:]):
            dx, dy = xy[b, 0] - xy[a, 0], xy[b, 1] - xy[a, 1]
            arc.append(arc[-1] + math.sqrt(dx * dx + dy * dy))
        paths[name] = (idx, arc)
    result = {}
    for og in sorted(set(int(v) for v in np.asarray(origins).reshape(-1))):
        found = []
        for name in sorted(paths):
            if name == sequence[og]:
                continue
            idx, arc = paths[name]
            best, best_d2 = None, None
            for k, i in enumerate(idx):
                dyaw = (yaw[i] - yaw[og] + math.pi) % (2 * math.pi) - math.pi
                d2 = (xy[i, 0] - xy[og, 0]) ** 2 + (xy[i, 1] - xy[og, 1]) ** 2
                if abs(dyaw) <= tol + 1e-12 and math.sqrt(d2) <= params.match_radius:
                    if best_d2 is None or d2 < best_d2:
                        best, best_d2 = k, d2
            if best is None:
                continue
            j = idx[best]
            a0 = arc[best] + ((xy[og, 0] - xy[j, 0]) * math.cos(yaw[j])
                              + (xy[og, 1] - xy[j, 1]) * math.sin(yaw[j]))
            if arc[0] > a0 + lo + params.step / 2 or arc[-1] < a0 + hi - params.step / 2:
                continue
            frames = []
            for station in params.stations():
                target = a0 + station
                k = min(range(len(arc)), key=lambda q: (abs(arc[q] - target), q))
                if not frames or frames[-1] != idx[k]:
                    frames.append(idx[k])
            found.append((name, np.array(frames, np.int64)))
        if len(found) >= params.min_traversals:
            result[og] = found
    return result
