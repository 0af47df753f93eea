"""Realism: the embedded world beside real scans and the authors' real seeds.

    python bench/realism.py [--quick] [--preset demo] [--out realism-work] [--frames 8]
                            [--workers 2] [--skip-demo]

1. Single scans. Every real source in ``../shared/realdata`` (KITTI HDL-64E frames, the
   nuScenes HDL-32E keyframe, the Argoverse 2 VLP-32C x2 sweeps) beside the world rendered
   with the same sensor (presets.SENSORS: beam pattern, azimuth step, mounting height) from
   the preset's own drives: returns a scan and by range, ground share (what the seed
   stage's plane removes), points on an object by class and distance, non-ground clusters
   a scan and how many pass the common-sense filters, and MODEST-PP seeds (the project's
   ``seeds_for_frame``, no FOV filter) against the mobile GT: precision / recall at BEV
   IoU 0.25 over the front sector (|azimuth| < 40 deg, 0-80 m, GT with >= 5 points).
2. The seed stage of the preset (synth -> convert -> pp-score -> MODEST and MODEST-PP seeds,
   as the demo runs it, resumable in ``--out``): seed precision / recall and per-class
   recall against paper Table 4 (Lyft) and the targets of issue 14.
3. Seed boxes: count a frame, l / w / h quantiles and the car-shaped share of the world's
   MODEST seeds against the authors' own seeds on real nuScenes.

Each line prints real, world and their distance (world - real; for shares and rates in
percentage points). ``--quick`` renders the tiny preset with fewer frames and runs part 2
on it (minutes on one core).
"""

from __future__ import annotations

import argparse
import gzip
import io
import json
import sys
import tarfile
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
# ../shared beside the project (a CI clone); a worktree one level deeper also finds it
REAL = next((p / "shared" / "realdata" for p in ROOT.parents if (p / "shared" / "realdata").is_dir()),
            ROOT.parent / "shared" / "realdata")
CLASSES = ("vehicle", "pedestrian", "cyclist")
RANGE_BINS = (0, 10, 20, 40, 80, np.inf)
DIST_BINS = ((0, 20), (20, 40), (40, 80))
SECTOR_DEG, MAX_RANGE, MIN_GT_POINTS, IOU = 40.0, 80.0, 5, 0.25
# paper Table 4 (Lyft, BEV IoU 0.25, 0-80 m) and the per-class floors
PAPER = {"MODEST-PP seeds": (27.8, 38.6), "MODEST seeds": (62.7, 35.7)}
FLOORS = {"Pedestrian": 5.0, "Cyclist": 20.0}

KITTI_CLASS = {"Car": "vehicle", "Van": "vehicle", "Truck": "vehicle", "Tram": "vehicle",
               "Pedestrian": "pedestrian", "Person_sitting": "pedestrian", "Cyclist": "cyclist"}
NUSC_CLASS = {"car": "vehicle", "truck": "vehicle", "bus": "vehicle", "construction_vehicle": "vehicle",
              "trailer": "vehicle", "pedestrian": "pedestrian", "bicycle": "cyclist", "motorcycle": "cyclist"}
AV2_CLASS = {"REGULAR_VEHICLE": "vehicle", "LARGE_VEHICLE": "vehicle", "BUS": "vehicle", "BOX_TRUCK": "vehicle",
             "TRUCK": "vehicle", "TRUCK_CAB": "vehicle", "VEHICULAR_TRAILER": "vehicle", "ARTICULATED_BUS": "vehicle",
             "SCHOOL_BUS": "vehicle", "PEDESTRIAN": "pedestrian", "BICYCLIST": "cyclist", "MOTORCYCLIST": "cyclist",
             "BICYCLE": "cyclist", "MOTORCYCLE": "cyclist", "WHEELED_RIDER": "cyclist"}
WORLD_CLASS = {"car": "vehicle", "truck": "vehicle", "bus": "vehicle", "other_vehicle": "vehicle",
               "emergency_vehicle": "vehicle", "pedestrian": "pedestrian", "bicycle": "cyclist",
               "motorcycle": "cyclist"}


# ----------------------------------------------------------------------------- real scans
# Every loader yields (name, points (N, 3) in a sensor-centred frame with x forward, y
# left, z up, boxes (K, 7) x y z(centre) l w h yaw in that frame, classes (K,) or None).
def kitti_scans(limit=None):
    from modest_bench.geometry import labels_to_lidar
    from modest_bench.kitti import read_calib, read_labels, read_velodyne

    root = REAL / "kitti" / "training"
    for f in sorted((root / "velodyne").glob("*.bin"))[:limit]:
        pts = read_velodyne(f)[:, :3].astype(np.float64)
        lab = read_labels(root / "label_2" / f"{f.stem}.txt", validate=False)
        keep = np.array([t != "DontCare" for t in lab.type], bool)
        boxes = labels_to_lidar(lab, read_calib(root / "calib" / f"{f.stem}.txt"))[keep]
        yield f"kitti/{f.stem}", pts, boxes, [KITTI_CLASS.get(t) for t, k in zip(lab.type, keep) if k]


def nuscenes_scans(limit=None):
    d = json.loads((REAL / "nuscenes_keyframe" / "boxes.json").read_text())
    raw = np.fromfile(REAL / "nuscenes_keyframe" / d["lidar_file"], np.float32).reshape(-1, 5)
    rot = np.asarray(d["lidar2ego"])[:3, :3]  # sensor axes -> ego axes (x forward)
    pts = raw[:, :3].astype(np.float64) @ rot.T
    b = d["boxes"]
    c = np.array([[x["x"], x["y"], x["z"]] for x in b]) @ rot.T
    yaw = np.array([x["yaw"] for x in b]) + np.arctan2(rot[1, 0], rot[0, 0])
    boxes = np.column_stack([c, [[x["l"], x["w"], x["h"]] for x in b], yaw])
    yield "nuscenes/keyframe", pts, boxes, [NUSC_CLASS.get(x["category"]) for x in b]


def av2_scans(limit=None, height=1.9):
    for f in sorted((REAL / "av2_sweeps").glob("*.bin"))[:limit]:
        d = json.loads(f.with_suffix(".json").read_text())
        pts = np.fromfile(f, np.float32).reshape(-1, 5)[:, :3].astype(np.float64)
        pts[:, 2] -= height  # egovehicle origin is on the ground: centre on the sensor
        b = d["boxes"]
        boxes = np.array([[*x["center"], *x["lwh"], x["yaw"]] for x in b], np.float64).reshape(-1, 7)
        boxes[:, 2] -= height
        yield f"av2/{f.stem[:8]}", pts, boxes, [AV2_CLASS.get(x["category"]) for x in b]


# ----------------------------------------------------------------------------- world scans
def world_scans(sensor: str, preset: str, n: int, seed: int = 0):
    """``n`` keyframes of the preset's Lyft drives, cast with the real ``sensor`` mounted
    facing forward at its real height; GT is every annotation candidate of the frame."""
    from modest_bench.synth import presets as PR
    from modest_bench.synth.lidar import LidarSpec
    from modest_bench.synth.scenario import cast_frame, frame_jobs, plan

    s = PR.SENSORS[sensor]
    cfg = PR.make_config(preset, mount_yaw_deg=0.0, mount_height=s["mount_height"])
    e = s["elevations"]
    spec = LidarSpec(beams=len(e), elevation_deg=(max(e), min(e)), azimuth_res_deg=s["azimuth_res_deg"],
                     max_range=s["max_range"], fade_start=0.85 * s["max_range"], range_noise=cfg.range_noise,
                     dropout=cfg.dropout, elevations=e, weak_return=cfg.weak_return)
    p = plan(cfg, "lyft", seed)
    picks = []
    for seq in p.sequences:
        picks += [(seq, i) for i, sc in enumerate(seq.scans) if sc.keyframe]
    for seq, i in [picks[int(k)] for k in np.linspace(0, len(picks) - 1, n).round()]:
        jobs, cands = frame_jobs(p, seq, Path(tempfile.gettempdir()), lambda q, sc: "unused.bin")
        job = replace(jobs[i], spec=spec)
        pts, _, _, _ = cast_frame(job)
        inv = np.linalg.inv(job.sensor_true)
        poses, sizes = job.cand_poses, job.cand_sizes
        centre = np.c_[poses[:, :3], np.ones(len(poses))]
        centre[:, 2] += sizes[:, 2] / 2
        c = centre @ inv.T
        yaw = poses[:, 3] - np.arctan2(job.sensor_true[1, 0], job.sensor_true[0, 0])
        boxes = np.column_stack([c[:, :3], sizes, yaw])
        yield f"world/{seq.index}-{i}", pts, boxes, [WORLD_CLASS.get(seq.actors.category[k]) for k in cands[i]]


# ----------------------------------------------------------------------------- per scan
def _in_sector(xy):
    az = np.degrees(np.arctan2(xy[:, 1], xy[:, 0]))
    return (np.abs(az) < SECTOR_DEG) & (np.hypot(xy[:, 0], xy[:, 1]) <= MAX_RANGE)


def _count_in(points, boxes):
    # a box's points, the exact test only near it
    from scipy.spatial import cKDTree

    from modest_bench.geometry import points_in_boxes

    out = np.zeros(len(boxes), np.int64)
    if not len(boxes):
        return out
    tree = cKDTree(points[:, :2])
    for k, b in enumerate(boxes):
        near = tree.query_ball_point(b[:2], 0.5 * np.hypot(b[3], b[4]) + 1e-6)
        if near:
            out[k] = int(points_in_boxes(points[near], b[None])[:, 0].sum())
    return out


def _match(seeds, gt):
    """Greedy one-to-one matching at BEV IoU >= IOU: (matched seeds, matched GT) masks."""
    from modest_bench.iou import bev_iou

    ms, mg = np.zeros(len(seeds), bool), np.zeros(len(gt), bool)
    if not len(seeds) or not len(gt):
        return ms, mg
    iou = bev_iou(seeds[:, [0, 1, 3, 4, 6]], gt[:, [0, 1, 3, 4, 6]])
    for flat in np.argsort(-iou, axis=None):
        i, j = np.unravel_index(flat, iou.shape)
        if iou[i, j] < IOU:
            break
        if not ms[i] and not mg[j]:
            ms[i] = mg[j] = True
    return ms, mg


def scan_stats(points, boxes, classes):
    from modest_bench.reference.seeds import SeedParams, seeds_for_frame

    params = SeedParams.for_variant("modest-pp", fov=False)
    seeds, info = seeds_for_frame(points, None, None, None, params)
    r = np.hypot(points[:, 0], points[:, 1])
    cls = np.array([c or "" for c in classes], object)
    n_in = _count_in(points, boxes)
    mobile = (cls != "") & _in_sector(boxes[:, :2]) & (n_in >= MIN_GT_POINTS)
    front = seeds[_in_sector(seeds[:, :2])] if len(seeds) else np.zeros((0, 7))
    ms, mg = _match(front, boxes[mobile])
    on_object = {}
    dist = np.hypot(boxes[:, 0], boxes[:, 1])
    for c in CLASSES:
        for lo, hi in DIST_BINS:
            m = (cls == c) & (dist >= lo) & (dist < hi) & (n_in >= 1)
            on_object[(c, lo, hi)] = n_in[m].tolist()
    return {"points": len(points), "range_hist": np.histogram(r, RANGE_BINS)[0] / max(len(points), 1),
            "ground": 1 - info["n_points_above_ground"] / max(info["n_points"], 1),
            "clusters": info["n_clusters"], "sane": info["after_common_sense"], "seeds": info["after_nms"],
            "front_seeds": len(front), "tp": int(ms.sum()), "gt": int(mobile.sum()),
            "gt_by_class": {c: int((mobile & (cls == c)).sum()) for c in CLASSES},
            "hit_by_class": {c: int(mg[cls[mobile] == c].sum()) for c in CLASSES},
            "on_object": on_object, "dims": front[:, 3:6].tolist()}


def summarize(stats: list) -> dict:
    out = {"scans": len(stats), "points a scan": np.mean([s["points"] for s in stats])}
    hist = np.mean([s["range_hist"] for s in stats], 0)
    for (lo, hi), v in zip(zip(RANGE_BINS[:-1], RANGE_BINS[1:]), hist):
        out[f"% returns {lo}-{hi if np.isfinite(hi) else ''} m"] = 100 * v
    out["% ground (seed plane)"] = 100 * np.mean([s["ground"] for s in stats])
    for k in ("clusters", "sane", "seeds"):
        out[{"clusters": "clusters a scan", "sane": "pass common sense a scan",
             "seeds": "MODEST-PP seeds a scan (360)"}[k]] = np.mean([s[k] for s in stats])
    fs, tp, gt = (sum(s[k] for s in stats) for k in ("front_seeds", "tp", "gt"))
    out["front seeds a scan"] = fs / len(stats)
    out["mobile GT a scan (front, >=5 pts)"] = gt / len(stats)
    out["seed precision %"] = 100 * tp / fs if fs else float("nan")
    out["seed recall %"] = 100 * tp / gt if gt else float("nan")
    for c in CLASSES:
        g = sum(s["gt_by_class"][c] for s in stats)
        out[f"seed recall {c} % (of {g})"] = 100 * sum(s["hit_by_class"][c] for s in stats) / g if g else float("nan")
    for key in stats[0]["on_object"]:
        v = sum((s["on_object"][key] for s in stats), [])
        out[f"median points on a {key[0]} at {key[1]}-{key[2]} m"] = float(np.median(v)) if v else float("nan")
    dims = np.array(sum((s["dims"] for s in stats), []), np.float64).reshape(-1, 3)
    out.update(box_stats(dims, None, prefix="front seed "))
    return out


def box_stats(dims, n_frames, prefix=""):
    """dims (K, 3) l w h: quantiles and the car-shaped share (l 3-6, w 1.4-2.2, h 1.2-2.2)."""
    out = {}
    if n_frames:
        out[f"{prefix}boxes a frame"] = len(dims) / n_frames
    if not len(dims):
        return out
    for j, name in enumerate("lwh"):
        q = np.percentile(dims[:, j], [5, 50, 95])
        out[f"{prefix}{name} p5/p50/p95 m"] = tuple(float(x) for x in q)
    vol = dims.prod(1)
    out[f"{prefix}volume p5/p50/p95 m3"] = tuple(float(x) for x in np.percentile(vol, [5, 50, 95]))
    car = ((dims[:, 0] >= 3) & (dims[:, 0] <= 6) & (dims[:, 1] >= 1.4) & (dims[:, 1] <= 2.2)
           & (dims[:, 2] >= 1.2) & (dims[:, 2] <= 2.2))
    out[f"{prefix}% car-shaped"] = 100 * float(car.mean())
    return out


# ----------------------------------------------------------------------------- seeds
def real_seed_dims():
    """(dims (K, 3) l w h, frames) of the authors' MODEST seeds on real nuScenes."""
    raw = (REAL / "nuscenes_modest_seeds.tar.gz").read_bytes()
    while raw[:2] == b"\x1f\x8b":  # the file is gzipped twice
        raw = gzip.decompress(raw)
    dims, frames = [], 0
    with tarfile.open(fileobj=io.BytesIO(raw)) as tar:
        for m in tar.getmembers():
            if m.isfile() and m.name.endswith(".txt"):
                frames += 1
                for line in tar.extractfile(m).read().decode().splitlines():
                    f = line.split()
                    if len(f) >= 15:
                        dims.append((float(f[10]), float(f[9]), float(f[8])))  # KITTI h w l -> l w h
    return np.array(dims).reshape(-1, 3), frames


def label_dims(folder, frames):
    from modest_bench.kitti import read_labels

    dims = [read_labels(Path(folder) / f"{fid}.txt").dims[:, [2, 1, 0]] for fid in frames]
    return np.concatenate(dims) if dims else np.zeros((0, 3))


def seed_stage(preset: str, out: Path, workers, seed: int = 0):
    """The demo's synth -> convert -> pp-score -> seeds, resumable in ``out``."""
    from modest_bench.converters.lyft import convert_lyft
    from modest_bench.demo import seed_frames
    from modest_bench.reference.pp_score import compute_pp_scores
    from modest_bench.reference.seeds import generate_seeds
    from modest_bench.synth import generate

    t0 = time.perf_counter()
    raw, data = out / "raw", out / "data"
    if not (raw / "synth.json").is_file():
        generate(raw, preset=preset, fmt="lyft", seed=seed, overwrite=raw.exists(), workers=workers)
    t_synth = time.perf_counter() - t0
    convert_lyft(raw, data, workers=workers)
    compute_pp_scores(data, split="train", workers=workers)
    seeds = {"MODEST seeds": generate_seeds(data, out / "seeds" / "modest", variant="modest", split="train",
                                            workers=workers)}
    frames = seed_frames(seeds["MODEST seeds"])
    seeds["MODEST-PP seeds"] = generate_seeds(data, out / "seeds" / "modest-pp", variant="modest-pp",
                                              split="train", frames=frames, workers=workers)
    return data, seeds, frames, t_synth


def seed_quality(data, seeds, frames) -> dict:
    from modest_bench.evaluation import evaluate

    res = evaluate({k: str(v) for k, v in seeds.items()}, data=str(data), split="train", frames=frames)
    out = {}
    for name in ("MODEST-PP seeds", "MODEST seeds"):
        m = res["methods"][name]
        lq = m["label_quality_bev"]["0.25"]["0-80"]
        rec = m["max_recall_bev"]["0.25"]
        out[name] = {"precision": lq["precision"], "recall": lq["recall"],
                     **{c: rec[c]["0-80"] for c in ("Car", "Pedestrian", "Cyclist")}}
    return out


# ----------------------------------------------------------------------------- printing
def _fmt(v):
    if isinstance(v, tuple):
        return " / ".join(f"{x:.2f}" for x in v)
    if isinstance(v, (float, np.floating)):
        return "nan" if not np.isfinite(v) else f"{v:.1f}" if abs(v) >= 10 else f"{v:.2f}"
    return str(v)


def _gap(a, b):
    if isinstance(a, tuple) and isinstance(b, tuple):
        return " / ".join(f"{y - x:+.2f}" for x, y in zip(a, b))
    try:
        d = float(b) - float(a)
    except (TypeError, ValueError):
        return ""
    return "" if not np.isfinite(d) else f"{d:+.1f}" if abs(d) >= 10 else f"{d:+.2f}"


def side_by_side(title, real: dict, world: dict, lines: list):
    lines += [f"### {title}", "", "| quantity | real | world | world - real |", "|---|---|---|---|"]
    for k in real:
        if k in world:
            lines.append(f"| {k} | {_fmt(real[k])} | {_fmt(world[k])} | {_gap(real[k], world[k])} |")
    lines.append("")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="tiny preset, fewer frames (fast iteration)")
    ap.add_argument("--preset", default=None, help="world preset (default demo; tiny with --quick)")
    ap.add_argument("--frames", type=int, default=None, help="world scans per sensor (default 8; 3 with --quick)")
    ap.add_argument("--out", default="realism-work", help="work folder of the seed stage (resumable)")
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--skip-demo", action="store_true", help="single scans and real seeds only")
    ap.add_argument("--json", default=None, help="also write every number here")
    args = ap.parse_args(argv)
    if not REAL.is_dir():
        print(f"realism: {REAL} is absent (the real scans are not part of the project)", file=sys.stderr)
        return 2
    preset = args.preset or ("tiny" if args.quick else "demo")
    n = args.frames or (3 if args.quick else 8)
    t0 = time.perf_counter()
    lines = [f"## Realism: real scans vs the `{preset}` world (seed {0})", ""]
    everything = {}
    sources = (("KITTI HDL-64E", kitti_scans, "hdl64e"), ("nuScenes HDL-32E", nuscenes_scans, "hdl32e"),
               ("Argoverse 2 VLP-32C x2", av2_scans, "vlp32c-x2"))
    for title, loader, sensor in sources:
        real = summarize([scan_stats(*s[1:]) for s in loader(2 if args.quick else None)])
        world = summarize([scan_stats(*s[1:]) for s in world_scans(sensor, preset, n)])
        side_by_side(f"{title}: {real['scans']} real scans vs {world['scans']} world scans", real, world, lines)
        everything[title] = {"real": real, "world": world}
        print(f"[{time.perf_counter() - t0:6.0f}s] {title} done", file=sys.stderr)
    real_dims, real_frames = real_seed_dims()
    real_seeds = box_stats(real_dims, real_frames)
    if not args.skip_demo:
        data, seeds, frames, t_synth = seed_stage(preset, Path(args.out), args.workers)
        q = seed_quality(data, seeds, frames)
        print(f"[{time.perf_counter() - t0:6.0f}s] seed stage done (synth {t_synth:.0f} s)", file=sys.stderr)
        lines += [f"### Seeds of the `{preset}` world (Lyft, {len(frames)} train frames, BEV IoU 0.25, 0-80 m) "
                  "vs paper Table 4 (Lyft)", "",
                  "| seeds | precision | paper | recall | paper | Car | Pedestrian | Cyclist | target met |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for name, (pp, pr) in PAPER.items():
            v = q[name]
            ok = (abs(v["precision"] - pp) <= 10 and abs(v["recall"] - pr) <= 10
                  and all(v[c] >= f for c, f in FLOORS.items()))
            lines.append(f"| {name} | {v['precision']:.1f} | {pp} | {v['recall']:.1f} | {pr} | {v['Car']:.1f} | "
                         f"{v['Pedestrian']:.1f} | {v['Cyclist']:.1f} | {'yes' if ok else 'no'} |")
        lines += ["", "Targets (issue 14): precision and recall within 10 points of the paper, "
                  "recall of pedestrians >= 5 and cyclists >= 20.", ""]
        world_seeds = box_stats(label_dims(seeds["MODEST seeds"], frames), len(frames))
        side_by_side("MODEST seed boxes: the authors' seeds on real nuScenes vs the world's", real_seeds,
                     world_seeds, lines)
        everything["seed quality"] = q
        everything["seed boxes"] = {"real": real_seeds, "world": world_seeds}
    print("\n".join(lines))
    print(f"total {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    if args.json:
        Path(args.json).write_text(json.dumps(everything, indent=1, default=lambda o: o if not isinstance(
            o, np.generic) else o.item()) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
