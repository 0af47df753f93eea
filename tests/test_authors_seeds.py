"""Seeds, PP score and pseudo-labels against the MODEST authors' own functions.

The authors' repository snapshot (``../shared/thirdparty/modest-1c088fd.tar.gz``) is
unpacked into a temporary folder and the functions under test are taken from their
files as they are (``ast``: only the named functions, classes and statements, so that
neither hydra nor their CUDA NMS extension is needed), then run beside ours on our
converted synthetic datasets. Skips when the snapshot is absent.
"""

from __future__ import annotations

import ast
import os
import shutil
import types
from pathlib import Path

import numpy as np
import pytest

from modest_bench.dataset import Dataset
from modest_bench.geometry import in_camera_fov, lidar_to_labels
from modest_bench.reference import ground
from modest_bench.reference.aggregate import ego_mask
from modest_bench.reference.pp_score import EGO_BOX_NUSCENES, compute_pp_scores, load_pp_score
from modest_bench.reference.seeds import SeedParams, cluster_range_mask, ground_and_clustered, seeds_for_frame

@pytest.fixture(scope="module")
def authors(authors_repo) -> Path:
    """The snapshot's generate_cluster_mask/ folder."""
    return authors_repo / "generate_cluster_mask"


def load(path: Path, names, **namespace) -> types.SimpleNamespace:
    """The top-level functions and classes ``names`` of one of their files, compiled in a
    namespace holding ``namespace`` (their imports)."""
    tree = ast.parse(path.read_text())
    nodes = [n for n in tree.body if isinstance(n, (ast.FunctionDef, ast.ClassDef)) and n.name in names]
    assert {n.name for n in nodes} == set(names), f"{path.name}: not all of {names} found"
    ns = {"np": np, **namespace}
    exec(compile(ast.Module(body=nodes, type_ignores=[]), str(path), "exec"), ns)
    return types.SimpleNamespace(**{n: ns[n] for n in names})


def statement(path: Path, func: str, target: str):
    """The right-hand side of ``target = ...`` inside their function ``func``, compiled."""
    tree = ast.parse(path.read_text())
    fn = next(n for n in ast.walk(tree) if isinstance(n, ast.FunctionDef) and n.name == func)
    node = next(n for n in ast.walk(fn) if isinstance(n, ast.Assign)
                and isinstance(n.targets[0], ast.Name) and n.targets[0].id == target)
    return compile(ast.Expression(node.value), str(path), "eval")


def config(authors: Path, name: str) -> dict:
    import yaml

    return yaml.safe_load((authors / "configs" / name).read_text())


def pcu(authors):
    from sklearn.linear_model import RANSACRegressor

    return load(authors / "utils" / "pointcloud_utils.py",
                ["estimate_plane", "above_plane", "distance_to_plane", "get_lowest_point_rect", "is_within_fov"],
                RANSACRegressor=RANSACRegressor)


def calibration(authors):
    return load(authors / "utils" / "kitti_util.py", ["Calibration", "inverse_rigid_trans"], os=os).Calibration


def frames_of(data, n=4):
    ds = Dataset(data)
    train = [f for f in ds.split("train") if len(ds.traversals.get(f, [])) >= 2]
    return ds, train[:: max(1, len(train) // n)][:n]


def with_far_points(pts, seed=0):
    """The scan plus points out to 100 m and exactly on the range edges."""
    rng = np.random.default_rng(seed)
    far = np.column_stack([rng.uniform(-100, 100, (2000, 2)), rng.uniform(-2, 2, 2000), np.zeros(2000)])
    edges = np.array([[x, y, 0.5, 0] for x in (-70, -69.999, 70, 70.001, 0) for y in (-40, -20, 20, 40, 40.001, 0)])
    return np.vstack([pts, far, edges]).astype(np.float32)


# ----------------------------------------------------------------------------- seeds
def test_cluster_range_is_their_limit_range(authors, tiny_lyft_data):
    cfg = config(authors, "generate_mask.yaml")
    expr = statement(authors / "generate_mask.py", "main", "range_mask")
    ds, frames = frames_of(tiny_lyft_data)
    for fid in frames:
        ptc = with_far_points(ds.points(fid))
        theirs = eval(expr, {"ptc": ptc, "args": types.SimpleNamespace(limit_range=cfg["limit_range"])})
        ours = cluster_range_mask(ptc, SeedParams())
        assert 0 < ours.sum() < len(ours)
        np.testing.assert_array_equal(ours, theirs.astype(bool), err_msg=fid)


def test_ground_rule_is_their_above_plane_in_their_range(authors, tiny_lyft_data):
    """With the same plane, the points we cluster are exactly their ``plane_mask * range_mask``."""
    their = pcu(authors)
    cfg = config(authors, "generate_mask.yaml")
    est = cfg["plane_estimate"]
    expr = statement(authors / "generate_mask.py", "main", "range_mask")
    ds, frames = frames_of(tiny_lyft_data)
    p = SeedParams()
    assert (p.ground_x_max, p.ground_y_max, p.ground_margin) == (est["range"][0][1], est["range"][1][1], est["offset"])
    assert p.ground_z_max == est["max_hs"]
    for fid in frames:
        ptc = with_far_points(ds.points(fid))
        pts = ptc[:, :3].astype(np.float64)
        plane, _, clustered = ground_and_clustered(pts, p)
        plane_mask = their.above_plane(pts, plane, offset=est["offset"], only_range=est["range"])
        range_mask = eval(expr, {"ptc": ptc, "args": types.SimpleNamespace(limit_range=cfg["limit_range"])})
        final = np.flatnonzero(plane_mask * range_mask)
        np.testing.assert_array_equal(clustered, final, err_msg=fid)
        # and the rule differs from removing ground everywhere: far road points stay
        everywhere = ground.remove_ground(pts, plane, p.ground_margin)
        assert (plane_mask & ~everywhere).any()


def test_seeded_ransac_finds_their_plane(authors, tiny_lyft_data):
    """Ours is seeded RANSAC + a least-squares refit, theirs sklearn's RANSACRegressor on
    the same low points of the same rectangle. Where the road is one plane (the world's
    scans with their road points put on a known tilted plane, 1 cm noise), both find it
    within a few centimetres; on the world as it is (a crowned road, kerbs 14 cm up) the
    two planes stay within that relief and ours holds at least as many points within
    0.1 m of it."""
    their = pcu(authors)
    est = config(authors, "generate_mask.yaml")["plane_estimate"]
    ds, frames = frames_of(tiny_lyft_data)
    p = SeedParams()
    rng = np.random.default_rng(0)
    for fid in frames:
        raw = ds.points(fid)[:, :3].astype(np.float64)
        flat = raw.copy()
        road = ground.in_region(raw, p.ground_x_max, p.ground_y_max) & (raw[:, 2] < est["max_hs"])
        flat[road, 2] = -1.8 + 0.002 * flat[road, 0] - 0.001 * flat[road, 1] + rng.normal(0, 0.01, road.sum())
        for pts, med_tol, max_tol in ((flat, 0.02, 0.1), (raw, 0.1, 0.4)):
            np.random.seed(0)
            theirs = their.estimate_plane(pts, max_hs=est["max_hs"], ptc_range=est["range"])
            ours, _, _ = ground_and_clustered(pts, p)
            region = ground.in_region(pts, p.ground_x_max, p.ground_y_max) & (np.abs(pts[:, 2] - pts[:, 2].min()) < 50)
            h_ours = ground.height_above_plane(pts[region], ours)
            h_theirs = their.distance_to_plane(pts[region], theirs, directional=True)
            diff = np.abs(h_ours - h_theirs)
            assert np.median(diff) < med_tol and diff.max() < max_tol, (fid, np.median(diff), diff.max())
            assert (np.abs(h_ours) < 0.1).sum() >= 0.98 * (np.abs(h_theirs) < 0.1).sum(), fid


def test_seed_bottom_is_their_lowest_point_in_the_footprint(authors, tiny_lyft_pp):
    their = pcu(authors)
    Calibration = calibration(authors)
    ds, frames = frames_of(tiny_lyft_pp, 6)
    n = 0
    for fid in frames:
        pts = ds.points(fid)
        boxes, _ = seeds_for_frame(pts, load_pp_score(ds.root, fid), ds.calib(fid), ds.image_size(fid), SeedParams())
        if not len(boxes):
            continue
        labels = lidar_to_labels(boxes, ds.calib(fid))
        ptc_rect = Calibration(str(ds.path("calib", fid))).project_velo_to_rect(pts[:, :3].astype(np.float64))
        for k in range(len(boxes)):
            loc, (h, w, l), ry = labels.loc[k], labels.dims[k], labels.ry[k]
            bottom = their.get_lowest_point_rect(ptc_rect, loc[[0, 2]], l, w, ry)
            assert loc[1] == pytest.approx(bottom, abs=1e-5), (fid, k)
            n += 1
    assert n >= 5


# ----------------------------------------------------------------------------- pseudo-labels
def test_pseudo_label_fov_is_their_is_within_fov(authors, tiny_lyft_data):
    their = pcu(authors)
    Calibration = calibration(authors)
    ds, frames = frames_of(tiny_lyft_data, 2)
    rng = np.random.default_rng(0)
    for fid in frames:
        calib, (w, h) = ds.calib(fid), ds.image_size(fid)
        boxes = np.column_stack([rng.uniform(-30, 60, (400, 2)), rng.uniform(-2, 1, 400), rng.uniform(0.5, 6, 400),
                                 rng.uniform(0.5, 2.5, 400), rng.uniform(0.5, 3, 400), rng.uniform(-np.pi, np.pi, 400)])
        labels = lidar_to_labels(boxes, calib)
        c = Calibration(str(ds.path("calib", fid)))
        theirs = np.array([their.is_within_fov(types.SimpleNamespace(t=labels.loc[k].copy(), h=labels.dims[k][0]),
                                               c, (h, w)) for k in range(len(boxes))])
        ours = in_camera_fov(boxes, calib, (w, h))
        assert 0 < ours.sum() < len(ours)
        np.testing.assert_array_equal(ours, theirs, err_msg=fid)


# ----------------------------------------------------------------------------- PP score
def test_ego_box_is_their_remove_center(authors):
    fns = load(authors / "pre_compute_pp_score.py", ["remove_center"])
    rng = np.random.default_rng(0)
    grid = np.array([[x, y, 0.0] for x in (-1.15, -1.1501, 1.75, 1.7499, 0) for y in (-0.65, 0.65, 0.6499, -0.6501)])
    pts = np.vstack([rng.uniform(-3, 3, (5000, 3)), grid])
    np.testing.assert_array_equal(pts[ego_mask(pts, EGO_BOX_NUSCENES)], fns.remove_center(pts))


def their_pp(fns, ds, fid, travs, ego: bool):
    """Their PP of one frame on our data: traversal scans (without the car's points when
    ``ego``) and the origin in the first traversal scan's frame, cKDTree counts, entropy."""
    from scipy.spatial import cKDTree

    args = types.SimpleNamespace(max_neighbor_dist=0.3, ephe_type="entropy")
    fixed = np.linalg.inv(ds.pose(travs[0].frames[0]))
    trees = {}
    for t in travs:
        parts = []
        for f in t.frames:
            ptc = ds.points(f)[:, :3]
            if ego:
                ptc = fns.remove_center(ptc)
            m = fixed @ ds.pose(f)
            parts.append(ptc.astype(np.float64) @ m[:3, :3].T + m[:3, 3])
        trees[t.sequence] = cKDTree(np.concatenate(parts).astype(np.float32))
    m = fixed @ ds.pose(fid)
    origin = ds.points(fid)[:, :3].astype(np.float64) @ m[:3, :3].T + m[:3, 3]
    return fns.compute_ephe_score(fns.count_neighbors(origin, trees, args), args)


def test_pp_score_is_theirs_on_nuscenes_with_the_car_removed(authors, tiny_nuscenes_data, tmp_path):
    """Our nuScenes PP score (fast and reference) equals theirs with ``nusc=True``; the
    car's own returns (added here to every scan) would change it."""
    fns = load(authors / "pre_compute_pp_score.py", ["remove_center", "count_neighbors", "compute_ephe_score"])
    data = tmp_path / "nusc"
    shutil.copytree(tiny_nuscenes_data, data, ignore=shutil.ignore_patterns("pp_score"))
    ds = Dataset(data)
    rng = np.random.default_rng(0)
    for f in ds.frames:  # a roof LiDAR's view of its own car
        p = ds.path("velodyne", f, ".bin")
        car = np.column_stack([rng.uniform(-1.1, 1.7, (300, 2)) * [1, 0.45], rng.uniform(-1.5, -0.2, 300),
                               np.zeros(300)])
        np.vstack([np.fromfile(p, np.float32).reshape(-1, 4), car]).astype(np.float32).tofile(p)
    fids = [f for f in ds.split("train") if len(ds.traversals.get(f, [])) >= 2][:3]
    assert fids
    compute_pp_scores(data, workers=1, progress=False)
    fast = {f: load_pp_score(data, f) for f in fids}
    compute_pp_scores(data, workers=1, progress=False, fast=False, overwrite=True)
    for f in fids:
        travs = ds.traversals[f]
        theirs = their_pp(fns, ds, f, travs, ego=True)
        ref = load_pp_score(data, f)
        np.testing.assert_array_equal(fast[f], ref)
        bad = np.abs(ref - theirs) > 1e-5
        assert bad.mean() < 1e-3, (f, bad.sum(), len(ref))  # float32 clouds: points at exactly r
        with_car = their_pp(fns, ds, f, travs, ego=False)
        assert (np.abs(ref - with_car) > 1e-3).sum() > 10
