"""Geographic split: hand-built sequences with known assignments and automatic cutoffs."""

from __future__ import annotations

import numpy as np
import pytest

from modest_bench.converters.split import split_sequences
from modest_bench.errors import ConfigError


def seqs():
    return {
        "a": np.array([100.0, 200.0, 300.0]),      # train
        "b": np.array([1690.0, 1699.9]),           # train (just below)
        "c": np.array([1650.0, 1750.0]),           # straddles: dropped
        "d": np.array([1700.0, 1800.0, 1900.0]),   # test (on the line counts as test)
        "e": np.array([2500.0] * 4),               # test
    }


def test_fixed_cutoff_assignment():
    s = split_sequences(seqs(), 1700.0, axis="y")
    assert s.assignment == {"a": "train", "b": "train", "c": "dropped", "d": "test", "e": "test"}
    assert s.frames == {"train": 5, "test": 7, "dropped": 2}
    d = s.to_dict()
    assert d["dropped_sequences"] == ["c"] and d["cutoff"] == 1700.0 and d["axis"] == "y"
    assert d["test_share"] == pytest.approx(7 / 12)


def brute_best(values, share):
    """Score every cutoff on a fine grid: the automatic cutoff must be at least as good."""
    best = None
    for c in np.arange(0.0, 3000.0, 0.5):
        tr = sum(len(v) for v in values.values() if v.max() < c)
        te = sum(len(v) for v in values.values() if v.min() >= c)
        if tr and te:
            err = abs(te / (tr + te) - share)
            best = err if best is None else min(best, err)
    return best


@pytest.mark.parametrize("share", [0.1, 0.3, 0.5, 0.7, 0.9])
def test_auto_cutoff_is_optimal(share):
    values = seqs()
    s = split_sequences(values, "auto", axis="y", test_share=share)
    assert s.mode == "auto"
    assert abs(s.test_share - share) <= brute_best(values, share) + 1e-12
    for name, v in values.items():
        a = s.assignment[name]
        assert (a == "train") == (v.max() < s.cutoff) and (a == "test") == (v.min() >= s.cutoff)


def test_auto_two_districts_cuts_between_them():
    values = {f"n{i}": np.array([900.0, 1000.0 + i]) for i in range(3)}
    values.update({f"s{i}": np.array([2300.0 + i, 2400.0]) for i in range(3)})
    s = split_sequences(values, "auto", axis="y", test_share=0.5)
    assert s.test_share == 0.5 and 1002.0 < s.cutoff <= 2300.0 and s.frames["dropped"] == 0


def test_bad_split_parameters():
    with pytest.raises(ConfigError, match="'test_share' parameter"):
        split_sequences(seqs(), "auto")
    with pytest.raises(ConfigError, match="'axis' parameter"):
        split_sequences(seqs(), 1700.0, axis="z")
    with pytest.raises(ConfigError, match="no cutoff leaves both"):
        split_sequences({"a": np.array([0.0, 10.0]), "b": np.array([5.0, 20.0])}, "auto", test_share=0.5)
