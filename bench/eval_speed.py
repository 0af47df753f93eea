"""Evaluator speed: the full MODEST protocol on a Lyft-test-sized split, against a plain
shapely-IoU implementation of the same protocol (tests/test_eval_slow.py).

    python bench/eval_speed.py [--frames 5000] [--baseline-frames 100] [--seed 0]

Workload: FRAMES frames with ~20 GT (Car/Truck/Pedestrian/Cyclist at 0-85 m) and ~30
detections (noisy copies of 3/4 of the GT, near-duplicates, false positives; scores
with ties). Protocol: BEV + 3D, IoU 0.25 and 0.5, 4 ranges, R40 + R11, max recall per
class, label quality. The fast path is timed whole (IoU matrices + all metrics; a
warm-up call on a few frames compiles or loads the numba kernels first). The baseline
runs on the first BASELINE_FRAMES frames and is extrapolated linearly (its cost is
per frame and per score threshold, and the thresholds are capped at 41); the fast path
is also run on that subset and the two results must agree to 0.01 AP.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from modest_bench.evaluation.protocol import get_protocol  # noqa: E402
from modest_bench.evaluation.scoring import build_split, score_split  # noqa: E402
from modest_bench.kitti import Labels  # noqa: E402
from test_eval_slow import assert_close, slow_evaluate  # noqa: E402

DIMS_HWL = {"Car": (1.6, 1.9, 4.5), "Truck": (3.0, 2.5, 8.0), "Pedestrian": (1.75, 0.7, 0.7),
            "Cyclist": (1.7, 0.7, 1.8)}


def make_split(n_frames: int, seed: int):
    rng = np.random.default_rng(seed)
    classes = list(DIMS_HWL)
    gt, pred, frames = {}, {}, []
    for i in range(n_frames):
        fid = f"{i:06d}"
        frames.append(fid)
        ng = int(rng.integers(14, 27))
        types = rng.choice(classes, ng, p=[0.6, 0.15, 0.15, 0.1])
        dims = np.array([DIMS_HWL[t] for t in types]) * rng.uniform(0.85, 1.15, (ng, 3))
        loc = np.column_stack([rng.uniform(-25, 25, ng), rng.uniform(1.4, 2.0, ng), rng.uniform(2, 85, ng)])
        ry = rng.uniform(-np.pi, np.pi, ng)
        gt[fid] = Labels.from_boxes(loc, dims, ry, type=list(types))
        hit = rng.random(ng) < 0.75
        k = int(hit.sum())
        noise = 0.05 + loc[hit, 2:3] / 200.0  # worse localisation far away
        pl = loc[hit] + rng.normal(0, 1, (k, 3)) * noise
        pd = dims[hit] * rng.uniform(0.8, 1.2, (k, 3))
        pr = ry[hit] + rng.normal(0, 0.15, k)
        nd = k // 4
        nf = max(0, 30 - k - nd)
        fl = np.column_stack([rng.uniform(-25, 25, nf), rng.uniform(1.4, 2.0, nf), rng.uniform(2, 85, nf)])
        fd = np.tile(DIMS_HWL["Car"], (nf, 1)) * rng.uniform(0.7, 1.3, (nf, 3))
        locs = np.vstack([pl, pl[:nd] + rng.normal(0, 0.5, (nd, 3)), fl])
        dims_all = np.vstack([pd, pd[:nd], fd])
        rys = np.concatenate([pr, pr[:nd] + 0.3, rng.uniform(-np.pi, np.pi, nf)])
        score = np.concatenate([rng.uniform(0.4, 1.0, k), rng.uniform(0.1, 0.6, nd), rng.uniform(0, 0.7, nf)])
        pred[fid] = Labels.from_boxes(locs, dims_all, rys, score=np.round(score, 3))
    return gt, pred, frames


def fast(gt, pred, frames, proto):
    return score_split(build_split(frames, gt, pred, proto.classes), proto)[0]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=5000)
    ap.add_argument("--baseline-frames", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    proto = get_protocol("modest-lyft")

    gt, pred, frames = make_split(args.frames, args.seed)
    n_gt = sum(len(v) for v in gt.values())
    n_dt = sum(len(v) for v in pred.values())
    fast(gt, pred, frames[:3], proto)  # compile / load the numba cache

    t0, c0 = time.perf_counter(), time.process_time()
    split = build_split(frames, gt, pred, proto.classes)
    t_iou = time.perf_counter() - t0
    result, _ = score_split(split, proto)
    t_fast, c_fast = time.perf_counter() - t0, time.process_time() - c0

    sub = frames[:args.baseline_frames]
    t0, c0 = time.perf_counter(), time.process_time()
    slow = slow_evaluate(gt, pred, sub, proto)
    t_slow_sub, c_slow_sub = time.perf_counter() - t0, time.process_time() - c0
    t_slow = t_slow_sub * len(frames) / len(sub)
    t0 = time.perf_counter()
    fast_sub = fast(gt, pred, sub, proto)
    t_fast_sub = time.perf_counter() - t0
    assert_close(fast_sub, slow, tol=0.01, path="subset")

    print(f"workload: {len(frames)} frames, {n_gt} GT ({n_gt / len(frames):.1f}/frame), "
          f"{n_dt} detections ({n_dt / len(frames):.1f}/frame)")
    print("protocol: BEV+3D x IoU 0.25/0.5 x 4 ranges, R40+R11, max recall, label quality\n")
    print("| implementation | frames run | time (s) | time for all frames (s) | speed-up |")
    print("|---|---:|---:|---:|---:|")
    print(f"| shapely + Python loops (baseline) | {len(sub)} | {t_slow_sub:.2f} | {t_slow:.1f} (extrapolated) | 1.0x |")
    print(f"| modest-bench, same subset | {len(sub)} | {t_fast_sub:.3f} | - | {t_slow_sub / t_fast_sub:.0f}x |")
    print(f"| modest-bench (IoU {t_iou:.2f} s + metrics) | {len(frames)} | {t_fast:.2f} | {t_fast:.2f} | "
          f"{t_slow / t_fast:.0f}x |")
    print(f"\nCPU time (robust to other load on the machine): fast {c_fast:.2f} s for all frames, "
          f"baseline {c_slow_sub * len(frames) / len(sub):.1f} s extrapolated "
          f"({c_slow_sub * len(frames) / len(sub) / c_fast:.0f}x)")
    print(f"agreement on the subset: every AP / recall / precision within 0.01 (checked)")
    ap = result["ap_bev_r40"]["0.25"]
    print("full split AP_BEV R40 @0.25: " + ", ".join(f"{k} {v:.2f}" for k, v in ap.items()))
    ok = t_fast < 10 and t_slow / t_fast >= 20
    print(f"target (< 10 s, >= 20x): {'met' if ok else 'NOT met'}")


if __name__ == "__main__":
    main()
