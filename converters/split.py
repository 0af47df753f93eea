"""Geographic train/test split of whole sequences (PROTOCOL.md).

A cutoff on one world axis separates the two sets: a sequence whose every frame lies
below the cutoff is *train*, one whose every frame lies at or above it is *test*, and a
sequence that straddles the line is dropped (its frames would let the detector see test
places during training). Defaults: Lyft ``y = 1700 m``, nuScenes ``x = 1500 m``.

``cutoff="auto"`` chooses the cutoff that gives the requested share of test frames.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from modest_bench.errors import ConfigError, check_param

AXES = ("x", "y")


@dataclass
class Split:
    """Outcome of :func:`split_sequences`.

    cutoff : float, metres on ``axis``
    assignment : dict sequence -> "train" | "test" | "dropped"
    frames : dict "train" | "test" | "dropped" -> number of frames
    """

    axis: str
    cutoff: float
    mode: str
    assignment: dict = field(default_factory=dict)
    frames: dict = field(default_factory=dict)
    requested_test_share: float | None = None

    @property
    def test_share(self) -> float:
        kept = self.frames.get("train", 0) + self.frames.get("test", 0)
        return self.frames.get("test", 0) / kept if kept else 0.0

    def sequences(self, which: str) -> list:
        return sorted(s for s, a in self.assignment.items() if a == which)

    def to_dict(self) -> dict:
        return {
            "rule": f"sequence in train if every frame has world {self.axis} < cutoff, in test if "
                    f"every frame has world {self.axis} >= cutoff, dropped if it straddles",
            "axis": self.axis,
            "cutoff": self.cutoff,
            "cutoff_mode": self.mode,
            "requested_test_share": self.requested_test_share,
            "test_share": self.test_share,
            "frames": dict(self.frames),
            "sequences": {k: len(self.sequences(k)) for k in ("train", "test", "dropped")},
            "dropped_sequences": self.sequences("dropped"),
        }


def split_sequences(values: dict, cutoff=1700.0, *, axis: str = "y",
                    test_share: float | None = None) -> Split:
    """Assign whole sequences to train or test by a cutoff on one world axis.

    Parameters
    ----------
    values : dict sequence -> ndarray of shape (F,), metres
        The world coordinate on ``axis`` of every frame of the sequence (the ego
        position). Frame counts weigh the automatic cutoff.
    cutoff : float or "auto"
        Metres. ``"auto"`` picks the cutoff whose test share of the kept frames is
        closest to ``test_share`` (ties: fewer dropped frames, then the lower cutoff);
        it is the midpoint of a gap between sequence extremes.
    axis : {"x", "y"}
        Only recorded in the result; ``values`` already hold that coordinate.
    test_share : float in (0, 1), required with ``cutoff="auto"``

    Returns
    -------
    Split
    """
    owner = "split_sequences"
    check_param("axis", axis, axis in AXES, f"one of {AXES}", owner)
    if not values:
        raise ConfigError("split_sequences: there are no sequences to split")
    names = sorted(values)
    lo = np.array([float(np.min(values[s])) for s in names])
    hi = np.array([float(np.max(values[s])) for s in names])
    count = np.array([len(values[s]) for s in names])
    mode = "fixed"
    if isinstance(cutoff, str):
        check_param("cutoff", cutoff, cutoff == "auto", "a float or 'auto'", owner)
        check_param("test_share", test_share,
                    test_share is not None and 0.0 < float(test_share) < 1.0, "a float in (0, 1)", owner)
        cutoff = _auto_cutoff(lo, hi, count, float(test_share))
        mode = "auto"
    else:
        cutoff = float(cutoff)
        check_param("cutoff", cutoff, np.isfinite(cutoff), "a finite float or 'auto'", owner)
    assignment, frames = {}, {"train": 0, "test": 0, "dropped": 0}
    for s, a, b, n in zip(names, lo, hi, count):
        which = "train" if b < cutoff else "test" if a >= cutoff else "dropped"
        assignment[s] = which
        frames[which] += int(n)
    return Split(axis, float(cutoff), mode, assignment, frames,
                 None if test_share is None else float(test_share))


def _auto_cutoff(lo, hi, count, share) -> float:
    # Both sets are constant between consecutive breakpoints (sequence minima and
    # maxima); one candidate a gap, its midpoint, so the reported cutoff is not a frame's
    # own coordinate. Sizes are tiny (one per sequence), so a dense scoring is fine.
    b = np.unique(np.concatenate([lo, hi]))
    cand = (b[:-1] + b[1:]) / 2
    test = (lo[None, :] >= cand[:, None]) @ count
    train = (hi[None, :] < cand[:, None]) @ count
    kept = train + test
    ok = (train > 0) & (test > 0)
    if not ok.any():
        raise ConfigError("--cutoff auto: no cutoff leaves both a train and a test sequence "
                          "(the sequences overlap along the axis)")
    err = np.where(ok, np.abs(test / np.maximum(kept, 1) - share), np.inf)
    dropped = count.sum() - kept
    order = np.lexsort((cand, dropped, err))
    return float(cand[order[0]])
