"""Box errors of label sets and detections against GT, by range: what AP and label
precision / recall cannot show, namely why a box that finds its object at IoU 0.25 misses
it at 0.5, and whether the labels' sizes and heights drift from round to round.

Both measures pair a box with a GT box of its frame; ranges are the GT box's camera z
(the evaluator's hard mode bins), GT is ``label_2`` of the mobile classes.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .dataset import Dataset
from .iou import bev_iou_camera
from .kitti import read_labels

RANGES = ((0, 30), (30, 50), (50, 80))


def _frame_pairs(data, folder, frames):
    """Yield ``(gt camera boxes (G, 7), boxes (P, 7))`` of every frame with both."""
    ds = Dataset(data)
    for fid in frames:
        gt = ds.labels(fid)
        path = Path(folder) / f"{fid}.txt"
        if not len(gt) or not path.is_file():
            continue
        lab = read_labels(path)
        lab = lab.subset(lab.type != "DontCare")
        if len(lab):
            yield gt.boxes_camera(), lab.boxes_camera()


def label_box_errors(data, labels: dict, frames, ranges=RANGES, max_dist: float = 1.0) -> dict:
    """Mean signed errors of label boxes against GT:
    ``{name: {"lo-hi": {"bottom", "height", "length", "width", "n"}}}`` (m).

    Each label box is paired with the nearest GT box of its frame whose BEV centre lies
    within ``max_dist`` m (camera x, z). ``bottom`` positive: it floats above the GT
    bottom; ``height`` / ``length`` / ``width`` negative: too short / narrow. A length that
    falls from round to round is what takes IoU 0.5 matches away while IoU 0.25 holds.
    """
    out = {}
    for name, d in labels.items():
        errs = []
        for gt, lab in _frame_pairs(data, d, frames):
            dist = np.hypot(gt[None, :, 0] - lab[:, None, 0], gt[None, :, 2] - lab[:, None, 2])
            j = np.argmin(dist, axis=1)
            ok = dist[np.arange(len(lab)), j] < max_dist
            g, b = gt[j[ok]], lab[ok]
            # camera y points down: a positive bottom error is a box above the GT's bottom
            errs.append(np.column_stack([g[:, 2], g[:, 1] - b[:, 1], b[:, 4] - g[:, 4], b[:, 3] - g[:, 3],
                                         b[:, 5] - g[:, 5]]))
        e = np.concatenate(errs) if errs else np.zeros((0, 5))
        out[name] = {}
        for lo, hi in ranges:
            m = (e[:, 0] >= lo) & (e[:, 0] < hi)
            cell = {k: (float(e[m, c].mean()) if m.any() else None)
                    for c, k in enumerate(("bottom", "height", "length", "width"), start=1)}
            out[name][f"{lo}-{hi}"] = {**cell, "n": int(m.sum())}
    return out


def _range_table(results: dict, first: str, cell) -> str:
    """Markdown: one row a name of ``results``, one column a range, ``cell(c)`` in each
    (``-`` where a range holds nothing)."""
    ranges = list(next(iter(results.values())))
    lines = [f"| {first} | " + " | ".join(f"{r} m" for r in ranges) + " |", "|---|" + "---|" * len(ranges)]
    for name, by in results.items():
        lines.append(f"| {name} | " + " | ".join("-" if c["n"] == 0 else cell(c) for c in by.values()) + " |")
    return "\n".join(lines) + "\n"


def label_box_table(errors: dict, fields=("bottom", "height")) -> str:
    """Markdown: one row a label set, one column a range, ``a / b (n)`` of ``fields``."""
    return _range_table(errors, "labels", lambda c: " / ".join(f"{c[f]:+.2f}" for f in fields) + f" ({c['n']})")


def iou_shortfall(data, preds: dict, frames, ranges=RANGES, low: float = 0.25, high: float = 0.5) -> dict:
    """Why detections that find an object at BEV IoU ``low`` miss it at ``high``:
    ``{name: {"lo-hi": {"n", "reach", "size", "yaw", "centre"}}}``.

    For every GT box whose best-overlapping box (any score) reaches ``low``: ``reach`` is
    the percentage of them whose best box also reaches ``high``; ``size``, ``yaw`` and
    ``centre`` the same percentage once that box takes the GT's length and width, its yaw,
    or its BEV centre (the other errors kept). The error whose removal gains most is the
    one that costs the IoU-``high`` AP.
    """
    out = {}
    for name, d in preds.items():
        rows = []
        for gt, box in _frame_pairs(data, d, frames):
            iou = bev_iou_camera(gt, box)
            j = np.argmax(iou, axis=1)
            best = iou[np.arange(len(gt)), j]
            for g in np.flatnonzero(best >= low):
                b = box[j[g]]
                size, yaw, centre = b.copy(), b.copy(), b.copy()
                size[[3, 5]] = gt[g, [3, 5]]
                yaw[6] = gt[g, 6]
                centre[[0, 2]] = gt[g, [0, 2]]
                fixed = bev_iou_camera(gt[g:g + 1], np.stack([size, yaw, centre]))[0]
                rows.append((gt[g, 2], best[g] >= high, *(fixed >= high)))
        a = np.array(rows, np.float64).reshape(-1, 5)
        out[name] = {}
        for lo, hi in ranges:
            m = (a[:, 0] >= lo) & (a[:, 0] < hi)
            cell = {k: (100.0 * float(a[m, c].mean()) if m.any() else None)
                    for c, k in enumerate(("reach", "size", "yaw", "centre"), start=1)}
            out[name][f"{lo}-{hi}"] = {"n": int(m.sum()), **cell}
    return out


def iou_shortfall_table(shortfall: dict) -> str:
    """Markdown: one row a detector, one column a range, ``reach / size / yaw / centre (n)``."""
    return _range_table(shortfall, "method", lambda c: f"{c['reach']:.0f} / {c['size']:.0f} / {c['yaw']:.0f} / "
                                                       f"{c['centre']:.0f} ({c['n']})")
