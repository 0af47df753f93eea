"""Oracle label sets: which part of a round's labels keeps its detector below the
supervised one.

Each set swaps one part of a round's training labels for the ground truth, so training on
it (``bench/quality.py --mode oracles``) measures what that part costs:

``gt``
    the GT of the round's frames as it is: the supervised detector on the same frames;
``gt_view``
    the GT of the round's frames through the rounds' view rule, NMS and small-height prior,
    without the PP filter: the supervised detector under the label filters' geometry;
``gt_pp``
    the same with the PP filter: the labels a perfect detector would hand on (the parked
    cars that stay put over the traversals are gone);
``labels_true``
    the round's labels that lie on a GT object (BEV IoU >= ``iou`` with any GT box): its
    recall and box quality with none of its false labels;
``gt_pp_false``
    ``gt_pp`` plus the round's labels that lie on no GT object: the false labels at a
    perfect detector's recall.

The GT sets take no score floor, quota or length prior: GT has no scores and exact lengths.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from .dataset import Dataset
from .errors import ContractError
from .io_utils import atomic_dir, write_text
from .iou import bev_iou_camera
from .kitti import read_labels
from .rounds import RoundDir, label_source_from_config

SETS = ("gt", "gt_view", "gt_pp", "labels_true", "gt_pp_false")


def split_by_gt(labels_dir, gt_dir, frames, iou: float = 0.25) -> dict:
    """``{frame: (true_lines, false_lines)}``: each label line of ``labels_dir`` is true when
    its BEV IoU with some box of the frame's GT (``gt_dir/ID.txt``, DontCare left out) is
    at least ``iou``. Not one-to-one: two labels on one object are both true, so this
    counts boxes on objects, not the evaluator's matched precision."""
    out = {}
    for f in frames:
        path = Path(labels_dir) / f"{f}.txt"
        lines = [ln for ln in path.read_text().splitlines() if ln.strip()]
        lab = read_labels(path)
        if len(lab) != len(lines):
            raise ContractError(f"{len(lines)} lines but {len(lab)} labels", path)
        gt = read_labels(Path(gt_dir) / f"{f}.txt")
        gt = gt.subset(np.asarray(gt.type) != "DontCare")
        if len(lab) and len(gt):
            on = bev_iou_camera(lab.boxes_camera(), gt.boxes_camera()).max(axis=1) >= iou
        else:
            on = np.zeros(len(lab), bool)
        out[f] = ([ln for ln, t in zip(lines, on) if t], [ln for ln, t in zip(lines, on) if not t])
    return out


def _strip_score(line: str) -> str:
    # the GT sets have no score column, and a label file does not mix lines with and without one
    return " ".join(line.split()[:15])


def write_oracle_sets(work, r: int, out, iou: float = 0.25, workers: int | None = None,
                      progress: bool = False) -> dict:
    """Write the sets of :data:`SETS` for round ``r`` of the self-training workspace
    ``work`` (its ``round_XX/labels`` and the filters of its ``selftrain.json``) into
    ``out/NAME/``, one ``ID.txt`` per frame of those labels. Returns ``{name: path}``."""
    from .reference.pseudo_labels import filter_pseudo_labels

    work, out = Path(work), Path(out)
    labels = RoundDir(work, r).labels
    frames = sorted(p.stem for p in labels.glob("*.txt"))
    if not frames:
        raise ContractError(f"round {r} has no labels", labels)
    cfg = json.loads((work / "selftrain.json").read_text())
    source = label_source_from_config(cfg["label_source"])
    data = work / "data"
    gt_dir = data / "training" / "label_2"
    paths = {name: out / name for name in SETS}
    with atomic_dir(out, overwrite=True, kind="oracle label sets") as tmp:
        gt = tmp / "gt"
        gt.mkdir()
        # the filter takes every frame of the split; R0's labels may cover fewer of them
        split_ids = Dataset(data).split("train")
        for f in split_ids:
            shutil.copyfile(gt_dir / f"{f}.txt", gt / f"{f}.txt")
        for name, use_pp in (("gt_view", False), ("gt_pp", True)):
            filter_pseudo_labels(data, gt, tmp / name, split="train", use_pp=use_pp,
                                 percentile=source.percentile, gamma=source.gamma, nms_iou=source.nms_iou,
                                 fov=source.fov, fov_rule=source.fov_rule,
                                 min_height_small=source.min_height_small, workers=workers,
                                 progress=progress)
        for f in set(split_ids) - set(frames):
            for name in ("gt", "gt_view", "gt_pp"):
                (tmp / name / f"{f}.txt").unlink()
        split = split_by_gt(labels, gt_dir, frames, iou)
        for name in ("labels_true", "gt_pp_false"):
            (tmp / name).mkdir()
        for f, (true, false) in split.items():
            write_text(tmp / "labels_true" / f"{f}.txt", "".join(ln + "\n" for ln in true))
            pp = [ln for ln in (tmp / "gt_pp" / f"{f}.txt").read_text().splitlines() if ln.strip()]
            write_text(tmp / "gt_pp_false" / f"{f}.txt",
                       "".join(ln + "\n" for ln in pp + [_strip_score(x) for x in false]))
    return paths
