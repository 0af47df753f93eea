"""``evaluate``: load GT and predictions, score each method, return the DESIGN.md JSON."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from .. import __version__
from ..errors import ConfigError
from .loading import check_score_consistency, gt_source, load_ground_truth, load_predictions
from .protocol import Protocol, get_protocol, range_label
from .scoring import build_split, range_flags, score_split


def _gt_counts(gt: dict, protocol: Protocol) -> dict:
    z = np.concatenate([lab.loc[:, 2] for lab in gt.values()]) if gt else np.zeros(0)
    return {range_label(lo, hi): int((range_flags(z, lo, hi, "hard") == 0).sum())
            for lo, hi in protocol.ranges}


def evaluate(preds: Mapping, *, data=None, split: str = "test", gt_dir=None, frames=None,
             protocol=None, gt_labels: str = "label_2", strict: bool = False) -> dict:
    """Score one or several prediction sets against ground truth.

    Parameters
    ----------
    preds : mapping name -> path (KITTI label folder or OpenPCDet ``result.pkl``), or
        name -> dict frame id -> Labels (already loaded).
    data : path, optional
        A converted dataset; GT is ``DATA/training/<gt_labels>`` over ``split``.
    split : str
        Split of ``data`` (default "test").
    gt_dir : path, optional
        A folder of KITTI GT label files instead of ``data``.
    frames : path or list of str, optional
        The evaluated frames (a file of ids, one a line, or a list); default: the
        split of ``data`` or every ``ID.txt`` of ``gt_dir``.
    protocol : str, dict or Protocol, optional
        A preset name (``modest-lyft`` default, ``modest-nuscenes``, ``kitti``), a
        ``Protocol.to_dict()`` mapping, or a Protocol.
    gt_labels : {"label_2", "label_full"}
    strict : bool
        Reject prediction scores outside [0, 1].

    Returns
    -------
    dict
        ``{"tool", "protocol", "counts", "methods": {name: summary}, "curves": {name: ...}}``
        where each summary holds ``ap_bev_r40`` ... ``label_quality_bev`` (DESIGN.md)
        in percent. Prediction sets without scores are scored with all scores equal.
    """
    proto = get_protocol(protocol)
    if not preds:
        raise ConfigError("The 'preds' parameter of evaluate must name at least one prediction set.")
    folder, ids = gt_source(data=data, split=split, gt_dir=gt_dir, frames=frames, gt_labels=gt_labels)
    gt = load_ground_truth(folder, ids, proto.classes)
    loaded = {}
    for name, src in preds.items():
        if isinstance(src, Mapping):
            missing = [f for f in ids if f not in src]
            if missing:
                raise ConfigError(f"prediction set {name!r} has no entry for frame {missing[0]}")
            loaded[name] = (None, {f: src[f] for f in ids})
            check_score_consistency(loaded[name][1], lambda fid, n=name: f"prediction set {n!r}, frame {fid}")
        else:
            loaded[name] = (str(Path(src)), load_predictions(src, ids, strict=strict))
    result = {
        "tool": {"name": "modest-bench", "version": __version__},
        "protocol": proto.to_dict(),
        "counts": {"frames": len(ids), "gt": sum(len(v) for v in gt.values()),
                   "pred": sum(sum(len(v) for v in p.values()) for _, p in loaded.values()),
                   "gt_by_range": _gt_counts(gt, proto)},
        "methods": {},
        "curves": {},
    }
    for name, (source, pred) in loaded.items():
        split_boxes = build_split(ids, gt, pred, proto.classes)
        summary, curves = score_split(split_boxes, proto)
        result["methods"][name] = {"source": source, "has_score": split_boxes.has_score,
                                   "counts": {"pred": split_boxes.n_dt}, **summary}
        result["curves"][name] = curves
    return result
