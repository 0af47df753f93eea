"""Synthetic-world speed: rays/s of the LiDAR, frames/s and the whole preset's time.

    python bench/synth_speed.py [--preset demo] [--format lyft] [--workers 2] [--frames 40]
                                [--skip-generate]

1. Ray casting on one district's real scene (static world + the objects of a drive,
   one scan of the format's sensor): our first-hit call into Embree (embreex, what
   ``scan`` uses) against trimesh's generic ``RayMeshIntersector.intersects_location``
   (the baseline: same Embree, but it also builds per-hit location arrays), on the same
   rays; both must agree on which rays hit.
2. Per-frame work inline (``--frames`` scans of the preset: cast + noise + count + write),
   frames/s and rays/s on one core.
3. ``generate`` of the whole preset on ``--workers`` processes: wall time, CPU time of
   this process and its workers, keyframes/s (the issue's target: demo < 60 s on 2 cores).
Prints a Markdown table.
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np


def _cpu():
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def bench_rays(preset, fmt, repeat=3):
    import trimesh
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    from modest_bench.synth import make_config
    from modest_bench.synth.lidar import RayCaster
    from modest_bench.synth.meshes import merge
    from modest_bench.synth.scenario import frame_jobs, object_meshes, plan

    cfg = make_config(preset)
    p = plan(cfg, fmt, 0)
    seq = p.sequences[0]
    jobs, _ = frame_jobs(p, seq, Path("."), lambda s, sc: "unused")
    job = jobs[len(jobs) // 2]
    d = p.districts[seq.district]
    fv, ff, _, _ = object_meshes(*job.fixed)
    mv, mf, _, _ = object_meshes(*job.moving)
    v, f = merge([(d.vertices, d.faces), (fv, ff), (mv, mf)])
    dirs_s, _ = job.spec.directions()
    dirs = dirs_s @ job.sensor_true[:3, :3].T
    origins = np.broadcast_to(job.sensor_true[:3, 3], dirs.shape).copy()
    ours = RayCaster(v, f)
    ours.cast(origins[:10], dirs[:10])  # Embree builds its BVH on the first query
    t = time.perf_counter()
    for _ in range(repeat):
        dist, prim, _ = ours.cast(origins, dirs)
    t_ours = (time.perf_counter() - t) / repeat
    mesh = trimesh.Trimesh(v, f, process=False)
    base = RayMeshIntersector(mesh)
    base.intersects_first(origins[:10], dirs[:10])
    t = time.perf_counter()
    for _ in range(repeat):
        _, idx_ray, _ = base.intersects_location(origins, dirs, multiple_hits=False)
    t_base = (time.perf_counter() - t) / repeat
    hit_ours = prim >= 0
    hit_base = np.zeros(len(dirs), bool)
    hit_base[idx_ray] = True
    agree = float(np.mean(hit_ours == hit_base))
    return {"rays": len(dirs), "faces": len(f), "ours_s": t_ours, "base_s": t_base, "agree": agree}


def bench_frames(preset, fmt, n):
    from modest_bench.synth import make_config
    from modest_bench.synth.scenario import frame_jobs, plan, render_frame

    cfg = make_config(preset)
    p = plan(cfg, fmt, 0)
    tmp = Path(tempfile.mkdtemp(prefix="synth_bench_"))
    try:
        jobs = []
        for seq in p.sequences:
            js, _ = frame_jobs(p, seq, tmp, lambda s, sc: f"{s.index}_{sc.index}.bin")
            jobs += js
        jobs = jobs[:n]
        render_frame(jobs[0])  # builds the static world and the drive's parked cars once
        t = time.perf_counter()
        for j in jobs[1:]:
            render_frame(j)
        dt = time.perf_counter() - t
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return {"frames": len(jobs) - 1, "s": dt, "rays": jobs[0].spec.rays_per_scan}


def bench_generate(preset, fmt, workers):
    from modest_bench.synth import generate

    tmp = Path(tempfile.mkdtemp(prefix="synth_bench_"))
    try:
        c0, t0 = _cpu(), time.perf_counter()
        out = generate(tmp / "raw", preset=preset, fmt=fmt, seed=0, workers=workers, progress=False)
        wall, cpu = time.perf_counter() - t0, _cpu() - c0
        import json

        counts = json.loads((out / "synth.json").read_text())["counts"]
        size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return {"wall": wall, "cpu": cpu, "counts": counts, "bytes": size}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--preset", default="demo")
    ap.add_argument("--format", dest="fmt", default="lyft", choices=["lyft", "nuscenes"])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--skip-generate", action="store_true")
    a = ap.parse_args()
    load = os.getloadavg()[0]
    r = bench_rays(a.preset, a.fmt)
    f = bench_frames(a.preset, a.fmt, a.frames)
    print(f"\n## synth speed: preset {a.preset}, format {a.fmt} (load average {load:.1f} at start)\n")
    print("| what | value |")
    print("|---|---|")
    print(f"| scene | {r['faces']:,} triangles, {r['rays']:,} rays a scan |")
    print(f"| rays/s, our Embree first-hit call | {r['rays'] / r['ours_s']:,.0f} |")
    print(f"| rays/s, trimesh intersects_location (baseline) | {r['rays'] / r['base_s']:,.0f} |")
    print(f"| speed-up over baseline | {r['base_s'] / r['ours_s']:.1f}x (hit/miss agree on {100 * r['agree']:.2f} % of rays) |")
    print(f"| frames/s, one core (cast + noise + count + write) | {f['frames'] / f['s']:.1f} |")
    print(f"| rays/s, one core, whole frame | {f['frames'] * f['rays'] / f['s']:,.0f} |")
    if not a.skip_generate:
        g = bench_generate(a.preset, a.fmt, a.workers)
        c = g["counts"]
        print(f"| generate {a.preset} on {a.workers} workers: wall | {g['wall']:.1f} s |")
        print(f"| generate: CPU (all processes) | {g['cpu']:.1f} s |")
        print(f"| keyframes / scans / annotations | {c['samples']} / {c['lidar_scans']} / {c['annotations']} |")
        print(f"| scans/s (wall) | {c['lidar_scans'] / g['wall']:.1f} |")
        print(f"| written | {g['bytes'] / 1e6:.0f} MB |")


if __name__ == "__main__":
    main()
