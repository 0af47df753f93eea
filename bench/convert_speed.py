"""Conversion speed: frames/s for both formats, and the traversal index on 20,000 frames.

    python bench/convert_speed.py [--preset tiny] [--workers 1] [--frames 20000]
                                  [--brute-origins 300] [--skip-convert]

1. Writes the synthetic world of ``--preset`` in Lyft and in nuScenes format (the time
   of that is not counted) and converts each (``convert_lyft`` / ``convert_nuscenes``,
   ``--workers`` processes): frames/s over every exported frame (nuScenes sweeps too),
   table loading included, SDK import excluded; then the rerun that finds every frame
   done (the resume path).
2. Builds a road network of ``--frames`` poses (sequences of 200 frames, 1.5-3.5 m
   apart, on 5 ring roads driven both ways, ~6 same-direction traversals a place)
   and times ``build_traversal_index`` (cKDTree + numba; compile excluded, reported
   apart) against the brute-force O(n^2) twin ``traversal_index_bruteforce`` on
   ``--brute-origins`` origins, extrapolated to all; both must agree on that subset.
Prints a Markdown table.
"""

from __future__ import annotations

import argparse
import math
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from modest_bench.converters.traversals import build_traversal_index, traversal_index_bruteforce


def road_network(n_frames: int, seed: int = 0, per_seq: int = 200, rings: int = 5):
    rng = np.random.default_rng(seed)
    n_seq = max(1, n_frames // per_seq)
    xy, yaw, seq, ts = [], [], [], []
    for s in range(n_seq):
        ring = s % rings
        centre = np.array([ring * 400.0, 0.0])
        radius = 120.0 + rng.normal(0, 1.0)
        rev = rng.random() < 0.5
        arc = rng.uniform(0, 2 * math.pi * radius) + np.cumsum(rng.uniform(1.5, 3.5, per_seq))
        th = arc / radius * (-1 if rev else 1)
        xy.append(centre + radius * np.column_stack([np.cos(th), np.sin(th)])
                  + rng.normal(0, 0.1, (per_seq, 2)))
        yaw.append(th + (-1 if rev else 1) * math.pi / 2 + rng.normal(0, 0.03, per_seq))
        seq.append(np.full(per_seq, f"s{s:04d}"))
        ts.append(np.arange(per_seq) * 0.2)
    return np.concatenate(xy), np.concatenate(yaw), np.concatenate(seq), np.concatenate(ts)


def bench_convert(preset: str, workers: int, tmp: Path) -> list:
    from modest_bench.converters.lyft import convert_lyft
    from modest_bench.converters.nuscenes import convert_nuscenes
    from modest_bench.dataset import Dataset
    from modest_bench.synth import generate

    import lyft_dataset_sdk.lyftdataset  # noqa: F401  (the SDK imports take seconds: not timed)
    import nuscenes.nuscenes  # noqa: F401

    rows = []
    for fmt, fn in (("lyft", convert_lyft), ("nuscenes", convert_nuscenes)):
        raw = generate(tmp / f"raw_{fmt}", preset=preset, fmt=fmt, seed=0)
        t = time.perf_counter()
        data = fn(raw, tmp / f"data_{fmt}", workers=workers, progress=False)
        dt = time.perf_counter() - t
        n = len(Dataset(data).frames)
        rows.append((f"convert {fmt} ({preset}, {workers} worker{'s' * (workers > 1)})",
                     f"{n} frames", f"{dt:.2f} s", f"{n / dt:.1f} frames/s", ""))
        t = time.perf_counter()
        fn(raw, tmp / f"data_{fmt}", workers=workers, progress=False)  # resume: all frames done
        dt2 = time.perf_counter() - t
        rows.append((f"  rerun, every frame done ({fmt})", f"{n} frames", f"{dt2:.2f} s",
                     f"{n / dt2:.1f} frames/s", f"{dt / dt2:.1f}x faster than converting"))
    return rows


def bench_index(n_frames: int, n_brute: int) -> list:
    xy, yaw, seq, ts = road_network(n_frames)
    origins = np.arange(len(xy))
    t = time.perf_counter()
    warm = road_network(1000, seed=2, rings=1)
    build_traversal_index(*warm, np.arange(0, 1000, 50))  # numba compile / cache load
    compile_s = time.perf_counter() - t
    t = time.perf_counter()
    fast = build_traversal_index(xy, yaw, seq, ts, origins)
    fast_s = time.perf_counter() - t
    per_origin = np.mean([len(v) for v in fast.values()]) if fast else 0.0
    sub = np.random.default_rng(1).choice(len(xy), size=min(n_brute, len(xy)), replace=False)
    t = time.perf_counter()
    brute = traversal_index_bruteforce(xy, yaw, seq, ts, sub)
    brute_s = (time.perf_counter() - t) * len(xy) / len(sub)
    for o in sub.tolist():
        a, b = fast.get(o, []), brute.get(o, [])
        if [(s, f.tolist()) for s, f in a] != [(s, f.tolist()) for s, f in b]:
            raise SystemExit(f"fast and brute-force indexes differ at origin {o}")
    return [
        (f"traversal index, {len(xy)} frames (cKDTree + numba)", f"{len(fast)} kept, "
         f"{per_origin:.1f} traversals each", f"{fast_s:.2f} s", "target < 10 s",
         f"numba compile/cache load {compile_s:.2f} s, not counted"),
        (f"brute force O(n^2), {len(sub)} origins, extrapolated", "same on the subset",
         f"{brute_s:.1f} s", "", f"{brute_s / fast_s:.0f}x slower"),
    ]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--frames", type=int, default=20000)
    ap.add_argument("--brute-origins", type=int, default=300)
    ap.add_argument("--skip-convert", action="store_true")
    args = ap.parse_args(argv)
    rows = []
    tmp = Path(tempfile.mkdtemp(prefix="convert_speed_"))
    try:
        if not args.skip_convert:
            rows += bench_convert(args.preset, args.workers, tmp)
        rows += bench_index(args.frames, args.brute_origins)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print("| step | size | time | rate | note |")
    print("|---|---|---|---|---|")
    for r in rows:
        print("| " + " | ".join(r) + " |")


if __name__ == "__main__":
    main()
