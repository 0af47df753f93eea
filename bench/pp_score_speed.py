"""PP score speed: our fast path vs the peer's method on Lyft-sized frames.

    python bench/pp_score_speed.py [--frames 6] [--traversals 5] [--scans 36] [--keep DIR]

Writes a converted-dataset folder of ray-cast scans (64 beams, about +2 to -24.8 deg,
~100k points a scan, 10 Hz spin at 0.2 deg: a road with ground, facades, parked cars,
poles and per-traversal traffic), one origin sequence and T other traversals with
`--scans` scans each (one every 2 m over [0, 70] m). Then scores the whole split twice,
single process each:

* peer: for each origin frame, every traversal aggregated into the origin's LiDAR
  frame and one scipy cKDTree built per traversal, ``query_ball_point(...,
  return_length=True)`` (our ``fast=False`` reference path does exactly this);
* ours: world-frame column grids shared by consecutive origin frames (``fast=True``),
  once in one process (like for like with the peer's single loop), and once with
  ``--workers`` processes (default: every core, as ``modest-bench pp-score`` runs).

Prints timings, the ratios and the largest score difference (must be <= 1e-6).
"""

from __future__ import annotations

import argparse
import math
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from numba import njit

from modest_bench.dataset import Dataset
from modest_bench.executors import default_workers
from modest_bench.io_utils import write_json, write_jsonl
from modest_bench.kitti import write_pose, write_velodyne
from modest_bench.reference.aggregate import RadiusIndex, Scan, query_order, read_scan
from modest_bench.reference.pp_score import compute_pp_scores, load_pp_score, pp_score_from_counts

SENSOR_HEIGHT = 1.8
MAX_RANGE = 100.0


def beams(n_beams=64, az_step_deg=0.2):
    """Unit ray directions (R, 3) of a spinning 64-beam LiDAR, sensor frame."""
    elev = np.radians(np.linspace(2.0, -24.8, n_beams))
    az = np.radians(np.arange(0.0, 360.0, az_step_deg))
    e, a = np.meshgrid(elev, az, indexing="ij")
    return np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], -1).reshape(-1, 3)


def static_boxes(rng, length=320.0):
    """Axis-aligned boxes (K, 6) lo/hi: parked cars along both kerbs, poles."""
    boxes = []
    for side in (-1, 1):
        x = -110.0
        while x < length - 120:
            x += rng.uniform(6, 14)
            y = side * rng.uniform(5.5, 6.5)
            boxes.append([x, y - 0.95, 0.0, x + 4.6, y + 0.95, 1.7])
    for x in np.arange(-110, length - 120, 25.0):
        for side in (-1, 1):
            boxes.append([x, side * 9.0 - 0.15, 0.0, x + 0.3, side * 9.0 + 0.15, 6.0])
    return np.array(boxes)


@njit(cache=True)
def _slab_kernel(o, dirs, boxes, t):
    """Nearest hit of each ray with axis-aligned boxes (slab test), into t."""
    for i in range(dirs.shape[0]):
        best = t[i]
        for k in range(boxes.shape[0]):
            tn = -np.inf
            tf = np.inf
            for a in range(3):
                d = dirs[i, a]
                if abs(d) < 1e-12:
                    if o[a] < boxes[k, a] or o[a] > boxes[k, a + 3]:
                        tn = np.inf
                    continue
                t1 = (boxes[k, a] - o[a]) / d
                t2 = (boxes[k, a + 3] - o[a]) / d
                tn = max(tn, min(t1, t2))
                tf = min(tf, max(t1, t2))
            if tn > 0 and tf >= tn and tn < best:
                best = tn
        t[i] = best


def cast(origin, dirs, boxes, rng):
    """Ray-cast one scan in world coordinates; returns hit points (N, 3) in world."""
    o = np.asarray(origin, float)
    t = np.full(len(dirs), np.inf)
    down = dirs[:, 2] < -1e-6
    t[down] = -o[2] / dirs[down, 2]  # ground z = 0
    for wall in (-15.0, 15.0):  # facades, 12 m high
        with np.errstate(divide="ignore", invalid="ignore"):
            tw = (wall - o[1]) / dirs[:, 1]
        z = o[2] + tw * dirs[:, 2]
        ok = (tw > 0) & (z >= 0) & (z <= 12.0)
        t = np.where(ok & (tw < t), tw, t)
    near = boxes[(np.abs(boxes[:, 0] - o[0]) < MAX_RANGE + 5)]
    _slab_kernel(o, np.ascontiguousarray(dirs), np.ascontiguousarray(near), t)
    ok = np.isfinite(t) & (t < MAX_RANGE)
    r = t[ok] + rng.normal(0, 0.02, ok.sum())  # ~2 cm range noise
    return o + dirs[ok] * r[:, None]


def make_dataset(root: Path, n_frames: int, n_trav: int, n_scans: int, seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    dirs = beams()
    static = static_boxes(rng)
    frames, trav_scans, origin_ids, next_id = [], {}, [], 0

    def write_scan(seq, k, x, y, movers):
        nonlocal next_id
        fid = f"{next_id:06d}"
        next_id += 1
        pose = np.eye(4)
        yaw = rng.normal(0, 0.005)
        c, s = math.cos(yaw), math.sin(yaw)
        pose[:2, :2] = [[c, -s], [s, c]]
        pose[:3, 3] = [x, y, SENSOR_HEIGHT]
        world = cast(pose[:3, 3], dirs @ pose[:3, :3].T, np.concatenate([static, movers]), rng)
        local = (world - pose[:3, 3]) @ pose[:3, :3]
        pts = np.column_stack([local, rng.uniform(0, 1, len(local))]).astype(np.float32)
        write_velodyne(root / "training" / "velodyne" / f"{fid}.bin", pts)
        write_pose(root / "training" / "pose" / f"{fid}.txt", pose)
        frames.append({"id": fid, "sequence": seq, "timestamp": float(k), "tokens": {}, "xy": [x, y],
                       "yaw": yaw, "split": "train", "image_size": [1224, 1024], "keyframe": True})
        return fid

    def traffic(rng, x0, k):
        cars = []
        for lane in (-1.8, 1.8):
            for j in range(3):
                x = x0 + rng.uniform(-60, 100) + (1 if lane > 0 else -1) * 2.0 * k
                cars.append([x, lane - 0.95, 0.0, x + 4.6, lane + 0.95, 1.6])
        return np.array(cars)

    origin_traffic = traffic(rng, 0.0, 0)
    for k in range(n_frames):
        origin_ids.append(write_scan("s0", k, 2.0 * k, -1.8, origin_traffic + [2.0 * k, 0, 0, 2.0 * k, 0, 0]))
    for t in range(1, n_trav + 1):
        seq, lat, shift = f"s{t}", -1.8 + rng.uniform(-0.8, 0.8), rng.uniform(-1, 1)
        cars = traffic(rng, 0.0, 0)
        xs = shift + 2.0 * np.arange(n_frames + n_scans)
        trav_scans[seq] = [(write_scan(seq, k, float(x), lat, cars + [2.0 * k, 0, 0, 2.0 * k, 0, 0]), x)
                           for k, x in enumerate(xs)]
    rows = []
    for k, fid in enumerate(origin_ids):
        x0 = 2.0 * k
        travs = []
        for seq, scans in trav_scans.items():
            chosen = [f for f, x in scans if x >= x0 - 1.0][:n_scans]
            travs.append({"sequence": seq, "frames": chosen})
        rows.append({"frame": fid, "traversals": travs})
    write_jsonl(root / "frames.jsonl", frames)
    write_jsonl(root / "traversals.jsonl", rows)
    (root / "ImageSets").mkdir(parents=True, exist_ok=True)
    (root / "ImageSets" / "train.txt").write_text("".join(f + "\n" for f in origin_ids))
    write_json(root / "meta.json", {"source": "bench/pp_score_speed.py", "window": [0.0, 70.0]})
    return root


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=6, help="origin frames (the split)")
    ap.add_argument("--traversals", type=int, default=5)
    ap.add_argument("--scans", type=int, default=36, help="scans a traversal")
    ap.add_argument("--keep", default=None, help="write the dataset here and keep it")
    ap.add_argument("--workers", type=int, default=None, help="processes of the second run of ours (all cores)")
    args = ap.parse_args(argv)
    tmp = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="pp_bench_"))
    try:
        t0 = time.perf_counter()
        if not (tmp / "meta.json").is_file():
            make_dataset(tmp, args.frames, args.traversals, args.scans)
        n_pts = np.mean([p.stat().st_size / 16 for p in (tmp / "training" / "velodyne").glob("*.bin")])
        print(f"dataset: {args.frames} origin frames, T={args.traversals}, {args.scans} scans a traversal, "
              f"{n_pts:,.0f} points a scan (built in {time.perf_counter() - t0:.0f} s)", file=sys.stderr)
        ids = (tmp / "ImageSets" / "train.txt").read_text().split()
        # load every compiled kernel outside the timing (the peer has none to load): one
        # scan of the split, read and indexed as the run does, on a few of its points
        scan = read_scan(Dataset(tmp), ids[0])
        scan = Scan(scan.points[:100], scan.pose, scan.lo, scan.hi)
        q = scan.world()
        index = RadiusIndex.from_scans([scan, scan], 0.3, near=[q])
        index.count(q, np.array([True, False]), query_order(q, 0.3))
        pp_score_from_counts(np.ones((1, 2), np.int64))
        t = time.perf_counter()
        compute_pp_scores(tmp, workers=1, fast=True, overwrite=True, progress=False)
        ours = time.perf_counter() - t
        fast_scores = {f: load_pp_score(tmp, f) for f in ids}
        workers = args.workers or default_workers()
        t = time.perf_counter()
        compute_pp_scores(tmp, workers=workers, fast=True, overwrite=True, progress=False)
        ours_par = time.perf_counter() - t
        diff_par = max(float(np.abs(load_pp_score(tmp, f) - fast_scores[f]).max()) for f in ids)
        t = time.perf_counter()
        compute_pp_scores(tmp, workers=1, fast=False, overwrite=True, progress=False)
        peer = time.perf_counter() - t
        diff = max(diff_par, max(float(np.abs(load_pp_score(tmp, f) - fast_scores[f]).max()) for f in ids))
        mean_tau = float(np.mean(np.concatenate(list(fast_scores.values()))))
        n = len(ids)
        print("| method | total s | s / frame | speed-up |")
        print("|---|---|---|---|")
        print(f"| peer: cKDTree per traversal per frame | {peer:.1f} | {peer / n:.2f} | 1.0x |")
        print(f"| ours: shared world column grids (numba), 1 process | {ours:.1f} | {ours / n:.2f} | "
              f"{peer / ours:.1f}x |")
        print(f"| ours: the same, {workers} processes | {ours_par:.1f} | {ours_par / n:.2f} | {peer / ours_par:.1f}x |")
        print(f"\nmax |score difference| = {diff:.2e} (mean PP score {mean_tau:.3f}); "
              f"{'SAME SCORES' if diff <= 1e-6 else 'SCORES DIFFER'}")
        return 0 if diff <= 1e-6 else 1
    finally:
        if not args.keep:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
