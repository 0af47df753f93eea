"""Precision-recall curves of an evaluation result as PNG files."""

from __future__ import annotations

from pathlib import Path

from ..io_utils import atomic_path


def plot_pr_curves(result: dict, out_dir) -> list[Path]:
    """One PNG per (metric, IoU), ``pr_{bev|3d}_iou{t}.png``: a panel per range, one
    curve per method (the 41-point precision envelope against recall; points past the
    last score threshold are left out). Returns the written paths."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    curves = result["curves"]
    ranges = [f"{_n(lo)}-{_n(hi)}" for lo, hi in result["protocol"]["ranges"]]
    ious = [repr(float(t)) for t in result["protocol"]["iou"]]
    written = []
    for metric, label in (("bev", "BEV"), ("3d", "3D")):
        for iou in ious:
            fig, axes = plt.subplots(1, len(ranges), figsize=(3.2 * len(ranges), 3.2),
                                     sharey=True, squeeze=False)
            for ax, r in zip(axes[0], ranges):
                for name, c in curves.items():
                    cur = c[metric][iou][r]
                    k = len(cur["thresholds"])
                    ap = result["methods"][name].get(f"ap_{metric}_r40", {}).get(iou, {}).get(r)
                    lab = name if ap is None else f"{name} ({ap:.1f})"
                    ax.plot(cur["recall"][:k], cur["precision"][:k], marker=".", ms=3, label=lab)
                ax.set_title(f"{r} m")
                ax.set_xlim(0, 1)
                ax.set_ylim(0, 1.02)
                ax.set_xlabel("recall")
                ax.grid(alpha=0.3)
                ax.legend(fontsize=6, loc="lower left")
            axes[0][0].set_ylabel("precision")
            fig.suptitle(f"{label} IoU {iou} (legend: AP R40)")
            fig.tight_layout()
            path = out_dir / f"pr_{metric}_iou{iou}.png"
            with atomic_path(path, suffix=".png") as tmp:
                fig.savefig(tmp, dpi=100, format="png")
            plt.close(fig)
            written.append(path)
    return written


def _n(x):
    return int(x) if float(x).is_integer() else x
