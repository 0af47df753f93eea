"""Supervised quality of the built-in ``bev`` detector: is it an upper bound for MODEST?

Usage::

    python bench/supervised_quality.py --demo modest-demo [-o cell=0.4 ...] [--out DIR]

Trains ``bev`` (default options, or ``-o KEY=VALUE``) on the GT labels of the frames the
demo's seeds cover (``DEMO/seeds/gt``, the supervised row's training set), predicts the
test split and prints AP_BEV / AP_3D (R40) by range at IoU 0.25 and 0.5, with every
MODEST row of the demo evaluated in the same call beside it, the per-class max recall and
the training time. A row of MODEST that beats the supervised detector in some range is
listed at the end (exit code 1), so the bench says whether the upper bound is one.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

from modest_bench.cli.train import parse_detector_options
from modest_bench.detectors.base import get_detector
from modest_bench.evaluation import evaluate
from modest_bench.report import ap_table, max_recall_table


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--demo", required=True, type=Path, help="A demo folder (modest-bench demo --out).")
    ap.add_argument("-o", "--option", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--out", type=Path, default=None, help="Keep the model and predictions here.")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    data = a.demo / "work" / "modest" / "data"  # DATA with train cut to the seeded frames
    if not data.is_dir():
        print(f"{data}: no seeded data view; run `modest-bench demo --out {a.demo}` first", file=sys.stderr)
        return 2
    out = a.out or Path(tempfile.mkdtemp(prefix="bev_supervised_"))
    try:
        det = get_detector("bev", progress=False, **parse_detector_options(a.option))
        t = time.perf_counter()
        ckpt = det.train(data, "train", a.demo / "seeds" / "gt", out / "model", seed=a.seed)
        train_s = time.perf_counter() - t
        t = time.perf_counter()
        det.predict(data, "test", ckpt, out / "pred_test")
        pred_s = time.perf_counter() - t
        rows = {}
        for d in sorted((a.demo / "work").glob("*/round_*/pred_test")):
            variant, rnd = d.parent.parent.name, int(d.parent.name.split("_")[-1])
            if variant in ("modest", "modest-pp"):
                rows[f"{variant.upper()} (R{rnd})"] = str(d)
        rows["Supervised (this run)"] = str(out / "pred_test")
        res = evaluate(rows, data=str(data), split="test")
    finally:
        if a.out is None:
            shutil.rmtree(out, ignore_errors=True)
    print(f"bev, options {parse_detector_options(a.option) or 'default'}: train {train_s:.0f} s, predict {pred_s:.0f} s")
    for iou in ("0.25", "0.5"):
        print(f"\nAP_BEV / AP_3D (R40) at IoU {iou}\n")
        print(ap_table(res, iou))
    print("Max recall per class (BEV IoU 0.25, 0-80 m)\n")
    print(max_recall_table(res))
    sup = res["methods"]["Supervised (this run)"]
    beaten = [f"{name} {metric} @ {iou} {rng}: {m[metric][iou][rng]:.1f} >= {sup[metric][iou][rng]:.1f}"
              for name, m in res["methods"].items() if name != "Supervised (this run)"
              for metric in ("ap_bev_r40", "ap_3d_r40") for iou in ("0.25", "0.5") for rng in sup[metric][iou]
              if m[metric][iou][rng] is not None and sup[metric][iou][rng] is not None
              and m[metric][iou][rng] >= sup[metric][iou][rng]]
    print("supervised above every MODEST row:", "yes" if not beaten else "NO")
    for line in beaten:
        print("  ", line)
    return 0 if not beaten else 1


if __name__ == "__main__":
    sys.exit(main())
