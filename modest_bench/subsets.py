"""Subsets of the train scenes, for the paper's data-amount experiments (Table 8: seeds
from 5% of the scenes, self-training over 100%; Fig. 6: the amount of unlabeled data).

A fraction of the scenes (``sequence`` in ``frames.jsonl``) is chosen by a fixed
permutation of the sorted scene names, and a smaller fraction takes a prefix of it:
the 5% scenes are among the 20% scenes, which are among the 50% ones, so that the rows
of an ablation differ only by the data added.
"""

from __future__ import annotations

import math

import numpy as np

from .dataset import Dataset
from .errors import check_param

#: the permutation's seed: part of the experiment's definition, not a knob
SCENE_ORDER_SEED = 0


def scene_order(ds: Dataset, frames) -> list[str]:
    """The scenes of ``frames`` in the fixed order from which fractions take a prefix."""
    scenes = sorted({str(ds.frames.get(f, {}).get("sequence", f)) for f in frames})
    perm = np.random.default_rng(SCENE_ORDER_SEED).permutation(len(scenes))
    return [scenes[i] for i in perm]


def scene_subset(ds: Dataset, frames, fraction: float) -> list[str]:
    """The frames of ``frames`` (kept in their order) whose scene is among the first
    ``ceil(fraction * scenes)`` of :func:`scene_order` (at least one scene)."""
    check_param("fraction", fraction, isinstance(fraction, (int, float)) and 0 < fraction <= 1,
                "a float in (0, 1]", "scene_subset")
    frames = list(frames)
    order = scene_order(ds, frames)
    keep = set(order[:max(1, math.ceil(fraction * len(order) - 1e-9))])
    return [f for f in frames if str(ds.frames.get(f, {}).get("sequence", f)) in keep]
