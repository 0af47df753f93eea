"""The drives: which sequence goes where, when, with which objects; and one scan's work.

``plan(cfg, fmt, seed)`` lays out the districts, the sequences (routes x directions x
days), the ego trajectory and the timestamps of every LiDAR scan. ``render_frame(job)``
is the per-frame work run by ``executors.map_frames``: it casts the scan, writes the
``.bin`` file and counts the points inside each candidate annotation box. A job carries
only numbers, and a worker process rebuilds (once, cached) the static world from the
seed, so the result does not depend on the number of workers.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from . import meshes
from . import presets as PR
from .lidar import LidarSpec, RayCaster, scan
from .poses import quat_to_matrix, rot_zyx, transform
from .traffic import Actors, draw_actors
from .world import LANE_CENTRES, District, build_district

# 2019-05-01 / 2018-08-01 00:00 UTC, seconds: the first day of each format's drives
EPOCH = {"lyft": 1556668800, "nuscenes": 1533081600}
WRAP = 2 * np.pi


@dataclass
class Scan:
    """One LiDAR scan of a sequence (a keyframe, or a nuScenes sweep)."""

    index: int            # position among the sequence's scans
    t: float              # seconds since the sequence started
    timestamp: int        # microseconds
    keyframe: bool
    ego_true: np.ndarray  # (4, 4) ego -> local district frame, the car's real pose
    ego_written: np.ndarray  # (4, 4) ego -> local, with localization noise (what the log says)


@dataclass
class Sequence:
    """One drive: a route of a district, driven in one direction on one day."""

    index: int
    district: int
    route: int
    direction: int        # +1 counter-clockwise along the ring, -1 clockwise
    day: int
    ego_s0: float
    ego_speed: float
    actors: Actors
    scans: list = field(default_factory=list)


@dataclass
class Plan:
    fmt: str
    seed: int
    cfg: PR.SynthConfig
    districts: list
    sequences: list


@lru_cache(maxsize=4)
def district(fmt: str, seed: int, index: int) -> District:
    """The static world of district ``index`` (cached per process)."""
    cx, cy = PR.DISTRICTS[fmt][index]
    return build_district(index, (cx, cy, 0.0), seed, z0=PR.GROUND_Z[fmt])


@lru_cache(maxsize=4)
def _static_caster(fmt: str, seed: int, index: int):
    d = district(fmt, seed, index)
    return RayCaster(d.vertices, d.faces), d.reflectivity


def ego_pose(d: District, s: float, offset: float, direction: int, drift: float = 0.0) -> np.ndarray:
    """(4, 4) ego -> local pose on the road at arc length ``s``, lateral ``offset``:
    the ego origin sits on the ground, tilted with the terrain; ``drift`` (radians) turns
    the car off the lane's heading (it steers while it wanders in its lane)."""
    x, y, h = d.ring.point(np.array([s]), np.array([offset]))
    x, y, h = float(x[0]), float(y[0]), float(h[0])
    yaw = h + (np.pi if direction < 0 else 0.0) + drift
    gx, gy = d.ground.gradient(x, y)
    g_fwd = float(gx * np.cos(yaw) + gy * np.sin(yaw))
    g_left = float(-gx * np.sin(yaw) + gy * np.cos(yaw))
    rot = rot_zyx(yaw, -np.arctan(g_fwd), np.arctan(g_left))
    return transform(rot, [x, y, float(d.ground.height(x, y))])


def plan(cfg: PR.SynthConfig, fmt: str, seed: int) -> Plan:
    """Lay out every sequence and scan of a dataset (deterministic in ``seed``)."""
    kf_hz = PR.KEYFRAME_HZ[fmt]
    scan_hz = cfg.sweep_hz if fmt == "nuscenes" else kf_hz
    per_kf = int(round(scan_hz / kf_hz))
    n_kf = int(round(cfg.duration_s * kf_hz))
    districts = [district(fmt, seed, i) for i in range(len(PR.DISTRICTS[fmt]))]
    sequences = []
    day = 0
    for di, d in enumerate(districts):
        P = d.ring.perimeter
        for route in range(cfg.routes):
            rng = np.random.default_rng([seed, 7100, di, route])
            start = (route + 0.25) * P / cfg.routes + float(rng.uniform(0, 20))
            length = np.mean(cfg.ego_speed) * cfg.duration_s
            drives = [1] * cfg.traversals + [-1] * cfg.reverse_traversals
            for k, direction in enumerate(drives):
                r = np.random.default_rng([seed, 7200, di, route, k])
                speed = float(r.uniform(*cfg.ego_speed))
                s0 = (start if direction > 0 else start + length) + float(r.uniform(-3, 3))
                actors = draw_actors(d, r, ego_s0=s0, ego_direction=direction, ego_speed=speed,
                                     vehicle_density=cfg.vehicle_density, parked_fraction=cfg.parked_fraction,
                                     pedestrian_density=cfg.pedestrian_density,
                                     standing_density=cfg.standing_density, cyclist_density=cfg.cyclist_density,
                                     clutter_density=cfg.clutter_density, cone_fraction=cfg.cone_fraction,
                                     bulky_fraction=cfg.bulky_fraction)
                seq = Sequence(index=len(sequences), district=di, route=route, direction=direction, day=day,
                               ego_s0=s0, ego_speed=speed, actors=actors)
                day += 1 + int(r.integers(0, 3))
                t0 = EPOCH[fmt] + seq.day * 86400 + int(r.integers(8 * 3600, 18 * 3600))
                bias = r.normal(0.0, cfg.loc_noise, 3) * np.array([1.0, 1.0, 0.5])
                wander_amp, wander_T = float(r.uniform(0.05, 0.3)), float(r.uniform(8, 20))
                wander_ph = float(r.uniform(0, WRAP))
                n_scans = (n_kf - 1) * per_kf + 1
                for i in range(n_scans):
                    t = i / scan_hz
                    s = s0 + direction * speed * t
                    phase = WRAP * t / wander_T + wander_ph
                    offset = -direction * LANE_CENTRES[0] + wander_amp * np.sin(phase)
                    # heading follows the wander: lateral speed over forward speed
                    drift = direction * np.arctan(wander_amp * WRAP / wander_T * np.cos(phase) / speed)
                    true = ego_pose(d, s, offset, direction, float(drift))
                    # localization noise: a per-drive bias plus per-scan jitter, a few cm
                    noise_t = bias + r.normal(0.0, cfg.loc_noise / 3, 3) * np.array([1.0, 1.0, 0.5])
                    noise_r = rot_zyx(float(r.normal(0.0, cfg.loc_noise * 0.02)), 0.0, 0.0)
                    written = true.copy()
                    written[:3, :3] = noise_r @ true[:3, :3]
                    written[:3, 3] += noise_t
                    seq.scans.append(Scan(index=i, t=t, timestamp=int(t0 * 1_000_000 + round(t * 1e6)),
                                          keyframe=(i % per_kf == 0), ego_true=true, ego_written=written))
                sequences.append(seq)
    return Plan(fmt=fmt, seed=seed, cfg=cfg, districts=districts, sequences=sequences)


def sensor_to_ego(cfg: PR.SynthConfig, fmt: str) -> np.ndarray:
    """(4, 4) LIDAR_TOP -> ego of the configured mounting."""
    m = cfg.lidar_mount(fmt)
    return transform(quat_to_matrix(m["rotation"]), m["translation"])


# Per-category reflectivity (paint, clothes)
_REFL = {"pedestrian": (0.25, 0.45), "bicycle": (0.3, 0.5), "motorcycle": (0.4, 0.7), "trash_bin": (0.2, 0.4),
         "traffic_cone": (0.6, 0.95), "barrier": (0.6, 0.95), "crown": (0.2, 0.4), "bush": (0.2, 0.4),
         "parked_bicycle": (0.3, 0.5), "construction_fence": (0.5, 0.8), "skip": (0.2, 0.5),
         "portable_toilet": (0.4, 0.7), "food_cart": (0.3, 0.7), "pallet": (0.4, 0.8)}


@dataclass
class FrameJob:
    """Everything one scan needs, as plain numbers (picklable, small).

    Objects come in two groups, each ``(shapes, poses (K, 4) x y z yaw, sizes (K, 3),
    reflectivity (K,))`` in the local frame: ``fixed`` ones stand still for the whole
    drive (parked cars, standing people; their Embree scene is built once per worker
    and drive, keyed by ``fixed_key``), ``moving`` ones are where they are at this scan.
    ``cand_poses`` / ``cand_sizes`` are the annotation candidates whose points are counted.
    """

    fmt: str
    seed: int
    district: int
    spec: LidarSpec
    sensor_true: np.ndarray     # (4, 4) sensor -> local, real pose
    fixed_key: tuple
    fixed: tuple
    moving: tuple
    cand_poses: np.ndarray
    cand_sizes: np.ndarray
    noise_seed: tuple
    path: str
    columns: str                # "lyft" (x y z i 1) or "nuscenes" (x y z i ring)


def frame_jobs(p: Plan, seq: Sequence, out: Path, file_of):
    """The FrameJobs of one sequence; ``file_of(seq, scan)`` gives each scan's file path.

    Returns
    -------
    jobs : list of FrameJob, one a scan
    candidates : list of ndarray, for each job the sequence's actor index of its
        annotation candidates (empty for sweeps)
    """
    spec = p.cfg.lidar(p.fmt)
    s2e = sensor_to_ego(p.cfg, p.fmt)
    d = p.districts[seq.district]
    a = seq.actors
    rng = np.random.default_rng([p.seed, 7300, seq.index])
    lo = np.array([_REFL.get(c, (0.35, 0.8))[0] for c in a.category])
    hi = np.array([_REFL.get(c, (0.35, 0.8))[1] for c in a.category])
    refl = lo + (hi - lo) * rng.random(len(a))
    still = np.flatnonzero(a.speed == 0)
    x, y, z, yaw = a.poses(d, 0.0)
    fixed = ([a.category[i] for i in still], np.stack([x[still], y[still], z[still], yaw[still]], 1),
             a.size[still], refl[still])
    # the worker-side cache key is the content itself, so two datasets built in one
    # process (other preset, same seed) never share a drive's parked cars by mistake
    digest = hashlib.sha1("|".join(fixed[0]).encode())
    for arr in fixed[1:]:
        digest.update(np.ascontiguousarray(arr, np.float64).tobytes())
    fixed_key = (p.fmt, p.seed, seq.district, digest.hexdigest())
    jobs, candidates = [], []
    for sc in seq.scans:
        x, y, z, yaw = a.poses(d, sc.t)
        sensor_true = sc.ego_true @ s2e
        dist = np.hypot(x - sensor_true[0, 3], y - sensor_true[1, 3])
        moving = np.flatnonzero((dist < spec.max_range + 15.0) & (a.speed > 0))
        cand = np.flatnonzero(dist < p.cfg.annotate_range) if sc.keyframe else np.zeros(0, np.int64)
        pose = np.stack([x, y, z, yaw], 1)
        jobs.append(FrameJob(fmt=p.fmt, seed=p.seed, district=seq.district, spec=spec, sensor_true=sensor_true,
                             fixed_key=fixed_key,
                             fixed=fixed, moving=([a.category[i] for i in moving], pose[moving], a.size[moving],
                                                  refl[moving]),
                             cand_poses=pose[cand], cand_sizes=a.size[cand],
                             noise_seed=(p.seed, 7400, seq.index, sc.index), path=str(out / file_of(seq, sc)),
                             columns=p.fmt))
        candidates.append(cand)
    return jobs, candidates


_FIXED_CACHE: dict = {}


def _fixed_caster(key, fixed):
    # one drive's parked cars and standing people: built once per worker process
    if key not in _FIXED_CACHE:
        if len(_FIXED_CACHE) > 4:
            _FIXED_CACHE.clear()
        v, f, rf, owner = object_meshes(*fixed)
        _FIXED_CACHE[key] = (RayCaster(v, f), rf, owner)
    return _FIXED_CACHE[key]


# The annotated box is the object's size; its mesh is this much smaller on every side
# but the bottom (metres), so range noise (2 cm) and localization noise (a few cm) keep
# the object's points inside its box, as human annotators leave a small margin.
BOX_MARGIN = 0.06


@lru_cache(maxsize=8192)
def _object_mesh(shape, l, w, h):
    # an object keeps its size over a drive, so its mesh is built once per worker
    m = BOX_MARGIN
    return meshes.object_mesh(shape, l - 2 * m, w - 2 * m, h - m)


def object_meshes(shapes, poses, sizes, refl):
    """One mesh (local frame) of all objects.

    Returns
    -------
    vertices (V, 3), faces (F, 3), reflectivity (F,) float32, owner (F,) int: the
    object each face belongs to
    """
    parts, rf, owner = [], [], []
    for k, (shape, (x, y, z, yaw), (l, w, h), r) in enumerate(zip(shapes, poses, sizes, refl)):
        v, f = _object_mesh(shape, float(l), float(w), float(h))
        c, s = np.cos(yaw), np.sin(yaw)
        vw = np.empty_like(v)
        vw[:, 0] = x + c * v[:, 0] - s * v[:, 1]
        vw[:, 1] = y + s * v[:, 0] + c * v[:, 1]
        vw[:, 2] = z + v[:, 2]
        parts.append((vw, f))
        rf.append(meshes.face_reflectivity(shape, len(f), r))
        owner.append(np.full(len(f), k, np.int64))
    v, f = meshes.merge(parts)
    if not rf:
        return v, f, np.zeros(0, np.float32), np.zeros(0, np.int64)
    return v, f, np.concatenate(rf), np.concatenate(owner)


def points_in_boxes(points, poses, sizes) -> np.ndarray:
    """Number of points (N, 3) inside each box (K) given as centre-bottom pose + size.

    poses : (K, 4) x y z yaw, z the ground under the centre (the box's bottom)
    sizes : (K, 3) l w h
    A point on a face counts as inside (as the SDKs' ``points_in_box``).
    """
    counts = np.zeros(len(poses), np.int64)
    if not len(points) or not len(poses):
        return counts
    # only the points within a box's circumscribed circle need the exact test
    tree = cKDTree(points[:, :2])
    radius = 0.5 * np.hypot(sizes[:, 0], sizes[:, 1]) + 1e-6
    near = tree.query_ball_point(poses[:, :2], radius)
    box = np.repeat(np.arange(len(poses)), [len(n) for n in near])
    if not len(box):
        return counts
    pt = np.concatenate([np.asarray(n, np.int64) for n in near])
    d = points[pt] - poses[box, :3]
    d[:, 2] -= sizes[box, 2] / 2
    c, s = np.cos(poses[box, 3]), np.sin(poses[box, 3])
    u = c * d[:, 0] + s * d[:, 1]
    v = -s * d[:, 0] + c * d[:, 1]
    inside = (np.abs(u) <= sizes[box, 0] / 2) & (np.abs(v) <= sizes[box, 1] / 2) & (np.abs(d[:, 2]) <= sizes[box, 2] / 2)
    return np.bincount(box[inside], minlength=len(poses)).astype(np.int64)


def cast_frame(job: FrameJob):
    """Cast one scan; also say which object each point hit.

    Returns
    -------
    points (N, 3) sensor frame, intensity (N,), ring (N,), and ``source`` (N,) int: for
    each point, -1 if it hit the static world, else the index of the object it hit in
    ``job.fixed`` (0..F-1) or ``job.moving`` (F..F+M-1)
    """
    static, static_refl = _static_caster(job.fmt, job.seed, job.district)
    fixed, fixed_refl, fixed_owner = _fixed_caster(job.fixed_key, job.fixed)
    v, f, rf, owner = object_meshes(*job.moving)
    rng = np.random.default_rng(job.noise_seed)
    pts, inten, ring, (which, prim) = scan(job.spec, [static, fixed, RayCaster(v, f)],
                                           [static_refl, fixed_refl, rf], job.sensor_true[:3, 3],
                                           job.sensor_true[:3, :3], rng, labels=True)
    source = np.full(len(pts), -1, np.int64)
    source[which == 1] = fixed_owner[prim[which == 1]]
    source[which == 2] = owner[prim[which == 2]] + len(job.fixed[0])
    return pts, inten, ring, source


def render_frame(job: FrameJob):
    """Cast one scan, write its ``.bin`` file, and count points in the candidate boxes.

    Returns
    -------
    n_points : int
    counts : ndarray (C,) int, points inside each candidate box (float32 points, as the
        SDKs read them)
    """
    pts, inten, ring, _ = cast_frame(job)
    last = np.ones(len(pts)) if job.columns == "lyft" else ring.astype(np.float64)
    arr = np.concatenate([pts, inten[:, None], last[:, None]], 1).astype(np.float32)
    Path(job.path).parent.mkdir(parents=True, exist_ok=True)
    arr.tofile(job.path)
    counts = np.zeros(len(job.cand_poses), np.int64)
    if len(counts):
        # boxes are written through the logged pose exactly as the points are (tables.py),
        # so counting in the true frame is counting what the SDKs will see
        pw = arr[:, :3].astype(np.float64) @ job.sensor_true[:3, :3].T + job.sensor_true[:3, 3]
        counts = points_in_boxes(pw, job.cand_poses, job.cand_sizes)
    return len(pts), counts
