"""Seeds per frame: our numba pipeline vs the peer-style baseline, on the same frames.

Baseline (what the peer code does, with our parameters): scikit-learn
``kneighbors_graph`` mutual K-NN (sparse ``multiply`` with its transpose and with the
radius graph), ``sklearn.cluster.DBSCAN(metric="precomputed")``, and L-shape fitting as
a Python loop over clusters and headings (our NumPy reference). Ours:
:func:`modest_bench.reference.seeds.seeds_for_frame` (cKDTree + numba mutual graph,
numba DBSCAN, numba L-shape). Both share the ground plane, filters and NMS, and the
script checks that they return the same boxes (1e-5).

Frames (``--frames``):

* ``kitti``: the real 64-beam HDL-64E scans of ``../shared/realdata/kitti`` (113k-127k
  points), and a 40-beam Lyft-like version of each (24 of the 64 rings dropped, the
  Lyft roof sensor has 40). PP scores are made up, since these scans have no
  traversals: low (U[0, 0.15]) inside labelled objects, N(0.85, 0.05) elsewhere.

* ``--data DATA``: the frames of a converted dataset that have PP scores (e.g. the
  embedded synthetic Lyft world: ``modest-bench synth --preset tiny --format lyft``,
  ``convert``, ``pp-score``), with their real PP scores.

Usage: ``python bench/seeds_speed.py [--data DATA] [--limit N] [--repeat 2] [--variant modest]``. Prints a
Markdown table; timings are wall-clock seconds a frame, single process.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
REALDATA = ROOT.parent / "shared" / "realdata"


def baseline_seeds(points, tau, calib, image_size, params):
    """The peer-style pipeline: sklearn graph + sklearn DBSCAN + Python-loop box fitting."""
    import scipy.sparse as sp
    from sklearn.cluster import DBSCAN
    from sklearn.neighbors import kneighbors_graph, radius_neighbors_graph

    from modest_bench.reference import filters
    from modest_bench.reference.seeds import boxes_from_clusters, ground_and_clustered

    p = params
    pts = np.asarray(points, np.float64)[:, :3]
    plane, h, above = ground_and_clustered(pts, p, fast=False)
    obj, obj_h = pts[above], h[above]
    obj_tau = np.asarray(tau, np.float64)[above] if tau is not None else None
    knn = kneighbors_graph(obj, n_neighbors=p.knn)
    g = knn.multiply(knn.T).multiply(radius_neighbors_graph(obj, radius=p.graph_radius)).tocsr()
    g.eliminate_zeros()  # structural: the 0/1 products, before the weights go in
    g.sort_indices()
    rows = np.repeat(np.arange(g.shape[0]), np.diff(g.indptr))
    if p.weight == "pp":
        w = np.abs(obj_tau[rows] - obj_tau[g.indices])
    else:
        d = obj[rows] - obj[g.indices]
        w = np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2])
    g = sp.csr_matrix((w, g.indices, g.indptr), shape=g.shape)
    labels = DBSCAN(eps=p.eps, min_samples=p.min_samples, metric="precomputed").fit(g).labels_
    # from here on the same steps as ours, with the Python-loop box fitting
    boxes, _ = boxes_from_clusters(obj, obj_h, obj_tau, labels, plane, p, fast=False, scan=pts)
    if p.fov and len(boxes):
        boxes = boxes[filters.fov_mask(boxes, calib, image_size)]
    return boxes


def drop_rings(points, keep_beams=40, beams=64):
    """A sparser scan: bin points by elevation into ``beams`` rings of equal count and keep
    ``keep_beams`` of them, evenly spread."""
    elev = np.arctan2(points[:, 2], np.hypot(points[:, 0], points[:, 1]))
    order = np.argsort(elev, kind="stable")
    ring = np.empty(len(points), np.int64)
    ring[order] = np.arange(len(points)) * beams // len(points)
    kept = np.unique(np.round(np.linspace(0, beams - 1, keep_beams)).astype(int))
    return np.isin(ring, kept)


def kitti_frames():
    from modest_bench.geometry import labels_to_lidar, points_in_boxes
    from modest_bench.kitti import GT_CLASSES, read_calib, read_labels, read_velodyne

    root = REALDATA / "kitti" / "training"
    if not root.is_dir():
        sys.exit(f"{root} is absent: these frames need ../shared/realdata")
    frames = []
    for vel in sorted((root / "velodyne").glob("*.bin")):
        fid = vel.stem
        pts = read_velodyne(vel)
        calib = read_calib(root / "calib" / f"{fid}.txt")
        labels = read_labels(root / "label_2" / f"{fid}.txt", types=set(GT_CLASSES))
        rng = np.random.default_rng(int(fid))
        tau = np.clip(rng.normal(0.85, 0.05, len(pts)), 0, 1)
        inside = points_in_boxes(pts, labels_to_lidar(labels, calib)).any(1) if len(labels) else np.zeros(len(pts), bool)
        tau[inside] = rng.uniform(0, 0.15, inside.sum())
        tau = tau.astype(np.float32)
        frames.append((f"kitti {fid} (64 beams)", pts, tau, calib))
        sub = drop_rings(pts)
        frames.append((f"kitti {fid} (40 beams)", pts[sub], tau[sub], calib))
    return frames


def dataset_frames(root, limit):
    from modest_bench.dataset import Dataset
    from modest_bench.reference.pp_score import load_pp_score, read_manifest

    ds = Dataset(root)
    man = read_manifest(ds.root)
    if man is None:
        sys.exit(f"{root} has no PP scores: run modest-bench pp-score --data {root}")
    ids = sorted(man.get("frames", {}))[:limit]
    return [(f"{ds.meta.get('source', 'data')} {fid}", ds.points(fid), load_pp_score(ds.root, fid), ds.calib(fid),
             ds.image_size(fid)) for fid in ids]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variant", choices=["modest", "modest-pp"], default="modest")
    ap.add_argument("--repeat", type=int, default=1, help="timed runs of ours a frame (best kept)")
    ap.add_argument("--limit", type=int, default=None, help="use only the first N frames")
    ap.add_argument("--skip-baseline", action="store_true")
    ap.add_argument("--data", default=None, help="a converted dataset with PP scores instead of KITTI")
    args = ap.parse_args(argv)

    from modest_bench.reference.seeds import SeedParams, seeds_for_frame

    if args.data:
        params = SeedParams.for_variant(args.variant)  # Lyft defaults (nuScenes: ground_z_max -1.3)
        frames = dataset_frames(args.data, args.limit)
    else:
        params = SeedParams.for_variant(args.variant, ground_z_max=-1.3)  # KITTI: sensor 1.73 m up
        frames = [f + ((1242, 375),) for f in kitti_frames()[: args.limit]]
    # compile the numba kernels outside the timings
    warm = np.random.default_rng(0).random(len(frames[0][1])) < 0.2
    seeds_for_frame(frames[0][1][warm], frames[0][2][warm], frames[0][3], frames[0][4], params)

    print(f"variant: {args.variant}\n")
    print("| frame | points | seeds | ours (s) | baseline (s) | ratio | same boxes |")
    print("|---|---|---|---|---|---|---|")
    tot_ours, tot_base = [], []
    for name, pts, tau, calib, image_size in frames:
        best = np.inf
        for _ in range(max(1, args.repeat)):
            t0 = time.perf_counter()
            boxes, _ = seeds_for_frame(pts, tau, calib, image_size, params)
            best = min(best, time.perf_counter() - t0)
        tot_ours.append(best)
        if args.skip_baseline:
            print(f"| {name} | {len(pts)} | {len(boxes)} | {best:.3f} | - | - | - |")
            continue
        t0 = time.perf_counter()
        base = baseline_seeds(pts, tau, calib, image_size, params)
        tb = time.perf_counter() - t0
        tot_base.append(tb)
        same = base.shape == boxes.shape and np.allclose(base, boxes, atol=1e-5, rtol=0)
        print(f"| {name} | {len(pts)} | {len(boxes)} | {best:.3f} | {tb:.3f} | {tb / best:.1f}x | "
              f"{'yes' if same else 'NO'} |")
    if tot_base:
        print(f"\nmean: ours {np.mean(tot_ours):.3f} s/frame, baseline {np.mean(tot_base):.3f} s/frame, "
              f"ratio {np.sum(tot_base) / np.sum(tot_ours):.1f}x")
    else:
        print(f"\nmean: ours {np.mean(tot_ours):.3f} s/frame")


if __name__ == "__main__":
    main()
