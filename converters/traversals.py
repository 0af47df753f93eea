"""The traversal index: for each origin frame, the other passes of the same place.

The rule is the authors' (``data_preprocessing/lyft/split_traintest.py``, the same in
their nuScenes copy; docs/PROTOCOL.md), for an *origin* frame ``o`` at world position
``p_o`` (the ego position) with forward vector ``f_o``, and every other sequence ``s``
of the same split, its frames in path (time) order:

1. ``j`` is the frame of ``s`` nearest to ``p_o`` in BEV (the first of equals), of any
   heading; ``s`` matches when ``|p_j - p_o| <= match_radius`` (3.0 m).
2. ``s`` drives the same way when ``f_o . f_j > 0``, else the opposite way.
3. Marks at ``lo + step, lo + 2 step, ..., <= hi`` metres (Lyft 2..70, nuScenes 2..30).
   For each mark ``m`` the traversal takes the first frame after ``j`` (same way) or the
   last frame before ``j`` (opposite way: the pass is walked backwards) whose straight
   distance from ``p_o`` exceeds ``m``. When some mark has no such frame, ``s`` is not a
   traversal (it does not cover the window).
4. The traversal's frames are ``[j, pick(mark 1), pick(mark 2), ...]``, repeats *kept*:
   a scan that is the first beyond two successive marks is used twice, and counts twice
   in the PP score's ``N_t``, as in the authors' code.
5. An origin is kept when at least ``min_traversals`` (2) sequences are traversals.

The forward vector the authors use is the first *row* of the ego rotation
(``pose[0, :3]``); for a level car it is ``(cos yaw, -sin yaw, 0)`` and the dot product
of two of them is ``cos(yaw_o - yaw_j)``, the same sign as with the heading itself.
A 1-D ``heading`` argument is taken as yaw angles.

Matches are found with a k-d tree (``scipy.spatial.cKDTree``) and the marks walked in a
numba kernel: the index of 20,000 frames (200,000 traversals) takes about 3 s
(``bench/convert_speed.py``).
:func:`traversal_index_bruteforce` applies the same rule with plain NumPy over whole
sequences, as the independent check and the benchmark baseline.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit
from scipy.spatial import cKDTree

from modest_bench.errors import check_param

RULE = ("nearest pose of any heading within match_radius; per mark the first scan beyond it "
        "(after the nearest pose, or before it on an opposite pass), repeats kept")


@dataclass(frozen=True)
class TraversalParams:
    """Parameters of the traversal rule (metres)."""

    window: tuple = (0.0, 70.0)
    step: float = 2.0
    match_radius: float = 3.0
    min_traversals: int = 2

    def check(self, owner: str = "build_traversal_index") -> "TraversalParams":
        lo, hi = self.window
        check_param("window", self.window, np.isfinite(lo) and np.isfinite(hi) and lo < hi,
                    "a pair (lo, hi) of floats with lo < hi", owner)
        check_param("step", self.step, self.step > 0, "a float in (0, inf)", owner)
        check_param("match_radius", self.match_radius, self.match_radius > 0, "a float in (0, inf)", owner)
        check_param("min_traversals", self.min_traversals,
                    isinstance(self.min_traversals, (int, np.integer)) and self.min_traversals >= 1,
                    "an int >= 1", owner)
        return self

    def marks(self) -> np.ndarray:
        """Distances from the origin that each traversal must pass: lo + step k, k >= 1."""
        lo, hi = self.window
        k = int(math.floor((hi - lo) / self.step + 1e-9))
        return lo + self.step * np.arange(1, k + 1)

    def to_dict(self) -> dict:
        return {"window": [float(self.window[0]), float(self.window[1])], "step": float(self.step),
                "match_radius": float(self.match_radius), "min_traversals": int(self.min_traversals),
                "rule": RULE}


def _forward(heading, n) -> np.ndarray:
    h = np.asarray(heading, np.float64)
    if h.ndim == 1:
        h = np.column_stack([np.cos(h), np.sin(h)])
    h = h.reshape(n, -1)
    if h.shape[1] not in (2, 3):
        raise ValueError("heading must be yaw angles (F,) or forward vectors (F, 2|3)")
    return np.ascontiguousarray(h)


def _prepare(xy, heading, sequence, timestamp):
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    sequence = np.asarray(sequence).reshape(-1)
    timestamp = np.asarray(timestamp, np.float64).reshape(-1)
    n = len(xy)
    if not (len(sequence) == len(timestamp) == n and np.asarray(heading).shape[:1] == (n,)):
        raise ValueError("xy, heading, sequence and timestamp must have one entry a frame")
    return xy, _forward(heading, n), sequence, timestamp


def _dist(d):
    return np.sqrt(d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1])  # what np.linalg.norm computes


def build_traversal_index(xy, heading, sequence, timestamp, origins, params: TraversalParams | None = None,
                          **kwargs) -> dict:
    """Index the other traversals of every origin frame.

    Parameters
    ----------
    xy : ndarray of shape (F, 2), metres
        World BEV position of every candidate frame (one split, sweeps included).
    heading : ndarray of shape (F,) radians, or (F, 2|3)
        World yaw of each frame, or its forward vector (see the module docstring).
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
        with the indices of its frames: the nearest, then one a mark (repeats kept).
    """
    params = (params or TraversalParams(**kwargs)).check()
    xy, fwd, sequence, timestamp = _prepare(xy, heading, sequence, timestamp)
    origins = np.unique(np.asarray(origins, np.int64).reshape(-1))
    if not len(origins) or not len(xy):
        return {}
    seq_labels, seq_code = np.unique(sequence, return_inverse=True)
    order = np.lexsort((np.arange(len(xy)), timestamp, seq_code))  # path order, stable
    rank = np.empty(len(order), np.int64)
    rank[order] = np.arange(len(order))
    sxy, sfwd, scode = xy[order], fwd[order], seq_code[order]
    starts = np.searchsorted(scode, np.arange(len(seq_labels)), side="left")
    ends = np.searchsorted(scode, np.arange(len(seq_labels)), side="right")

    o = rank[origins]  # origins in sorted order
    r = params.match_radius
    near = cKDTree(sxy[o]).sparse_distance_matrix(cKDTree(sxy), r * (1 + 1e-9) + 1e-9,
                                                  output_type="ndarray")
    pair_o, pair_c = o[near["i"].astype(np.int64)], near["j"].astype(np.int64)
    keep = scode[pair_c] != scode[pair_o]
    pair_o, pair_c = pair_o[keep], pair_c[keep]
    d = _dist(sxy[pair_c] - sxy[pair_o])
    keep = d <= r  # the exact distance decides, not the tree's
    pair_o, pair_c, d = pair_o[keep], pair_c[keep], d[keep]
    if not len(pair_o):
        return {}
    # nearest pose per (origin, sequence); ties to the earliest frame, as argmin. Three
    # stable sorts are several times faster than one lexsort on millions of pairs.
    srt = np.argsort(pair_c, kind="stable")
    srt = srt[np.argsort(d[srt], kind="stable")]
    group = pair_o * len(seq_labels) + scode[pair_c]
    srt = srt[np.argsort(group[srt], kind="stable")]
    pair_o, pair_c = pair_o[srt], pair_c[srt]
    first = np.r_[True, (pair_o[1:] != pair_o[:-1]) | (scode[pair_c[1:]] != scode[pair_c[:-1]])]
    pair_o, j0 = pair_o[first], pair_c[first]
    s = scode[j0]
    forward = (sfwd[pair_o] * sfwd[j0]).sum(1) > 0

    marks = params.marks()
    out = np.zeros((len(pair_o), len(marks) + 1), np.int64)
    ok = np.zeros(len(pair_o), np.bool_)
    _walk_marks(sxy, pair_o, j0, starts[s], ends[s] - 1, forward, marks, out, ok)
    pair_o, s, out = pair_o[ok], s[ok], out[ok]
    uniq, counts = np.unique(pair_o, return_counts=True)
    keep = np.isin(pair_o, uniq[counts >= params.min_traversals])
    pair_o, s, out = pair_o[keep], s[keep], order[out[keep]]
    result: dict = {}
    for po, ss, fr in zip(order[pair_o].tolist(), s.tolist(), out):
        result.setdefault(po, []).append((seq_labels[ss], fr))
    return dict(sorted(result.items()))


@njit(cache=True)
def _walk_marks(xy, origin, nearest, first, last, forward, marks, out, ok):
    """For match p, from its nearest frame walk the sequence [first[p], last[p]] forward
    (or backward) and take, for each mark, the first frame whose distance from the origin
    exceeds it; out[p] = [nearest, picks...], ok[p] when every mark was passed."""
    for p in range(len(origin)):
        ox, oy = xy[origin[p], 0], xy[origin[p], 1]
        j = nearest[p]
        out[p, 0] = j
        k = 0
        i = j
        inc = 1 if forward[p] else -1
        while k < len(marks):
            i += inc
            if i > last[p] or i < first[p]:
                break
            dx, dy = xy[i, 0] - ox, xy[i, 1] - oy
            dist = math.sqrt(dx * dx + dy * dy)
            while k < len(marks) and dist > marks[k]:
                out[p, k + 1] = i
                k += 1
        ok[p] = k == len(marks)


def traversal_index_bruteforce(xy, heading, sequence, timestamp, origins,
                               params: TraversalParams | None = None, **kwargs) -> dict:
    """The rule of :func:`build_traversal_index` over whole sequences, mark by mark.

    Same parameters and result; the independent check and the benchmark baseline.
    """
    params = (params or TraversalParams(**kwargs)).check()
    xy, fwd, sequence, timestamp = _prepare(xy, heading, sequence, timestamp)
    by_seq: dict = {}
    for i in range(len(xy)):
        by_seq.setdefault(sequence[i], []).append(i)
    paths = {name: np.array(sorted(idx, key=lambda i: (timestamp[i], i)), np.int64)
             for name, idx in by_seq.items()}
    result = {}
    for og in sorted(set(int(v) for v in np.asarray(origins).reshape(-1))):
        found = []
        for name in sorted(paths):
            if name == sequence[og]:
                continue
            idx = paths[name]
            dist = _dist(xy[idx] - xy[og])
            j = int(np.argmin(dist))
            if dist[j] > params.match_radius:
                continue
            ahead = float(fwd[og] @ fwd[idx[j]]) > 0
            frames = [j]
            for m in params.marks():
                beyond = np.flatnonzero(dist > m)
                beyond = beyond[beyond > j] if ahead else beyond[beyond < j][::-1]
                if not len(beyond):
                    break
                frames.append(int(beyond[0]))
            if len(frames) == len(params.marks()) + 1:
                found.append((name, idx[frames]))
        if len(found) >= params.min_traversals:
            result[og] = found
    return result
