"""Seed labels: MODEST's unsupervised boxes of mobile objects, one frame at a time.

Per frame (:func:`seeds_for_frame`), in the paper's order, with one ground plane
shared by every step:

1. ground plane: seeded RANSAC on the low points of the authors' fit rectangle
   (|x| < 70 m, |y| < 20 m; :func:`~modest_bench.reference.ground.fit_ground_plane`);
   points inside that rectangle less than 0.05 m above it are removed; only points
   with x in (-70, 70], y in (-40, 40] are clustered (the authors' ``limit_range``);
2. graph: mutual K-NN (K = 70) within r' = 2 m, edge weight ``|tau_p - tau_q|``
   (MODEST) or the Euclidean distance (MODEST-PP);
3. DBSCAN on the graph (eps 0.1 MODEST, 1.0 MODEST-PP; min_samples 10);
4. MODEST only: drop clusters whose 20th percentile of tau exceeds 0.7;
5. common sense: >= 10 points, highest point > 0.5 m and lowest < 1.0 m above the
   ground, and (after fitting) box volume in [0.5, 120] m^3;
6. L-shape box per cluster (closeness criterion), bottom at the lowest scan point
   (ground included) inside its footprint;
7. BEV NMS at IoU 0.1, more points first (:func:`~modest_bench.reference.filters.seed_nms`);
8. keep boxes whose centre projects into the front camera.

:func:`generate_seeds` runs this over a split and writes ``OUT/ID.txt`` (KITTI labels,
camera frame, type ``Dynamic``, 15 fields) and ``OUT/manifest.json``::

    {"kind": "modest-bench seeds", "version": 1, "variant": "modest", "split": "train",
     "params": {...every SeedParams field...}, "pp_manifest_sha256": "...",
     "data_meta_sha256": "...", "frames": {"000123": 4, ...},   # frame -> seeds written
     "skipped": {"000007": "no PP score (...)"}, "complete": true}

Resuming: a rerun whose variant, split, parameters, PP-score parameters and dataset
``meta.json`` match the manifest keeps the frames already written and computes the
rest; if any of them changed, every old label file is removed first (the manifest
goes first, so a half-wiped folder is never trusted) and all frames are redone.

Skipped frames (documented, never silent): frames without a PP score (the PP step
skips frames with fewer than 2 traversals), empty scans, and scans without enough low
points near the car to fit a ground plane. They get *no* label file and are listed,
with the reason, in the manifest's ``skipped``: an empty file would claim "no objects
here" and teach a detector that the frame is empty. NaN coordinates or PP scores of
the wrong length are errors naming the frame.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, fields, replace
from functools import partial
from pathlib import Path

import numpy as np

from modest_bench.converters.fov import VIEW_RULES, data_rule
from modest_bench.dataset import Dataset
from modest_bench.errors import ConfigError, ContractError, DataError, check_param
from modest_bench.executors import map_frames
from modest_bench.geometry import lidar_to_labels
from modest_bench.io_utils import read_json_if_exists, write_json
from modest_bench.kitti import FRAME_ID_RE, write_labels

from . import box_fit, cluster, filters, ground, graph

SEEDS_VERSION = 1
MANIFEST = "manifest.json"
VARIANTS = ("modest", "modest-pp")
BOX_BOTTOMS = ("scan", "plane")
#: SeedParams overrides that restore modest-bench's choices before the authors' code
#: was the reference (issue 13): 30 m fit disc, ground removed everywhere, every point
#: clustered, bottoms at min(plane, lowest cluster point)
LEGACY = {"ground_radius": 30.0, "ground_x_max": None, "ground_y_max": None, "ground_in_region_only": False,
          "cluster_x_max": None, "cluster_y_max": None, "box_bottom": "plane"}


@dataclass(frozen=True)
class SeedParams:
    """Every parameter of seed generation (defaults: MODEST on Lyft, PROTOCOL.md).

    Use :meth:`for_variant` for the two variants' presets. Lengths in metres.
    """

    # ground plane
    ground_z_max: float = ground.Z_MAX_LYFT
    ground_radius: float | None = None  # None: the rectangle only (ours before: a 30 m disc)
    ground_x_max: float | None = ground.X_MAX
    ground_y_max: float | None = ground.Y_MAX
    ground_in_region_only: bool = True  # remove ground only inside the fit rectangle (authors)
    ground_iterations: int = ground.ITERATIONS
    ground_threshold: float = ground.THRESHOLD
    ground_margin: float = ground.GROUND_MARGIN
    # points clustered: x in (-x_max, x_max], y in (-y_max, y_max] (None: all)
    cluster_x_max: float | None = 70.0
    cluster_y_max: float | None = 40.0
    # graph and DBSCAN
    knn: int = graph.K
    graph_radius: float = graph.RADIUS
    weight: str = "pp"
    eps: float = cluster.EPS_MODEST
    min_samples: int = cluster.MIN_SAMPLES
    # PP cluster filter
    pp_filter: bool = True
    pp_percentile: float = cluster.ALPHA_PERCENTILE
    pp_gamma: float = cluster.GAMMA
    # common sense
    min_points: int = filters.MIN_POINTS
    min_volume: float = filters.VOLUME_RANGE[0]
    max_volume: float = filters.VOLUME_RANGE[1]
    min_max_height: float = filters.MIN_MAX_HEIGHT
    max_min_height: float = filters.MAX_MIN_HEIGHT
    # boxes
    d0: float = box_fit.D0
    angle_step_deg: float = box_fit.ANGLE_STEP_DEG
    edge_choice: str = "point"
    box_bottom: str = "scan"  # "scan": lowest scan point in the footprint (authors); "plane"
    nms_iou: float = filters.NMS_IOU
    fov: bool = True
    #: which boxes are in the camera view: the authors' ``centre`` test, ``label_2`` (the
    #: data's ``label_2_rule``) or one of :data:`~modest_bench.converters.fov.RULES`
    fov_rule: str = "centre"
    # randomness (RANSAC)
    seed: int = 0

    def __post_init__(self):
        owner = "SeedParams"
        check_param("weight", self.weight, self.weight in graph.WEIGHTS, f"one of {graph.WEIGHTS}", owner)
        check_param("edge_choice", self.edge_choice, self.edge_choice in box_fit.EDGE_CHOICES,
                    f"one of {box_fit.EDGE_CHOICES}", owner)
        check_param("box_bottom", self.box_bottom, self.box_bottom in BOX_BOTTOMS, f"one of {BOX_BOTTOMS}", owner)
        check_param("fov_rule", self.fov_rule, self.fov_rule in VIEW_RULES, f"one of {VIEW_RULES}", owner)
        for name in ("ground_threshold", "graph_radius", "eps", "d0", "angle_step_deg"):
            v = getattr(self, name)
            check_param(name, v, isinstance(v, (int, float)) and v > 0, "a float in (0, inf)", owner)
        for name in ("ground_radius", "ground_x_max", "ground_y_max", "cluster_x_max", "cluster_y_max"):
            v = getattr(self, name)
            check_param(name, v, v is None or (isinstance(v, (int, float)) and v > 0),
                        "a float in (0, inf) or None", owner)
        for name in ("ground_iterations", "knn", "min_samples", "min_points"):
            v = getattr(self, name)
            check_param(name, v, isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= 1,
                        "an int >= 1", owner)
        check_param("nms_iou", self.nms_iou, 0 <= self.nms_iou <= 1, "a float in [0, 1]", owner)
        check_param("pp_percentile", self.pp_percentile, 0 <= self.pp_percentile <= 100,
                    "a float in [0, 100]", owner)
        check_param("max_volume", self.max_volume, self.max_volume >= self.min_volume >= 0,
                    "a float >= min_volume >= 0", owner)

    @property
    def needs_pp(self) -> bool:
        return self.pp_filter or self.weight == "pp"

    @classmethod
    def for_variant(cls, variant: str = "modest", **overrides) -> "SeedParams":
        """MODEST (PP-weighted graph, eps 0.1, PP filter) or MODEST-PP (Euclidean graph,
        eps 1.0, no PP anywhere), then ``overrides`` (unknown names are rejected)."""
        check_param("variant", variant, variant in VARIANTS, f"one of {VARIANTS}", "seeds")
        base = cls() if variant == "modest" else cls(weight="euclidean", eps=cluster.EPS_MODEST_PP,
                                                      pp_filter=False)
        return replace(base, **_checked(overrides))

    def to_dict(self) -> dict:
        d = asdict(self)
        if d["fov_rule"] == "centre":  # absent, so seeds from before it stay valid
            del d["fov_rule"]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "SeedParams":
        return cls(**_checked(d))


def _checked(d: dict) -> dict:
    names = {f.name for f in fields(SeedParams)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise ConfigError(f"unknown seed parameter(s) {', '.join(map(repr, unknown))}; "
                          f"known: {', '.join(sorted(names))}")
    return dict(d)


def cluster_range_mask(points, p: SeedParams) -> np.ndarray:
    """(N,) bool: x in (-cluster_x_max, cluster_x_max], y in (-cluster_y_max, cluster_y_max]
    (the authors' half-open ``limit_range``; None: unbounded)."""
    pts = np.asarray(points)
    ok = np.ones(len(pts), bool)
    for axis, lim in ((0, p.cluster_x_max), (1, p.cluster_y_max)):
        if lim is not None:
            ok &= (pts[:, axis] > -lim) & (pts[:, axis] <= lim)
    return ok


def ground_and_clustered(pts, p: SeedParams, fast: bool = True):
    """Step 1: the frame's plane, every point's height above it, and the indices of the
    points that are clustered (not ground, inside the cluster range)."""
    plane = ground.fit_ground_plane(pts, z_max=p.ground_z_max, radius=p.ground_radius,
                                    iterations=p.ground_iterations, threshold=p.ground_threshold,
                                    seed=p.seed, fast=fast, x_max=p.ground_x_max, y_max=p.ground_y_max)
    height = ground.height_above_plane(pts, plane)
    region = (p.ground_x_max, p.ground_y_max) if p.ground_in_region_only else (None, None)
    keep = ground.remove_ground(pts, plane, p.ground_margin, *region) & cluster_range_mask(pts, p)
    return plane, height, np.flatnonzero(keep)


def boxes_from_clusters(obj, obj_h, obj_tau, labels, plane, p: SeedParams, fast: bool = True,
                        info: dict | None = None, scan=None):
    """From DBSCAN labels of the above-ground points to ranked seed boxes: PP cluster
    filter, common-sense rules, L-shape fitting, NMS by cluster size (no FOV filter).
    ``scan`` is the whole scan (ground included), needed for ``box_bottom="scan"``.

    Returns (boxes (K, 7), points per box (K,)); ``info`` gets the counts after each step.
    """
    info = {} if info is None else info
    members = cluster.cluster_members(labels)
    info["n_clusters"] = len(members)
    if p.pp_filter:
        keep = cluster.pp_cluster_filter(labels, obj_tau, p.pp_percentile, p.pp_gamma)
        members = [m for m, k in zip(members, keep) if k]
    info["after_pp_filter"] = len(members)

    # the cheap common-sense rules first, so boxes are fitted only where they can survive
    n_pts = np.array([len(m) for m in members], np.int64)
    low, high = filters.cluster_heights(obj_h, members) if members else (np.zeros(0), np.zeros(0))
    pre = (n_pts >= p.min_points) & (high > p.min_max_height) & (low < p.max_min_height)
    members = [m for m, k in zip(members, pre) if k]
    n_pts, low, high = n_pts[pre], low[pre], high[pre]
    boxes = box_fit.fit_boxes(obj, members, plane, d0=p.d0, step_deg=p.angle_step_deg,
                              edge_choice=p.edge_choice, fast=fast)
    if p.box_bottom == "scan" and len(boxes):
        if scan is None:
            raise ValueError("boxes_from_clusters: box_bottom='scan' needs the whole scan")
        boxes = box_fit.with_bottoms(boxes, box_fit.footprint_bottoms(scan, boxes, fast=fast))
    sane = filters.common_sense_mask(n_pts, boxes, low, high, p.min_points, (p.min_volume, p.max_volume),
                                     p.min_max_height, p.max_min_height)
    boxes, n_pts = boxes[sane], n_pts[sane]
    info["after_common_sense"] = len(boxes)

    keep = filters.seed_nms(boxes, n_pts, p.nms_iou)
    boxes, n_pts = boxes[keep], n_pts[keep]
    info["after_nms"] = len(boxes)
    return boxes, n_pts


# ----------------------------------------------------------------------------- one frame
def seeds_for_frame(points, tau, calib, image_size, params: SeedParams | dict | None = None,
                    fast: bool = True):
    """Seed boxes of one scan.

    Parameters
    ----------
    points : ndarray of shape (N, 3+), metres, KITTI LiDAR frame (extra columns ignored)
    tau : ndarray of shape (N,) in [0, 1], or None
        PP score per point, aligned with ``points``; required unless the parameters use
        no PP (MODEST-PP).
    calib : modest_bench.kitti.Calib
    image_size : (width, height), pixels
        For the front-camera FOV filter (ignored when ``params.fov`` is False).
    params : SeedParams, dict of its fields, or None (MODEST defaults)
    fast : bool
        numba kernels (True) or the NumPy/SciPy/sklearn references; same boxes.

    Returns
    -------
    boxes : ndarray of shape (K, 7), float64
        LiDAR boxes ``x y z l w h yaw`` (centre), ``l >= w``, in NMS rank order.
    info : dict
        ``plane`` (a, b, c, d), ``n_points``, ``n_points_above_ground``, ``n_clusters`` and
        the clusters left after each step: ``after_pp_filter``, ``after_common_sense``,
        ``after_nms``, ``after_fov``; ``n_points_per_seed`` (K,).

    Raises
    ------
    DataError
        Non-finite points or tau, tau of the wrong length or missing, or no ground plane.
    """
    p = params if isinstance(params, SeedParams) else SeedParams.from_dict(params or {})
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise DataError(f"points must be an array of shape (N, 3+), got {pts.shape}")
    pts = np.ascontiguousarray(pts[:, :3], dtype=np.float64)
    bad = ~np.isfinite(pts).all(1)
    if bad.any():
        raise DataError(f"point {int(np.flatnonzero(bad)[0])} has non-finite coordinates")
    if p.needs_pp:
        if tau is None:
            raise DataError("the MODEST variant needs PP scores (tau), got None")
        tau = np.asarray(tau, np.float64).reshape(-1)
        if len(tau) != len(pts):
            raise DataError(f"{len(tau)} PP scores for {len(pts)} points")
        if not np.isfinite(tau).all():
            raise DataError(f"PP score of point {int(np.flatnonzero(~np.isfinite(tau))[0])} is not finite")
    else:
        tau = None

    plane, height, above = ground_and_clustered(pts, p, fast)
    info = {"plane": plane.tolist(), "n_points": len(pts), "n_points_above_ground": len(above)}
    obj, obj_h = pts[above], height[above]
    obj_tau = tau[above] if tau is not None else None

    g = graph.mutual_knn_graph(obj, obj_tau, k=p.knn, radius=p.graph_radius, weight=p.weight, fast=fast)
    labels = cluster.dbscan_graph(g, eps=p.eps, min_samples=p.min_samples, fast=fast)
    boxes, n_pts = boxes_from_clusters(obj, obj_h, obj_tau, labels, plane, p, fast, info, scan=pts)
    if p.fov and len(boxes):
        inside = filters.fov_mask(boxes, calib, image_size, p.fov_rule)
        boxes, n_pts = boxes[inside], n_pts[inside]
    info["after_fov"] = len(boxes)
    info["n_points_per_seed"] = n_pts.tolist()
    return boxes, info


# ----------------------------------------------------------------------------- a split
def _sha256_bytes(b: bytes) -> str:
    return hashlib.sha256(b).hexdigest()


def _file_sha256(path: Path) -> str | None:
    return _sha256_bytes(path.read_bytes()) if path.is_file() else None


def _pp_manifest(ds: Dataset):
    from .pp_score import read_manifest

    return read_manifest(ds.root)


def _pp_identity(manifest: dict) -> str:
    """Hash of what the PP scores depend on (version + params), not of run bookkeeping
    such as ``last_run``, which changes on every rerun."""
    ident = {"version": manifest.get("version"), "params": manifest.get("params")}
    return _sha256_bytes(json.dumps(ident, sort_keys=True).encode())


def _frame_job(root: str, out: str, params: dict, frame_id: str):
    """Seeds of one frame, written to OUT/ID.txt. Returns (frame, n_seeds or None, reason)."""
    ds = Dataset(root)
    p = SeedParams.from_dict(params)
    try:
        pts = ds.points(frame_id)
        if not len(pts):
            return frame_id, None, "empty scan"
        tau = None
        if p.needs_pp:
            from .pp_score import load_pp_score

            tau = load_pp_score(ds.root, frame_id)
        calib = ds.calib(frame_id)
        image_size = ds.image_size(frame_id)
        try:
            boxes, _ = seeds_for_frame(pts, tau, calib, image_size, p)
        except DataError as e:
            if "cannot fit a ground plane" in str(e):
                return frame_id, None, f"no ground plane ({e})"
            raise
    except DataError as e:
        msg = str(e)
        raise DataError(msg if msg.startswith(f"frame {frame_id}") else f"frame {frame_id}: {msg}") from None
    write_labels(Path(out) / f"{frame_id}.txt",
                 lidar_to_labels(boxes, calib, type="Dynamic", image_size=image_size))
    return frame_id, len(boxes), None


def _label_files(out: Path):
    return [f for f in out.glob("*.txt") if FRAME_ID_RE.match(f.stem)]


def _prepare_out(out: Path, identity: dict, overwrite: bool) -> dict:
    """Return the manifest to continue from (``frames``/``skipped`` of a matching run)."""
    path = out / MANIFEST
    old = None
    if path.is_file():
        try:
            old = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise ContractError(f"not valid JSON ({e.msg})", path) from None
        if old.get("kind") != identity["kind"]:
            raise ConfigError(f"{out} holds a manifest.json that is not a seeds manifest; "
                              f"choose another --out")
    elif out.is_dir() and any(out.iterdir()):
        # --overwrite deletes only what seeds wrote, proven by its manifest (io_utils.owned)
        raise ConfigError(f"{out} exists, is not empty and is not a seeds folder (no seeds "
                          f"manifest.json); choose another --out")
    same = old is not None and all(old.get(k) == v for k, v in identity.items())
    if same and not overwrite:
        return {**identity, "frames": old.get("frames", {}), "skipped": old.get("skipped", {}),
                "complete": False}
    # stale or overwritten: the manifest goes first, so a half-wiped folder is never trusted
    path.unlink(missing_ok=True)
    for f in _label_files(out) if out.is_dir() else []:
        f.unlink()
    return {**identity, "frames": {}, "skipped": {}, "complete": False}


def generate_seeds(data, out, variant: str = "modest", split: str = "train", workers: int | None = None,
                   executor: str = "local", ray_address: str | None = None, overwrite: bool = False,
                   seed: int = 0, progress: bool = True, fast: bool = True, frames=None, **params) -> Path:
    """Seed labels for every frame of a split (see the module docstring for the layout).

    Parameters
    ----------
    data : path of a converted dataset
    out : path of the label folder to write (created if needed)
    variant : {"modest", "modest-pp"}
    split : {"train", "test", "val"}
    workers, executor, ray_address : see :func:`modest_bench.executors.map_frames`
    overwrite : bool
        Redo every frame even if the manifest matches; also allows writing into a
        folder that has files but no seeds manifest (its label files are removed).
    seed : int
        RANSAC seed (every frame uses it: same inputs, same seeds).
    progress : bool
        tqdm progress bar.
    fast : bool
        numba kernels (True) or the references (same output, slower).
    frames : list of str, optional
        Only these frames of the split (e.g. the frames that have PP scores, to compare
        the two variants on the same frames). Label files do not depend on which other
        frames were asked for, so this is not part of the manifest's identity.
    **params
        Any :class:`SeedParams` field. ``ground_z_max`` defaults to -1.3 m for a
        nuScenes dataset (``meta.json`` source) and -1.5 m otherwise.

    Returns
    -------
    Path of ``out``.

    Raises
    ------
    DataError
        MODEST (or any PP-using parameters) without PP scores in ``DATA/pp_score``.
    ConfigError
        Unknown or bad parameters; ``out`` is a non-seeds folder.
    """
    ds = Dataset(data)
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"{out} is a file; the seeds output must be a folder")
    if "ground_z_max" not in params:
        params["ground_z_max"] = ground.Z_MAX_NUSCENES if ds.dataset == "nuscenes" else ground.Z_MAX_LYFT
    p = SeedParams.for_variant(variant, seed=seed, **params)
    p = replace(p, fov_rule=data_rule(p.fov_rule, ds))
    split_ids = ds.split(split)
    if frames is None:
        frames = split_ids
    else:
        frames = list(frames)
        unknown = sorted(set(frames) - set(split_ids))
        if unknown:
            raise ConfigError(f"frame {unknown[0]} is not in split '{split}' of {ds.root}"
                              + (f" ({len(unknown) - 1} more)" if len(unknown) > 1 else ""))
    pp_hash, pp_skipped = None, {}
    if p.needs_pp:
        pp = _pp_manifest(ds)
        if pp is None:
            raise DataError(f"PP scores are missing in {ds.root / 'pp_score'}: the {variant} variant needs "
                            f"them (run modest-bench pp-score --data {ds.root} --split {split} first, "
                            f"or use --variant modest-pp)")
        pp_hash = _pp_identity(pp)
        pp_skipped = pp.get("skipped", {})
    identity = {"kind": "modest-bench seeds", "version": SEEDS_VERSION, "variant": variant, "split": split,
                "params": p.to_dict(), "pp_manifest_sha256": pp_hash,
                "data_meta_sha256": _file_sha256(ds.root / "meta.json")}
    manifest = _prepare_out(out, identity, overwrite)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / MANIFEST, manifest)

    todo = []
    for fid in frames:
        done = out / f"{fid}.txt"
        if done.is_file():
            # every label file left here was written under this manifest (a changed one
            # wipes them), even by a run that was killed before it could record it
            if fid not in manifest["frames"]:
                manifest["frames"][fid] = _count_lines(done)
            continue
        if fid in manifest["skipped"]:
            continue
        if fid in pp_skipped:
            manifest["skipped"][fid] = f"no PP score ({pp_skipped[fid]})"
            continue
        todo.append(fid)
    job = partial(_frame_job, str(ds.root), str(out), p.to_dict())
    try:
        results = map_frames(job, todo, workers=workers, executor=executor, ray_address=ray_address,
                             desc=f"seeds ({variant})", progress=progress)
    except BaseException:
        # frames written so far stay valid under this manifest: a rerun resumes from them
        _record_existing(out, manifest, todo)
        write_json(out / MANIFEST, manifest)
        raise
    for fid, n, reason in results:
        if n is None:
            manifest["skipped"][fid] = reason
        else:
            manifest["frames"][fid] = n
    manifest["complete"] = True
    write_json(out / MANIFEST, manifest)
    return out


def _count_lines(path: Path) -> int:
    return sum(1 for line in path.read_text().splitlines() if line.strip())


def _record_existing(out: Path, manifest: dict, todo) -> None:
    for fid in todo:
        f = out / f"{fid}.txt"
        if f.is_file():
            manifest["frames"][fid] = _count_lines(f)


def read_seeds_manifest(out) -> dict | None:
    """``OUT/manifest.json`` of a seeds folder, or None."""
    return read_json_if_exists(Path(out) / MANIFEST)
