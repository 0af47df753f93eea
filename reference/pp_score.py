"""The persistence-prior (PP) score of MODEST.

For a point q of an origin scan and the T other traversals of the same place,

    N_t(q) = number of points of traversal t within r of q   (r = 0.3 m)
    P(t)   = N_t(q) / sum_t N_t(q)
    tau(q) = H(P) / log T,   H(P) = -sum_t P(t) log P(t)      (0 log 0 = 0)

and tau(q) = 0 where every N_t(q) = 0. A point on something that is always there
(road, walls, parked-for-months cars) is seen about equally in every traversal, so
tau ~ 1; a point on a car that drove by is seen in no traversal, or in one, so tau ~ 0.

Two paths that agree (identical counts, scores to 1e-6):

* reference: every traversal aggregated into the origin's LiDAR frame
  (:func:`~modest_bench.reference.aggregate.aggregate_traversal`), one
  ``scipy.spatial.cKDTree`` each, ``query_ball_point(return_length=True)``, and the
  entropy in NumPy;
* fast: world-frame column grids (:class:`~modest_bench.reference.aggregate.RadiusIndex`),
  one per traversal sequence over every scan a run of ``chunk`` consecutive origin
  frames needs (only the points their queries can reach), built once for the run; a
  numba entropy.

On disk (DESIGN.md): ``DATA/pp_score/ID.npy`` float32 (N,), aligned with
``velodyne/ID.bin``, and ``DATA/pp_score/manifest.json``::

    {"version": 1, "params": {"radius": 0.3, "window": ..., "traversals_sha256": ...,
     "meta_sha256": ...}, "frames": {"000123": 5, ...}  # frame -> traversals used
     "skipped": {"000007": "no traversals in traversals.jsonl", ...}, "complete": true}

(frames and skipped sorted; a rerun that changes nothing rewrites the same bytes) and
``DATA/pp_score/last_run.json`` ``{"split": "train", "computed": 10, "reused": 0,
"skipped": 1}``.

A run whose ``params`` differ from the manifest's deletes the old scores before
computing anything, so a changed radius, a reconverted dataset or a new traversal index
never reuses a stale cache. With the same params a rerun skips frames already written
(every ``ID.npy`` in the folder was written under the current manifest).

Train frames without an entry in ``traversals.jsonl`` (the converter lists only frames
with >= 2 traversals), or with fewer than 2, are *skipped*: no file, listed in the
manifest's ``skipped`` with the reason, and :func:`load_pp_score` raises a
:class:`~modest_bench.errors.DataError` for them.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from functools import partial
from pathlib import Path

import numpy as np
from numba import njit

from modest_bench.dataset import Dataset, Traversal
from modest_bench.errors import ContractError, DataError, check_param
from modest_bench.executors import default_workers, map_frames
from modest_bench.io_utils import read_json_if_exists, save_npy, write_json

from .aggregate import (RadiusIndex, ScanCache, aggregate_traversal, load_scan, query_order, read_scan,
                        without_ego)

__all__ = ["PP_SCORE_VERSION", "radius_counts_reference", "radius_counts", "pp_score_reference",
           "pp_score_from_counts", "compute_pp_scores", "load_pp_score", "read_manifest", "read_last_run"]

#: bump when the numbers a given input produces change
PP_SCORE_VERSION = 1
PP_DIR = "pp_score"
MANIFEST = "manifest.json"
LAST_RUN = "last_run.json"
#: frame -> stat digest of the scans its score was computed from (resume check; run
#: bookkeeping, kept out of the manifest that others hash)
INPUTS = "inputs.json"

#: one world-frame index per sequence serves this many consecutive origin frames: more
#: frames share the build, but every extra frame adds its scans to the index
DEFAULT_CHUNK = 8

# per worker process: scans read once serve every chunk that needs them
_SCAN_CACHE = ScanCache()

#: the ego vehicle's own returns in a nuScenes scan (LiDAR frame, x forward): x in
#: [-1.15, 1.75), y in [-0.65, 0.65); the authors drop them from every traversal scan
#: (not from the scored scan itself), ``pre_compute_pp_score.py`` ``remove_center``
EGO_BOX_NUSCENES = (-1.15, 1.75, -0.65, 0.65)


def default_ego_box(ds: Dataset):
    """The ego box removed from traversal scans by default: nuScenes' car, else none."""
    return EGO_BOX_NUSCENES if ds.dataset == "nuscenes" else None


# ----------------------------------------------------------------------------- counts
def radius_counts_reference(queries, clouds, radius: float = 0.3) -> np.ndarray:
    """N_t(q) with scipy: one cKDTree per traversal cloud.

    Parameters
    ----------
    queries : ndarray of shape (M, 3), metres
    clouds : list of T ndarrays of shape (N_t, 3), metres, same frame as ``queries``
    radius : float, metres

    Returns
    -------
    ndarray of shape (M, T), int64
        Points of cloud t at distance <= radius of each query.
    """
    from scipy.spatial import cKDTree

    q = np.asarray(queries, np.float64).reshape(-1, 3)
    out = np.zeros((len(q), len(clouds)), np.int64)
    for t, cloud in enumerate(clouds):
        cloud = np.asarray(cloud, np.float64).reshape(-1, 3)
        if len(cloud) and len(q):
            out[:, t] = cKDTree(cloud).query_ball_point(q, radius, return_length=True)
    return out


def radius_counts(queries, clouds, radius: float = 0.3) -> np.ndarray:
    """N_t(q) with the column-grid fast path; same contract as :func:`radius_counts_reference`."""
    q = np.asarray(queries, np.float64).reshape(-1, 3)
    out = np.zeros((len(q), len(clouds)), np.int64)
    for t, cloud in enumerate(clouds):
        out[:, t] = RadiusIndex(cloud, radius).count(q)
    return out


# ----------------------------------------------------------------------------- entropy
def pp_score_reference(counts: np.ndarray) -> np.ndarray:
    """tau = H(N_t / sum N_t) / log T, 0 where all counts are 0 (NumPy).

    Parameters
    ----------
    counts : ndarray of shape (M, T), T >= 2, non-negative

    Returns
    -------
    ndarray of shape (M,), float64 in [0, 1]
    """
    counts = np.asarray(counts, np.float64)
    m, t = counts.shape
    if t < 2:
        raise ValueError(f"the PP score needs T >= 2 traversals, got {t}")
    total = counts.sum(axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        p = np.where(total > 0, counts / total, 0.0)
        plogp = np.where(p > 0, p * np.log(p), 0.0)
    tau = -plogp.sum(axis=1) / np.log(t)
    return np.clip(tau, 0.0, 1.0)


@njit(cache=True)
def _entropy_kernel(counts, out):
    m, t = counts.shape
    log_t = np.log(t)
    for i in range(m):
        total = 0.0
        for j in range(t):
            total += counts[i, j]
        if total <= 0:
            out[i] = 0.0
            continue
        h = 0.0
        for j in range(t):
            if counts[i, j] > 0:
                p = counts[i, j] / total
                h -= p * np.log(p)
        v = h / log_t
        out[i] = min(max(v, 0.0), 1.0)


def pp_score_from_counts(counts: np.ndarray) -> np.ndarray:
    """Numba twin of :func:`pp_score_reference`: (M, T) counts -> (M,) float64 tau."""
    counts = np.ascontiguousarray(np.asarray(counts, np.int64))
    if counts.ndim != 2 or counts.shape[1] < 2:
        raise ValueError(f"the PP score needs counts of shape (M, T >= 2), got {counts.shape}")
    out = np.zeros(len(counts), np.float64)
    if len(counts):
        _entropy_kernel(counts, out)
    return out


# ----------------------------------------------------------------------------- per frame
def pp_score_frame_reference(data: Dataset, frame_id: str, traversals, radius: float = 0.3,
                             ego_box=None) -> np.ndarray:
    """The reference PP score of one frame: aggregate each traversal into the origin's
    LiDAR frame (without the ``ego_box`` points of each traversal scan), count with
    cKDTree, normalised entropy. Returns (N,) float32."""
    xyz, pose = load_scan(data, frame_id)
    clouds = [aggregate_traversal(data, frame_id, t, origin_pose=pose, ego_box=ego_box) for t in traversals]
    counts = radius_counts_reference(np.asarray(xyz, np.float64), clouds, radius)
    return pp_score_reference(counts).astype(np.float32)


def pp_scores_chunk_fast(data: Dataset, chunk, radius: float = 0.3, cache: ScanCache | None = None,
                         ego_box=None) -> dict:
    """Fast PP scores of a run of origin frames that share their radius indexes.

    For each traversal sequence, one world-frame :class:`RadiusIndex` holds every scan of
    that sequence that any frame of the chunk needs, each point tagged with its scan;
    each frame then counts only the scans of its own traversal (``group_mask``).

    Parameters
    ----------
    chunk : list of (frame_id, list of Traversal)
    cache : ScanCache, optional
    ego_box : (x0, x1, y0, y1) or None
        Points of each traversal scan dropped first (:func:`~.aggregate.ego_mask`).

    Returns
    -------
    dict frame_id -> (N,) float32
    """
    cache = _SCAN_CACHE if cache is None else cache
    queries, orders, counts = {}, {}, {}
    for fid, travs in chunk:
        queries[fid] = read_scan(data, fid).world()
        orders[fid] = query_order(queries[fid], radius)  # shared by the frame's T indexes
        counts[fid] = np.zeros((len(queries[fid]), len(travs)), np.int64)
    # sequence -> the (frame, column, scans) that query it
    uses: dict = {}
    for fid, travs in chunk:
        for col, trav in enumerate(travs):
            uses.setdefault(trav.sequence, []).append((fid, col, trav.frames))
    for seq, jobs in uses.items():
        scan_ids = list(dict.fromkeys(s for _, _, frames in jobs for s in frames))
        position = {s: i for i, s in enumerate(scan_ids)}
        roles = {}
        for fid, _, frames in jobs:
            for s in frames:
                roles.setdefault(s, f"traversal {seq} of frame {fid}")
        # only the points the chunk's queries can reach
        index = RadiusIndex.from_scans([without_ego(cache.scan(data, s, roles[s]), ego_box) for s in scan_ids],
                                       radius,
                                       near=[queries[fid] for fid, _, _ in jobs])
        for fid, col, frames in jobs:
            # a scan listed k times (first beyond k successive marks) counts k times, as
            # the authors' concatenated traversal cloud
            listed = np.bincount([position[s] for s in frames], minlength=len(scan_ids))
            for k in range(1, int(listed.max()) + 1):
                mask = listed >= k
                counts[fid][:, col] += index.count(queries[fid], None if mask.all() else mask, orders[fid])
        del index
    return {fid: pp_score_from_counts(counts[fid]).astype(np.float32) for fid, _ in chunk}


def _run_chunk(root: str, radius: float, fast: bool, ego_box, chunk) -> list:
    """Worker: compute and write the scores of one chunk; returns [(frame, points)]."""
    data = Dataset(root)
    out_dir = data.root / PP_DIR
    chunk = [(fid, [Traversal(s, tuple(f)) for s, f in travs]) for fid, travs in chunk]
    if fast:
        scores = pp_scores_chunk_fast(data, chunk, radius, ego_box=ego_box)
    else:
        scores = {fid: pp_score_frame_reference(data, fid, travs, radius, ego_box) for fid, travs in chunk}
    done = []
    for fid, _ in chunk:
        save_npy(out_dir / f"{fid}.npy", scores[fid])
        done.append((fid, len(scores[fid])))
    return done


# ----------------------------------------------------------------------------- manifest
def _sha256(path: Path) -> str | None:
    if not path.is_file():
        return None
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


_HASH_CACHE: dict = {}


def _sha256_cached(path: Path) -> str | None:
    try:
        st = os.stat(path)
    except OSError:
        return None
    key = (str(path), st.st_size, st.st_mtime_ns)
    if key not in _HASH_CACHE:
        _HASH_CACHE.clear()
        _HASH_CACHE[key] = _sha256(path)
    return _HASH_CACHE[key]


def _window(meta: dict):
    """The aggregation window as the converter recorded it in meta.json, if it did."""
    for key in ("window", "traversal_window", "aggregation_window"):
        if key in meta:
            return meta[key]
    trav = meta.get("traversals")
    if isinstance(trav, dict):
        for key in ("window", "window_m"):
            if key in trav:
                return trav[key]
    return None


def _params(data: Dataset, radius: float, ego_box=None, max_traversals=None) -> dict:
    return {"radius": float(radius), "window": _window(data.meta),
            "ego_box": None if ego_box is None else [float(v) for v in ego_box],
            "max_traversals": None if max_traversals is None else int(max_traversals),
            "traversals_sha256": _sha256_cached(data.root / "traversals.jsonl"),
            "meta_sha256": _sha256_cached(data.root / "meta.json")}


def read_manifest(data) -> dict | None:
    """The ``pp_score/manifest.json`` of a dataset, or None when there is none."""
    return read_json_if_exists(Path(data) / PP_DIR / MANIFEST)


def _scans_digest(data: Dataset, fid: str, travs, stats: dict) -> str:
    """Digest of (size, mtime_ns) of the frame's scan and of every traversal scan."""
    rows = []
    for f in [fid, *(g for t in travs for g in t.frames)]:
        if f not in stats:
            try:
                st = os.stat(data.path("velodyne", f, ".bin"))
                stats[f] = [st.st_size, st.st_mtime_ns]
            except OSError:
                stats[f] = None
        rows.append([f, stats[f]])
    return hashlib.sha256(json.dumps(rows).encode()).hexdigest()


def _npy_fits(path: Path, scan: Path) -> bool:
    """A cached score file is reused only when its header says float32 (N,) with N the
    points of its scan (read from the headers alone)."""
    try:
        with open(path, "rb") as f:
            version = np.lib.format.read_magic(f)
            read = {(1, 0): np.lib.format.read_array_header_1_0,
                    (2, 0): np.lib.format.read_array_header_2_0}.get(version)
            if read is None:
                return False
            shape, fortran, dtype = read(f)
            data_start = f.tell()
        points = os.path.getsize(scan) // 16
    except (OSError, ValueError):
        return False
    return (dtype == np.float32 and shape == (points,) and not fortran
            and os.path.getsize(path) == data_start + 4 * points)


def _wipe(out_dir: Path) -> None:
    # the manifest goes first: a folder without one is never trusted
    (out_dir / MANIFEST).unlink(missing_ok=True)
    for p in out_dir.glob("*.npy"):
        p.unlink()


# ----------------------------------------------------------------------------- public
def compute_pp_scores(data, split: str = "train", radius: float = 0.3, workers: int | None = None,
                      executor: str = "local", ray_address: str | None = None, overwrite: bool = False,
                      fast: bool = True, chunk: int = DEFAULT_CHUNK, progress: bool = True,
                      ego_box="auto", max_traversals: int | None = None) -> Path:
    """PP score of every frame of a split, cached in ``DATA/pp_score/``.

    Parameters
    ----------
    data : path
        A converted dataset (``modest-bench convert``).
    split : str
        ImageSets split whose frames are scored (``train``; the traversal index lists
        train frames only).
    radius : float
        r in metres (0.3 in the paper).
    workers, executor, ray_address
        See :func:`modest_bench.executors.map_frames`. Local processes and Ray give
        identical files.
    overwrite : bool
        Recompute every frame even when the cache matches.
    fast : bool
        The column-grid path (default) or the cKDTree reference; the two agree.
    chunk : int
        Consecutive origin frames of a sequence that share one index per traversal
        sequence (fast path).
    ego_box : "auto", (x0, x1, y0, y1) or None
        LiDAR-frame box whose points are dropped from every traversal scan ("auto":
        :data:`EGO_BOX_NUSCENES` for nuScenes data, as the authors do, else None).
    max_traversals : int >= 2 or None
        Use only the first this many traversals of each frame (the authors'
        ``limit_traversals``; paper Fig. 6); None: all.

    Returns
    -------
    Path
        ``DATA/pp_score``.

    Raises
    ------
    DataError
        A scan or pose that cannot be used (missing, empty, NaN); names the frame. Scores
        finished before the error stay valid and are reused on the next run.
    """
    owner = "compute_pp_scores"
    check_param("radius", radius, isinstance(radius, (int, float)) and math.isfinite(radius)
                and radius > 0, "a float in (0, inf)", owner)
    check_param("chunk", chunk, isinstance(chunk, int) and chunk >= 1, "an int >= 1", owner)
    check_param("max_traversals", max_traversals, max_traversals is None or
                (isinstance(max_traversals, int) and not isinstance(max_traversals, bool) and max_traversals >= 2),
                "an int >= 2 or None", owner)
    ds = Dataset(data)
    if isinstance(ego_box, str) and ego_box == "auto":
        ego_box = default_ego_box(ds)
    elif ego_box is not None:
        ego_box = tuple(float(v) for v in ego_box)
        check_param("ego_box", ego_box, len(ego_box) == 4 and ego_box[0] < ego_box[1] and ego_box[2] < ego_box[3],
                    "(x0, x1, y0, y1) with x0 < x1, y0 < y1, or None", owner)
    ids = ds.split(split)
    traversals = ds.traversals
    frames = ds.frames
    out_dir = ds.root / PP_DIR
    params = _params(ds, radius, ego_box, max_traversals)

    old = read_manifest(ds.root)
    if overwrite or old is None or old.get("version") != PP_SCORE_VERSION or old.get("params") != params:
        _wipe(out_dir)
        old = None
    manifest = {"version": PP_SCORE_VERSION, "params": params,
                "frames": dict(old.get("frames", {})) if old else {},
                "skipped": dict(old.get("skipped", {})) if old else {}, "complete": False}
    out_dir.mkdir(parents=True, exist_ok=True)
    for stale in out_dir.glob(".*.tmp*"):  # what a killed run's atomic writes left
        stale.unlink(missing_ok=True)
    write_json(out_dir / MANIFEST, manifest)

    todo, skipped, reused = [], {}, 0
    old_inputs = (read_json_if_exists(out_dir / INPUTS) or {}) if old else {}
    inputs, stats = dict(old_inputs), {}
    for fid in ids:
        travs = traversals.get(fid)
        if travs and max_traversals is not None:
            travs = travs[:max_traversals]
        if not travs:
            skipped[fid] = "no traversals in traversals.jsonl"
        elif len(travs) < 2:
            skipped[fid] = f"{len(travs)} traversal (the PP score needs >= 2)"
        else:
            inputs[fid] = _scans_digest(ds, fid, travs, stats)
            # written under these very params (any other run wiped the folder first), from
            # the same scans, and its header fits the scan
            if (old_inputs.get(fid) == inputs[fid]
                    and _npy_fits(out_dir / f"{fid}.npy", ds.path("velodyne", fid, ".bin"))):
                manifest["frames"][fid] = len(travs)
                reused += 1
            else:
                (out_dir / f"{fid}.npy").unlink(missing_ok=True)  # never left to pass as new
                todo.append((fid, [(t.sequence, list(t.frames)) for t in travs]))
    # recorded before computing: a killed run's scores are reusable on the next run
    write_json(out_dir / INPUTS, dict(sorted(inputs.items())))
    for fid in skipped:
        manifest["frames"].pop(fid, None)

    # consecutive frames of a sequence go together, so they share their indexes
    def order_key(item):
        row = frames.get(item[0], {})
        return (str(row.get("sequence", "")), float(row.get("timestamp", 0) or 0), item[0])

    todo.sort(key=order_key)
    size = chunk if fast else 1
    # fewer frames than workers x chunk: smaller runs, so that every worker has one
    # (each run builds its own indexes, so runs are not made smaller than needed)
    n_workers = default_workers() if workers is None else max(int(workers), 1)
    if executor == "local" and len(todo) < n_workers * size:
        size = max(1, math.ceil(len(todo) / n_workers))
    chunks, current, current_seq = [], [], None
    for item in todo:
        seq = frames.get(item[0], {}).get("sequence")
        if current and (seq != current_seq or len(current) >= size):
            chunks.append(current)
            current = []
        current.append(item)
        current_seq = seq
    if current:
        chunks.append(current)

    fn = partial(_run_chunk, str(ds.root), float(radius), bool(fast), ego_box)
    results = map_frames(fn, chunks, workers=workers, executor=executor, ray_address=ray_address,
                         desc=f"pp-score (runs of <= {size} frames)", progress=progress, weight=len)
    n_trav = {fid: len(t) for fid, t in todo}
    for done in results:
        for fid, _ in done:
            manifest["frames"][fid] = n_trav[fid]
    manifest["skipped"].update(skipped)
    # sorted, and the run's bookkeeping kept apart: the same scores give the same bytes,
    # so whoever hashes the manifest (self-training, seeds) sees no change on a rerun
    manifest["frames"] = dict(sorted(manifest["frames"].items()))
    manifest["skipped"] = dict(sorted(manifest["skipped"].items()))
    manifest["complete"] = True
    write_json(out_dir / MANIFEST, manifest)
    write_json(out_dir / LAST_RUN, {"split": split, "computed": sum(len(d) for d in results),
                                    "reused": reused, "skipped": len(skipped)})
    return out_dir


def read_last_run(data) -> dict | None:
    """What the last :func:`compute_pp_scores` did (``computed``, ``reused``, ``skipped``
    frame counts and the ``split``), or None."""
    path = Path(data) / PP_DIR / LAST_RUN
    return json.loads(path.read_text()) if path.is_file() else None


def load_pp_score(data, frame_id: str) -> np.ndarray:
    """The cached PP score of one frame.

    Returns
    -------
    ndarray of shape (N,), float32 in [0, 1], aligned with ``velodyne/ID.bin``

    Raises
    ------
    DataError
        No scores computed, the frame was skipped (no traversals), or the cache is stale
        (``traversals.jsonl`` or ``meta.json`` changed since).
    ContractError
        The file does not match its scan (length, dtype, range).
    """
    ds = Dataset(data)
    manifest = read_manifest(ds.root)
    if manifest is None:
        raise DataError(f"frame {frame_id}: no PP scores in {ds.root / PP_DIR} "
                        f"(run modest-bench pp-score --data {ds.root})")
    params = manifest.get("params", {})
    for key, name in (("traversals_sha256", "traversals.jsonl"), ("meta_sha256", "meta.json")):
        if params.get(key) != _sha256_cached(ds.root / name):
            raise DataError(f"frame {frame_id}: the PP scores in {ds.root / PP_DIR} are stale "
                            f"({name} changed since); rerun modest-bench pp-score")
    if frame_id in manifest.get("skipped", {}):
        raise DataError(f"frame {frame_id}: no PP score ({manifest['skipped'][frame_id]})")
    path = ds.root / PP_DIR / f"{frame_id}.npy"
    if not path.is_file():
        raise DataError(f"frame {frame_id}: no PP score in {ds.root / PP_DIR} "
                        f"(run modest-bench pp-score for its split)")
    try:
        arr = np.load(path, allow_pickle=False)
    except ValueError as e:
        raise ContractError(f"not a PP score array ({e})", path) from None
    vel = ds.path("velodyne", frame_id, ".bin")
    n = os.path.getsize(vel) // 16 if vel.is_file() else None
    if arr.dtype != np.float32 or arr.ndim != 1:
        raise ContractError(f"expected float32 (N,), got {arr.dtype} {arr.shape}", path)
    if n is not None and len(arr) != n:
        raise ContractError(f"{len(arr)} scores for {n} points in {vel}", path)
    if not (np.all(np.isfinite(arr)) and (len(arr) == 0 or (arr.min() >= 0 and arr.max() <= 1))):
        raise ContractError("scores must be finite and in [0, 1]", path)
    return arr
