"""Figures: BEV pictures of a scene, the PP-score histogram (paper Fig. 4) and AP vs
round (paper Fig. 6). Matplotlib with the Agg backend; every function writes a PNG
atomically and returns the numbers it drew, so tests can check them."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .dataset import Dataset
from .errors import ContractError
from .geometry import corners_lidar, labels_to_lidar, points_in_boxes
from .io_utils import atomic_path
from .kitti import read_labels

#: colour of each label set in BEV pictures, by common name; others cycle.
COLOURS = {"GT": "#2ca02c", "gt": "#2ca02c", "seeds": "#ff7f0e", "detections": "#d62728"}
CYCLE = ["#1f77b4", "#9467bd", "#8c564b", "#e377c2", "#17becf"]


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, out) -> Path:
    out = Path(out)
    with atomic_path(out, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight", format="png")
    _pyplot().close(fig)
    return out


def frame_pp(data: Dataset, frame_id: str):
    """PP scores of a frame, or None when they were not computed for it."""
    if not (data.root / "pp_score" / f"{frame_id}.npy").is_file():
        return None
    from .reference.pp_score import load_pp_score

    return load_pp_score(data.root, frame_id)


def plot_bev(data, frame_id: str, out, label_dirs: dict | None = None, gt: str | None = "label_2",
             pp: bool = True, xlim=(0.0, 80.0), ylim=(-40.0, 40.0), title: str | None = None,
             min_score: float = 0.3) -> dict:
    """Bird's-eye view of one frame: points (coloured by PP score when available) and
    the boxes of each label set. ``label_dirs`` maps a legend name to a label folder;
    boxes of scored sets (predictions) below ``min_score`` are left out.
    Returns {name: number of boxes drawn}."""
    data = data if isinstance(data, Dataset) else Dataset(data)
    plt = _pyplot()
    pts = data.points(frame_id)
    calib = data.calib(frame_id)
    keep = (pts[:, 0] >= xlim[0]) & (pts[:, 0] <= xlim[1]) & (pts[:, 1] >= ylim[0]) & (pts[:, 1] <= ylim[1])
    tau = frame_pp(data, frame_id) if pp else None
    fig, ax = plt.subplots(figsize=(7, 7))
    if tau is not None:
        sc = ax.scatter(pts[keep, 1], pts[keep, 0], c=tau[keep], s=1.0, cmap="viridis", vmin=0, vmax=1,
                        linewidths=0)
        fig.colorbar(sc, ax=ax, fraction=0.035, label="PP score (persistence)")
    else:
        ax.scatter(pts[keep, 1], pts[keep, 0], c="0.45", s=1.0, linewidths=0)
    sets = {}
    if gt:
        sets["GT"] = data.labels(frame_id, gt)
    for name, d in (label_dirs or {}).items():
        path = Path(d) / f"{frame_id}.txt"
        if not path.is_file():
            raise ContractError(f"frame {frame_id}: no labels in {name!r}", path)
        labels = read_labels(path)
        sets[name] = labels if labels.score is None else labels.subset(labels.score >= min_score)
    drawn = {}
    for i, (name, labels) in enumerate(sets.items()):
        colour = COLOURS.get(name, CYCLE[i % len(CYCLE)])
        boxes = labels_to_lidar(labels, calib)
        for j, c in enumerate(corners_lidar(boxes)[:, :4, :2]):
            ring = np.vstack([c, c[:1]])
            ax.plot(ring[:, 1], ring[:, 0], color=colour, lw=1.2, label=name if j == 0 else None)
            ax.plot(c[[3, 0], 1], c[[3, 0], 0], color=colour, lw=2.4)  # the front edge shows the heading
        drawn[name] = len(boxes)
    ax.set_xlim(ylim[1], ylim[0])  # LiDAR y points left: draw it leftwards
    ax.set_ylim(*xlim)
    ax.set_aspect("equal")
    ax.set_xlabel("y (m, left)")
    ax.set_ylabel("x (m, forward)")
    ax.set_title(title or f"frame {frame_id}")
    if drawn:
        ax.legend(loc="upper right", fontsize=8)
    _save(fig, out)
    return drawn


def pp_object_background(data, frame_ids, gt: str = "label_full", min_height: float = 0.3):
    """PP scores of points inside mobile-object GT boxes vs background points.
    Points within ``min_height`` of the lowest decile of the scan (the road) are left
    out of the background, as ground is trivially persistent.
    Returns (object_scores, background_scores), float32 arrays."""
    data = data if isinstance(data, Dataset) else Dataset(data)
    objs, bgs = [], []
    for fid in frame_ids:
        tau = frame_pp(data, fid)
        if tau is None:
            continue
        pts = data.points(fid)
        boxes = labels_to_lidar(data.labels(fid, gt), data.calib(fid))
        inside = points_in_boxes(pts, boxes).any(1) if len(boxes) else np.zeros(len(pts), bool)
        ground = pts[:, 2] < np.percentile(pts[:, 2], 10) + min_height
        objs.append(tau[inside])
        bgs.append(tau[~inside & ~ground])
    cat = lambda xs: np.concatenate(xs).astype(np.float32) if xs else np.zeros(0, np.float32)  # noqa: E731
    return cat(objs), cat(bgs)


def plot_pp_histogram(data, frame_ids, out, gt: str = "label_full") -> dict:
    """The paper's Fig. 4: histogram of PP scores, mobile-object points vs background."""
    obj, bg = pp_object_background(data, frame_ids, gt)
    if not len(obj) and not len(bg):
        raise ContractError("no PP scores found: run `modest-bench pp-score` first",
                            (data.root if isinstance(data, Dataset) else Path(data)) / "pp_score")
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 3.5))
    bins = np.linspace(0, 1, 21)
    for vals, name, colour in ((bg, "background", "#1f77b4"), (obj, "mobile objects", "#d62728")):
        if len(vals):
            ax.hist(vals, bins=bins, density=True, alpha=0.55, color=colour,
                    label=f"{name} (n={len(vals)}, mean {vals.mean():.2f})")
    ax.set_xlabel("PP score")
    ax.set_ylabel("density")
    ax.legend(fontsize=8)
    _save(fig, out)
    return {"object_mean": float(obj.mean()) if len(obj) else float("nan"),
            "background_mean": float(bg.mean()) if len(bg) else float("nan"),
            "object_points": int(len(obj)), "background_points": int(len(bg))}


def plot_ap_vs_round(curves: dict, out, reference: dict | None = None,
                     ylabel: str = "AP BEV @ IoU 0.25, 0-80 m") -> Path:
    """The paper's Fig. 6. ``curves``: name -> list of AP per round (R0, R1, ...);
    ``reference``: name -> constant AP drawn as a dashed line (e.g. supervised)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for name, ys in curves.items():
        ax.plot(range(len(ys)), ys, marker="o", label=name)
    for name, y in (reference or {}).items():
        ax.axhline(y, ls="--", color="0.3", lw=1)
        ax.text(0, y, f" {name}", va="bottom", fontsize=8)
    ax.set_xlabel("round")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    if curves:
        ax.legend(fontsize=8)
    return _save(fig, out)
