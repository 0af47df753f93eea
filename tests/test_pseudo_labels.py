"""Pseudo-label filtering: the per-box decision against brute force, fast == reference,
and the whole filter (library and CLI) on the hand-built world of test_pp_score."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from shapely.geometry import Point, Polygon

from modest_bench.cli import main
from modest_bench.dataset import Dataset
from modest_bench.errors import ConfigError, ContractError, DataError
from modest_bench.geometry import corners_lidar, labels_to_lidar, lidar_to_labels, points_in_boxes
from modest_bench.kitti import read_labels, write_labels
from modest_bench.reference.pp_score import compute_pp_scores
from modest_bench.reference.pseudo_labels import (filter_frame, filter_pseudo_labels, pseudo_label_keep,
                                                  pseudo_label_keep_reference)
from test_pp_score import build_world


def brute_keep(points, boxes, pp, percentile, gamma):
    """Point-by-point with shapely footprints and a hand-written linear percentile."""
    keep = []
    for b in boxes:
        poly = Polygon(corners_lidar(b[None])[0, :4, :2])
        vals = [pp[i] if pp is not None else 0.0 for i, p in enumerate(points)
                if poly.covers(Point(p[0], p[1])) and abs(p[2] - b[2]) <= b[5] / 2]
        if not vals:
            keep.append(False)
            continue
        if pp is None:
            keep.append(True)
            continue
        vals = sorted(vals)
        v = (len(vals) - 1) * percentile / 100
        lo = math.floor(v)
        hi = min(lo + 1, len(vals) - 1)
        keep.append(vals[lo] + (vals[hi] - vals[lo]) * (v - lo) <= gamma)
    return np.array(keep, bool)


def random_scene(seed, n_points=600, n_boxes=25):
    rng = np.random.default_rng(seed)
    pts = rng.uniform([-12, -12, -2], [12, 12, 2], (n_points, 3))
    boxes = np.column_stack([rng.uniform(-12, 12, (n_boxes, 2)), rng.uniform(-1, 1, n_boxes),
                             rng.uniform(0.5, 8, (n_boxes, 3)), rng.uniform(-np.pi, np.pi, n_boxes)])
    boxes[:5, 3:6] = rng.uniform(0.1, 0.4, (5, 3))  # small enough to be empty, some of them
    pp = rng.uniform(0, 1, n_points) ** rng.uniform(0.2, 3)
    return pts, boxes, pp


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("use_pp", [True, False])
def test_decision_matches_brute_force(seed, use_pp):
    pts, boxes, pp = random_scene(seed)
    pp = pp if use_pp else None
    mixed = []
    for percentile, gamma in ((20.0, 0.7), (50.0, 0.3), (0.0, 0.5), (100.0, 0.9)):
        want = brute_keep(pts, boxes, pp, percentile, gamma)
        ref = pseudo_label_keep_reference(pts, boxes, pp, percentile, gamma)
        fast = pseudo_label_keep(pts, boxes, pp, percentile, gamma)
        case = f"seed {seed} pp {use_pp} p {percentile} g {gamma}"
        np.testing.assert_array_equal(ref, want, err_msg=case)
        np.testing.assert_array_equal(fast, ref, err_msg=case)
        mixed.append(0 < want.sum() < len(want))
    assert any(mixed)  # the cases actually discriminate


def test_fast_equals_reference_on_ties_and_faces():
    rng = np.random.default_rng(5)
    # PP values on a coarse grid so percentiles land exactly on gamma
    pts, boxes, _ = random_scene(9, 3000, 60)
    pp = rng.integers(0, 11, len(pts)) / 10
    for percentile in (0.0, 10.0, 20.0, 25.0, 50.0, 80.0, 100.0):
        for gamma in (0.3, 0.5, 0.7):
            np.testing.assert_array_equal(pseudo_label_keep(pts, boxes, pp, percentile, gamma),
                                          pseudo_label_keep_reference(pts, boxes, pp, percentile, gamma),
                                          err_msg=f"p {percentile} g {gamma}")
    # points exactly on the faces of an axis-aligned box count as inside
    box = np.array([[0.0, 0.0, 0.0, 2.0, 1.0, 1.0, 0.0]])
    faces = np.array([[1.0, 0.0, 0.0], [0.0, -0.5, 0.0], [0.0, 0.0, 0.5]])
    assert pseudo_label_keep(faces[:1], box).tolist() == [True]
    assert pseudo_label_keep(faces, box, np.array([0.1, 0.9, 0.9]), 20.0, 0.7).tolist() == [True]
    assert pseudo_label_keep_reference(faces, box, np.array([0.1, 0.9, 0.9]), 20.0, 0.7).tolist() == [True]


def test_hand_worked_percentiles():
    box = np.array([[0.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.3]])
    pts = np.zeros((5, 3)) + np.linspace(-0.5, 0.5, 5)[:, None] * [1, 0, 0]
    # 20th percentile of [.1 .5 .9 .95 1]: index 0.8 -> .1 + .8 * .4 = .42
    pp = np.array([0.9, 0.1, 1.0, 0.5, 0.95])
    for fn in (pseudo_label_keep, pseudo_label_keep_reference):
        assert fn(pts, box, pp, 20.0, 0.42 + 1e-12).tolist() == [True]
        assert fn(pts, box, pp, 20.0, 0.41).tolist() == [False]
        assert fn(pts, box, np.full(5, 0.7), 20.0, 0.7).tolist() == [True]  # == gamma stays
        assert fn(pts + 10, box, pp).tolist() == [False]  # no point inside


# ----------------------------------------------------------------------------- whole filter
@pytest.fixture(scope="module")
def world_pp(tmp_path_factory) -> Path:
    data = build_world(tmp_path_factory.mktemp("plworld") / "data")
    compute_pp_scores(data, workers=1, progress=False)
    return data


def write_predictions(data, pred_dir) -> dict:
    """Per frame: the passing car (0.9), a near duplicate (0.5), the parked car (0.8),
    a box in the air (0.95). Returns the LiDAR boxes written."""
    ds = Dataset(data)
    out = {}
    for fid in ds.split("train"):
        calib = ds.calib(fid)
        gt = labels_to_lidar(ds.labels(fid, "label_full"), calib)  # [moving, parked]
        dup = gt[0].copy()
        dup[:2] += 0.2
        air = gt[0].copy()
        air[2] += 15.0
        boxes = np.array([gt[0], dup, gt[1], air])
        write_labels(Path(pred_dir) / f"{fid}.txt",
                     lidar_to_labels(boxes, calib, type="Car", score=[0.9, 0.5, 0.8, 0.95]))
        out[fid] = boxes
    return out


def test_filter_keeps_movers_drops_persistent_empty_and_duplicates(world_pp, tmp_path):
    pred = tmp_path / "pred"
    write_predictions(world_pp, pred)
    before = {p.name: p.read_bytes() for p in pred.iterdir()}
    # this world's cars are closer than its camera sees: the FOV rule is tested below
    ids = Dataset(world_pp).split("train")
    out = filter_pseudo_labels(world_pp, pred, tmp_path / "pl", workers=1, progress=False, fov=False)
    assert sorted(p.stem for p in out.glob("*.txt")) == sorted(ids)
    last = ids[-1]  # no traversals: PP filter cannot apply there
    for fid in ids:
        lines = (out / f"{fid}.txt").read_text().splitlines()
        assert all(len(line.split()) == 15 and line.startswith("Dynamic ") for line in lines)
        got = read_labels(out / f"{fid}.txt")
        src = read_labels(pred / f"{fid}.txt")
        want = [0, 2] if fid == last else [0]
        np.testing.assert_array_equal(got.loc, src.loc[want])  # numbers untouched
        np.testing.assert_array_equal(got.dims, src.dims[want])
        assert got.score is None
    nopp = filter_pseudo_labels(world_pp, pred, tmp_path / "nopp", use_pp=False, workers=1, progress=False, fov=False)
    for fid in ids:
        np.testing.assert_array_equal(read_labels(nopp / f"{fid}.txt").loc, read_labels(pred / f"{fid}.txt").loc[[0, 2]])
    assert {p.name: p.read_bytes() for p in pred.iterdir()} == before
    # the fast and reference decisions give the same folders, and so does a looser NMS
    ref = filter_pseudo_labels(world_pp, pred, tmp_path / "ref", fast=False, workers=1, progress=False, fov=False)
    assert {p.name: p.read_text() for p in ref.glob("*.txt")} == {p.name: p.read_text() for p in out.glob("*.txt")}
    loose = filter_pseudo_labels(world_pp, pred, tmp_path / "loose", use_pp=False, nms_iou=0.9, workers=1,
                                 progress=False, fov=False)
    assert len(read_labels(loose / f"{ids[0]}.txt")) == 3


def test_empty_prediction_file_gives_empty_labels(world_pp, tmp_path):
    pred = tmp_path / "pred"
    pred.mkdir()
    for fid in Dataset(world_pp).split("train"):
        (pred / f"{fid}.txt").write_text("")
    out = filter_pseudo_labels(world_pp, pred, tmp_path / "pl", workers=1, progress=False)
    assert all(p.read_text() == "" for p in out.glob("*.txt"))


def test_bad_inputs(world_pp, tmp_path):
    pred = tmp_path / "pred"
    write_predictions(world_pp, pred)
    ids = Dataset(world_pp).split("train")
    with pytest.raises(ConfigError, match="must differ"):
        filter_pseudo_labels(world_pp, pred, pred, progress=False)
    (tmp_path / "exists").mkdir()
    with pytest.raises(ConfigError, match="exists"):
        filter_pseudo_labels(world_pp, pred, tmp_path / "exists", progress=False)
    with pytest.raises(ConfigError, match="'percentile' parameter"):
        filter_pseudo_labels(world_pp, pred, tmp_path / "x", percentile=120, progress=False)
    with pytest.raises(ConfigError, match="'length_prior' parameter"):  # "no" would read as on
        filter_pseudo_labels(world_pp, pred, tmp_path / "x", length_prior="no", progress=False)
    (pred / "999999.txt").write_text("")
    with pytest.raises(ContractError, match="999999.txt: frame '999999' is not in split"):
        filter_pseudo_labels(world_pp, pred, tmp_path / "x", progress=False)
    (pred / "999999.txt").unlink()
    (pred / f"{ids[1]}.txt").write_text("Car 0 0 0 0 0 0 0 1.5 1.6 4.0 1 2 10 0.5\nCar 0 0 0 0\n")
    with pytest.raises(ContractError, match=f"{ids[1]}.txt:2: expected 15 or 16 fields"):
        filter_pseudo_labels(world_pp, pred, tmp_path / "x", workers=1, progress=False)
    (pred / f"{ids[1]}.txt").unlink()
    with pytest.raises(ContractError, match=f"frame {ids[1]}: prediction file is missing"):
        filter_pseudo_labels(world_pp, pred, tmp_path / "x", progress=False)
    assert not (tmp_path / "x").exists()


def test_pp_filter_needs_pp_scores(tmp_path):
    data = build_world(tmp_path / "d", n_origin=2)
    pred = tmp_path / "pred"
    write_predictions(data, pred)
    with pytest.raises(DataError, match="no PP scores"):
        filter_pseudo_labels(data, pred, tmp_path / "x", progress=False)
    assert filter_pseudo_labels(data, pred, tmp_path / "y", use_pp=False, workers=1, progress=False).is_dir()
    assert not (tmp_path / "x").exists()


# ----------------------------------------------------------------------------- CLI
def run_cli(args, capsys):
    """Run the console entry point as a user does; stderr without the progress bar."""
    try:
        main(args)
        code = 0
    except SystemExit as e:
        code = e.code
    cap = capsys.readouterr()
    err = "\n".join(line for line in cap.err.replace("\r", "\n").splitlines()
                    if line.strip() and "frame/s" not in line and "it/s" not in line)
    assert "Traceback" not in err
    return code, cap.out, err


def test_cli_pseudo_labels(world_pp, tmp_path, capsys):
    pred = tmp_path / "pred"
    write_predictions(world_pp, pred)
    n = len(Dataset(world_pp).split("train"))
    code, out, err = run_cli(["pseudo-labels", "--data", str(world_pp), "--pred", str(pred), "--out",
                              str(tmp_path / "pl"), "--workers", "1", "--no-fov-filter"], capsys)
    assert code == 0, err
    assert f"{n} frames, {4 * n} boxes -> {n + 1} kept" in out
    code, out, _ = run_cli(["pseudo-labels", "--data", str(world_pp), "--pred", str(pred), "--out",
                            str(tmp_path / "pl_fov"), "--workers", "1"], capsys)
    # by default the boxes whose centre the camera does not see go (projected by hand here)
    ds, dropped = Dataset(world_pp), 0
    for fid in ds.split("train"):
        every, fov = read_labels(tmp_path / "pl" / f"{fid}.txt"), read_labels(tmp_path / "pl_fov" / f"{fid}.txt")
        centre = every.loc - np.c_[np.zeros(len(every)), every.dims[:, 0], np.zeros(len(every))] / 2
        uvw = np.c_[centre, np.ones(len(every))] @ ds.calib(fid).P2.T
        (w, h), u, v = ds.image_size(fid), uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2]
        seen = (uvw[:, 2] > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        np.testing.assert_array_equal(fov.loc, every.loc[seen])
        dropped += int((~seen).sum())
    assert code == 0 and dropped > 0 and f"{dropped} outside the camera view" in out
    assert "1 frames had no PP score" in err
    code, out, err = run_cli(["pseudo-labels", "--data", str(world_pp), "--pred", str(pred), "--out",
                              str(tmp_path / "pl2"), "--no-pp-filter", "--nms-iou", "0.1",
                              "--percentile", "20", "--gamma", "0.7", "--workers", "1", "--no-fov-filter"], capsys)
    assert code == 0 and f"-> {2 * n} kept" in out
    # bad input: one line, exit 2, nothing written
    code, out, err = run_cli(["pseudo-labels", "--data", str(world_pp), "--pred", str(pred), "--out",
                              str(tmp_path / "pl")], capsys)
    assert code == 2 and "exists" in err and len(err.strip().splitlines()) == 1
    code, out, err = run_cli(["pseudo-labels", "--data", str(world_pp), "--pred", str(pred), "--out",
                              str(tmp_path / "pl3"), "--percentile", "101"], capsys)
    assert code == 2 and "--percentile" in err and not (tmp_path / "pl3").exists()
    code, out, err = run_cli(["pseudo-labels", "--data", str(world_pp), "--pred", str(tmp_path / "nope"),
                              "--out", str(tmp_path / "pl3")], capsys)
    assert code == 2 and "--pred" in err
    bad = tmp_path / "bad"
    write_predictions(world_pp, bad)
    fid = Dataset(world_pp).split("train")[2]
    (bad / f"{fid}.txt").write_text("Car 0 0 0 0 0 0 0 1.5 nan 4.0 1 2 10 0.5\n")
    code, out, err = run_cli(["pseudo-labels", "--data", str(world_pp), "--pred", str(bad), "--out",
                              str(tmp_path / "pl4"), "--workers", "1"], capsys)
    assert code == 2 and f"{fid}.txt:1: non-finite number" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "pl4").exists()


def test_cli_pp_score(tmp_path, capsys):
    data = build_world(tmp_path / "d", n_origin=3)
    code, out, err = run_cli(["pp-score", "--data", str(data), "--workers", "1"], capsys)
    assert code == 0, err
    assert "3 frames computed, 0 reused, 1 skipped" in out
    code, out, err = run_cli(["pp-score", "--data", str(data), "--workers", "1"], capsys)
    assert code == 0 and "0 frames computed, 3 reused" in out
    code, out, err = run_cli(["pp-score", "--data", str(data), "--radius", "0"], capsys)
    assert code == 2 and "--radius" in err
    code, out, err = run_cli(["pp-score", "--data", str(tmp_path / "missing")], capsys)
    assert code == 2 and "--data" in err
    code, out, err = run_cli(["pp-score", "--data", str(data), "--executor", "spark"], capsys)
    assert code == 2 and "--executor" in err
    ds = Dataset(data)
    origin = ds.split("train")[0]
    scan = ds.traversals[origin][0].frames[0]
    ds.path("pose", scan).unlink()
    code, out, err = run_cli(["pp-score", "--data", str(data), "--workers", "1", "--overwrite"], capsys)
    assert code == 2 and f"frame {scan}" in err and "pose file is missing" in err
    assert len(err.strip().splitlines()) == 1
    empty = tmp_path / "empty"
    empty.mkdir()
    code, out, err = run_cli(["pp-score", "--data", str(empty)], capsys)
    assert code == 2 and "meta.json" in err


def test_filter_frame_scores_and_order():
    from modest_bench.reference.pseudo_labels import filter_frame
    from test_pp_score import calib_for_world

    calib = calib_for_world()
    rng = np.random.default_rng(2)
    # two overlapping boxes and one apart, each with points inside
    boxes = np.array([[10.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0], [10.3, 0.1, 0.0, 4.0, 2.0, 1.5, 0.0],
                      [20.0, 5.0, 0.0, 4.0, 2.0, 1.5, 0.5]])
    pts = np.concatenate([b[:3] + rng.uniform(-0.4, 0.4, (30, 3)) for b in boxes])
    scored = lidar_to_labels(boxes, calib, score=[0.4, 0.9, 0.7])
    kept, stats = filter_frame(scored, pts, calib, None, nms_iou=0.1)
    np.testing.assert_array_equal(kept.loc, scored.loc[[1, 2]])  # NMS keeps the 0.9 one, input order
    assert stats == {"boxes": 3, "low_score": 0, "short_small": 0, "empty_or_pp": 0, "nms": 1, "fov": 0, "kept": 2}
    kept, stats = filter_frame(scored, pts, calib, None, nms_iou=0.1, min_score=0.8)
    np.testing.assert_array_equal(kept.loc, scored.loc[[1]])
    assert stats["low_score"] == 2
    # a floor of its own for small footprints (< 1.5 m^2): a 0.6 x 0.6 m pedestrian at 0.5
    # stays where the cars need 0.8; with one floor it goes
    ped = np.array([[30.0, -4.0, 0.0, 0.6, 0.6, 1.7, 0.0]])
    pts2 = np.concatenate([pts, ped[0, :3] + rng.uniform(-0.2, 0.2, (15, 3))])
    both = lidar_to_labels(np.concatenate([boxes, ped]), calib, score=[0.4, 0.9, 0.7, 0.5])
    kept, stats = filter_frame(both, pts2, calib, None, nms_iou=0.1, min_score=0.8, min_score_small=0.45)
    np.testing.assert_array_equal(kept.loc, both.loc[[1, 3]])
    assert stats["low_score"] == 2
    kept, _ = filter_frame(both, pts2, calib, None, nms_iou=0.1, min_score=0.8)
    np.testing.assert_array_equal(kept.loc, both.loc[[1]])
    kept, _ = filter_frame(both, pts2, calib, None, nms_iou=0.1, min_score=0.3, min_score_small=0.6)
    np.testing.assert_array_equal(kept.loc, both.loc[[1, 2]])  # the cars' floor lower, the ped's higher
    unscored = lidar_to_labels(boxes, calib)
    kept, stats = filter_frame(unscored, pts, calib, None, nms_iou=0.1, min_score=0.8)
    np.testing.assert_array_equal(kept.loc, unscored.loc[[0, 2]])  # file order decides; no score cut
    assert kept.score is None and list(kept.type) == ["Dynamic", "Dynamic"]


def test_height_prior_drops_small_low_boxes_before_nms():
    from test_pp_score import calib_for_world

    calib = calib_for_world()
    rng = np.random.default_rng(5)
    # a bin (0.7 x 0.7 x 1.0 m) scored above the pedestrian it overlaps, a pedestrian
    # (0.6 x 0.6 x 1.7 m) alone, and a low car (4 x 2 x 1.1 m: a footprint past SMALL_AREA)
    boxes = np.array([[12.0, 1.0, -0.9, 0.7, 0.7, 1.0, 0.0], [12.1, 1.1, -0.6, 0.6, 0.6, 1.7, 0.0],
                      [25.0, -3.0, 0.0, 0.6, 0.6, 1.75, 0.3], [30.0, 4.0, -0.8, 4.0, 2.0, 1.1, 0.2]])
    pts = np.concatenate([b[:3] + rng.uniform(-0.2, 0.2, (20, 3)) for b in boxes])
    labels = lidar_to_labels(boxes, calib, score=[0.9, 0.6, 0.7, 0.8])
    kept, stats = filter_frame(labels, pts, calib, None, nms_iou=0.1)
    np.testing.assert_array_equal(kept.loc, labels.loc[[0, 2, 3]])  # without it the bin wins NMS
    for h in (1.2, 1.0 + 1e-9):
        kept, stats = filter_frame(labels, pts, calib, None, nms_iou=0.1, min_height_small=h)
        np.testing.assert_array_equal(kept.loc, labels.loc[[1, 2, 3]])  # the pedestrian is no longer suppressed
        assert stats["short_small"] == 1 and stats["nms"] == 0 and stats["kept"] == 3
    kept, stats = filter_frame(labels, pts, calib, None, nms_iou=0.1, min_height_small=1.0)
    assert stats["short_small"] == 0  # strictly lower than the prior goes
    kept, stats = filter_frame(labels, pts, calib, None, nms_iou=0.1, min_height_small=1.72)
    np.testing.assert_array_equal(kept.loc, labels.loc[[2, 3]])
    assert stats["short_small"] == 2
    # a box already under its score floor is counted there, not twice
    kept, stats = filter_frame(labels, pts, calib, None, nms_iou=0.1, min_score=0.95, min_score_small=0.65,
                               min_height_small=1.2)
    assert stats["low_score"] == 2 and stats["short_small"] == 1 and stats["kept"] == 1


def test_cli_pseudo_labels_height_prior(world_pp, tmp_path, capsys):
    # per frame: the passing car, and a 1 x 1 m box on its corner (a bin-sized footprint
    # holding the car's returns) whose height grows frame by frame
    ds, pred, heights = Dataset(world_pp), tmp_path / "pred", {}
    for i, fid in enumerate(ds.split("train")):
        calib = ds.calib(fid)
        car = labels_to_lidar(ds.labels(fid, "label_full"), calib)[0]
        c, s_ = math.cos(car[6]), math.sin(car[6])
        corner = car.copy()
        corner[:2] += [car[3] / 2 * c - car[4] / 2 * s_, car[3] / 2 * s_ + car[4] / 2 * c]
        corner[3:5] = 1.0
        corner[5] = heights[fid] = 1.0 + 0.2 * i
        write_labels(pred / f"{fid}.txt", lidar_to_labels(np.array([car, corner]), calib, type="Car", score=[0.9, 0.8]))
    args = ["pseudo-labels", "--data", str(world_pp), "--pred", str(pred), "--workers", "1", "--no-fov-filter"]
    code, out, err = run_cli(args + ["--out", str(tmp_path / "plain")], capsys)
    assert code == 0, err
    n = len(heights)
    assert f"-> {2 * n} kept" in out and "small and low" not in out  # every corner box holds returns
    prior = 1.0 + 0.2 * (n // 2) - 0.1
    code, out, err = run_cli(args + ["--out", str(tmp_path / "prior"), "--min-height-small", str(prior)], capsys)
    assert code == 0, err
    low = sum(h < prior for h in heights.values())
    assert 0 < low < n and f"-> {2 * n - low} kept" in out and f"{low} small and low" in out
    for fid, h in heights.items():
        lab = read_labels(tmp_path / "prior" / f"{fid}.txt")
        assert len(lab) == (2 if h >= prior else 1)
        assert (lab.dims[:, 1] * lab.dims[:, 2] >= 1.5).sum() == 1  # the car always stays
    code, out, err = run_cli(args + ["--out", str(tmp_path / "bad"), "--min-height-small", "-1"], capsys)
    assert code == 2 and "--min-height-small" in err and not (tmp_path / "bad").exists()


def test_fov_filter_runs_after_nms():
    """As the authors' combine_labels.py: NMS first, then boxes whose centre is outside the
    image go, so an out-of-view box can still suppress an overlapping in-view one."""
    from modest_bench.kitti import Calib

    tr = np.array([[0, -1, 0, 0], [0, 0, -1, 0.5], [1, 0, 0, 1.0]], float)
    k = np.array([[1000, 0, 960, 0], [0, 1000, 540, 0], [0, 0, 1, 0]], float)
    calib = Calib(P0=k, P1=k, P2=k, P3=k, Tr_velo_to_cam=tr)
    # centre u = 960 - 1000 y / (x + 1): y = 10.7 -> u = -12.7 (outside), 10.5 -> 5.5 (inside)
    boxes = np.array([[10, 10.7, 0, 4, 2, 1.5, 0], [10, 10.5, 0, 4, 2, 1.5, 0], [20, 0, 0, 4, 2, 1.5, 0],
                      [-10, 0, 0, 4, 2, 1.5, 0]])
    labels = lidar_to_labels(boxes, calib, type="Car", score=[0.9, 0.5, 0.8, 0.7])
    pts = np.array([[10, 10.6, 0], [20, 0, 0], [-10, 0, 0]], float)
    kept, stats = filter_frame(labels, pts, calib, image_size=(1920, 1080))
    np.testing.assert_array_equal(kept.loc, labels.loc[[2]])
    assert stats == {"boxes": 4, "low_score": 0, "short_small": 0, "empty_or_pp": 0, "nms": 1, "fov": 2, "kept": 1}
    everything, stats = filter_frame(labels, pts, calib)
    np.testing.assert_array_equal(everything.loc, labels.loc[[0, 2, 3]])
    assert stats["fov"] == 0
    # the label_2 rule of Lyft keeps the first box: its centre is 12.7 px left of the image,
    # its corner (x 12, y 9.7) projects to u = 960 - 9700 / 13 = 213.8; the box behind stays out
    edge, stats = filter_frame(labels, pts, calib, image_size=(1920, 1080), fov_rule="corners-all")
    np.testing.assert_array_equal(edge.loc, labels.loc[[0, 2]])
    assert stats["fov"] == 1 and stats["nms"] == 1


def test_cli_fov_rule_label_2_keeps_what_the_data_label_2_holds(tiny_lyft_pp, tmp_path, capsys):
    """Predictions that are every object of the scan (label_full): with ``--fov-rule
    label_2`` the kept ones are the objects the converter wrote to label_2 (by meta.json's
    ``label_2_rule``, corners-all on Lyft), with the authors' centre test fewer."""
    ds = Dataset(tiny_lyft_pp)
    assert ds.meta["label_2_rule"] == "corners-all"
    pred = tmp_path / "pred"
    pred.mkdir()
    frames = ds.split("train")
    for fid in frames:
        full = ds.labels(fid, "label_full")
        write_labels(pred / f"{fid}.txt", dataclasses.replace(full, score=np.linspace(0.9, 0.5, len(full))))
    args = ["pseudo-labels", "--data", str(tiny_lyft_pp), "--pred", str(pred), "--workers", "1", "--no-pp-filter",
            "--nms-iou", "1"]
    code, out, err = run_cli(args + ["--out", str(tmp_path / "l2"), "--fov-rule", "label_2"], capsys)
    assert code == 0, err
    code, out, err = run_cli(args + ["--out", str(tmp_path / "centre")], capsys)
    assert code == 0, err
    n_edge = 0
    for fid in frames:
        want = ds.labels(fid, "label_2")
        want = want.subset(want.type != "DontCare")
        got, centre = read_labels(tmp_path / "l2" / f"{fid}.txt"), read_labels(tmp_path / "centre" / f"{fid}.txt")
        key = lambda loc: tuple(np.round(loc, 2))  # noqa: E731
        got_keys, centre_keys = {key(v) for v in got.loc}, {key(v) for v in centre.loc}
        want_keys = [key(v) for v in want.loc]
        assert got_keys <= set(want_keys) and centre_keys <= got_keys, fid
        n_edge += len(got_keys - centre_keys)
        # a label_2 object left out holds no return (an empty box is no label, whatever the rule)
        held = points_in_boxes(ds.points(fid)[:, :3], labels_to_lidar(want, ds.calib(fid))).any(0)
        assert all((k in got_keys) == bool(h) for k, h in zip(want_keys, held)), fid
    assert n_edge > 0  # the fixture has objects at the image's edge
    code, out, err = run_cli(args + ["--out", str(tmp_path / "bad"), "--fov-rule", "middle"], capsys)
    assert code == 2 and "--fov-rule" in err and not (tmp_path / "bad").exists()


# ----------------------------------------------------------------------------- label quota
def test_quota_cells_and_floors_hand_worked():
    from modest_bench.kitti import Labels
    from modest_bench.reference.pseudo_labels import N_CELLS, quota_cells, quota_floors

    # camera depth z 10, 30 (a band's far edge belongs to the next band), 49.9, 60, 80, 95;
    # KITTI dims are h, w, l: 0.6 x 0.6 m is small, 2 x 4.5 m large, 1.2 x 1.2 m (1.44 m^2) small
    dims = [[1.7, 0.6, 0.6], [1.5, 2.0, 4.5], [1.7, 1.2, 1.2], [1.5, 2.0, 4.5], [1.7, 0.6, 0.6], [1.5, 2.0, 4.5]]
    labels = Labels.from_boxes(loc=[[0, 1, z] for z in (10, 30, 49.9, 60, 80, 95)], dims=dims, ry=np.zeros(6))
    np.testing.assert_array_equal(quota_cells(labels), [1, 2, 3, 4, 7, 6])
    # one cell's survivors score 0.9, 0.5, 0.3, 0.2 (others elsewhere); its own floor is 0.4
    scores = np.array([0.9, 0.5, 0.3, 0.2, 0.95, 0.05])
    cells = np.array([2, 2, 2, 2, 3, 3])
    own = np.full(N_CELLS, 0.4)
    for q, want in ((0, 0.4), (1, 0.4), (2, 0.4), (3, 0.3), (4, 0.2), (5, 0.1), (50, 0.1)):
        quota = np.zeros(N_CELLS, np.int64)
        quota[2] = q
        got = quota_floors(scores, cells, quota, own, lowest=0.1)
        assert got[2] == pytest.approx(want), q
        np.testing.assert_array_equal(np.delete(got, 2), np.delete(own, 2))  # other cells untouched
    quota = np.zeros(N_CELLS, np.int64)
    quota[3] = 2  # the second-best there scores 0.05: the floor stops at the lowest allowed
    assert quota_floors(scores, cells, quota, own, lowest=0.1)[3] == pytest.approx(0.1)
    # a quota only lowers a floor: a cell whose own floor is under the lowest keeps it
    assert quota_floors(scores, cells, quota, np.full(N_CELLS, 0.0), lowest=0.1)[3] == 0.0


def test_filter_frame_cell_floors():
    from modest_bench.reference.pseudo_labels import N_CELLS, filter_frame
    from test_pp_score import calib_for_world

    calib = calib_for_world()
    rng = np.random.default_rng(4)
    # cars at 12, 40 and 65 m ahead, a pedestrian at 40 m, all scored 0.5
    boxes = np.array([[12.0, 0, 0, 4, 2, 1.5, 0], [40.0, 3, 0, 4, 2, 1.5, 0], [65.0, -3, 0, 4, 2, 1.5, 0],
                      [40.0, -6, 0, 0.6, 0.6, 1.7, 0]])
    pts = np.concatenate([b[:3] + rng.uniform(-0.2, 0.2, (20, 3)) for b in boxes])
    labels = lidar_to_labels(boxes, calib, score=[0.5] * 4)
    floors = np.full(N_CELLS, 0.6)
    floors[[2, 5]] = 0.45  # large 30-50 m and small 50-80 m pass
    kept, stats = filter_frame(labels, pts, calib, None, cell_floors=floors, min_score=0.0)
    np.testing.assert_array_equal(kept.loc, labels.loc[[1]])
    assert stats["low_score"] == 3
    floors[3] = 0.45  # and the small 30-50 m one
    kept, _ = filter_frame(labels, pts, calib, None, cell_floors=floors)
    np.testing.assert_array_equal(kept.loc, labels.loc[[1, 3]])


def write_spaced_predictions(data, pred_dir, seed=0) -> dict:
    """Per frame, boxes centred on scan points at least 6 m apart (no two overlap, so NMS
    keeps every one), alternately cars (4 x 2 m) and pedestrians (0.6 x 0.6 m), random
    scores. Returns {frame: Labels}."""
    ds, rng, out = Dataset(data), np.random.default_rng(seed), {}
    for fid in ds.split("train"):
        pts = ds.points(fid)[:, :3]
        centres = []
        for i in rng.permutation(len(pts)):
            if all(np.hypot(*(pts[i, :2] - c[:2])) >= 6.0 for c in centres):
                centres.append(pts[i])
            if len(centres) == 8:
                break
        boxes = np.array([[*c[:2], c[2], 4.0, 2.0, 1.5, 0.3] if k % 2 == 0 else [*c[:2], c[2], 0.6, 0.6, 1.7, 0.0]
                          for k, c in enumerate(centres)])
        out[fid] = lidar_to_labels(boxes, ds.calib(fid), type="Car", score=rng.uniform(0.05, 1.0, len(boxes)))
        write_labels(Path(pred_dir) / f"{fid}.txt", out[fid])
    return out


def test_quota_keeps_each_cells_best_down_to_its_count(world_pp, tmp_path):
    from modest_bench.reference.pseudo_labels import N_CELLS, quota_cells, run_pseudo_label_filter

    pred = tmp_path / "pred"
    preds = write_spaced_predictions(world_pp, pred)
    before = {p.name: p.read_bytes() for p in pred.iterdir()}
    kw = dict(use_pp=False, fov=False, workers=1, progress=False, min_score=0.7, min_score_small=0.6)
    plain = run_pseudo_label_filter(world_pp, pred, tmp_path / "plain", **kw)
    zero = run_pseudo_label_filter(world_pp, pred, tmp_path / "zero", quota=np.zeros(N_CELLS, np.int64), **kw)
    assert zero["totals"] == plain["totals"] and zero["cell_floors"] == [0.7, 0.6] * (N_CELLS // 2)
    assert {p.name: p.read_text() for p in (tmp_path / "zero").iterdir()} == \
           {p.name: p.read_text() for p in (tmp_path / "plain").iterdir()}
    # every box is inside the 0-30 m band here; by hand: each cell keeps its own floor's boxes
    # or, when fewer, its `quota` best, but none under 0.15
    scores = np.concatenate([lab.score for lab in preds.values()])
    cells = np.concatenate([quota_cells(lab) for lab in preds.values()])
    assert set(cells) == {0, 1}
    quota = np.zeros(N_CELLS, np.int64)
    quota[0] = int(((cells == 0) & (scores >= 0.7)).sum()) + 4
    quota[1] = int((cells == 1).sum()) + 3  # more than there are: down to 0.15
    rep = run_pseudo_label_filter(world_pp, pred, tmp_path / "quota", quota=quota, quota_min_score=0.15, **kw)
    want = {0: np.sort(scores[cells == 0])[::-1][quota[0] - 1], 1: 0.15}
    assert rep["cell_floors"][0] == pytest.approx(want[0]) and rep["cell_floors"][1] == 0.15
    n_kept = {0: 0, 1: 0}
    for fid, lab in preds.items():
        got = read_labels(tmp_path / "quota" / f"{fid}.txt")
        c = quota_cells(lab)
        sel = lab.score >= np.where(c == 0, want[0], want[1])
        np.testing.assert_array_equal(got.loc, lab.loc[sel])
        for k in (0, 1):
            n_kept[k] += int((sel & (c == k)).sum())
    assert n_kept[0] == quota[0] and n_kept[1] == int(((cells == 1) & (scores >= 0.15)).sum())
    assert rep["totals"]["kept"] == n_kept[0] + n_kept[1] > plain["totals"]["kept"]
    assert {p.name: p.read_bytes() for p in pred.iterdir()} == before
    with pytest.raises(ConfigError, match="quota"):
        run_pseudo_label_filter(world_pp, pred, tmp_path / "bad", quota=[1, 2, 3], **kw)
    assert not (tmp_path / "bad").exists()


def test_cli_pseudo_labels_quota_from_a_label_folder(world_pp, tmp_path, capsys):
    from modest_bench.reference.pseudo_labels import label_quota, quota_cells

    pred = tmp_path / "pred"
    preds = write_spaced_predictions(world_pp, pred, seed=1)
    # a "seed" folder: two cars and one pedestrian in every frame
    seeds = tmp_path / "seeds"
    for fid, lab in preds.items():
        c = quota_cells(lab)
        write_labels(seeds / f"{fid}.txt", lab.subset(np.r_[np.flatnonzero(c == 0)[:2], np.flatnonzero(c == 1)[:1]]))
    quota = label_quota(seeds)
    n = len(preds)
    assert quota[0] == 2 * n and quota[1] == n and quota[2:].sum() == 0
    common = ["pseudo-labels", "--data", str(world_pp), "--pred", str(pred), "--workers", "1", "--no-pp-filter",
              "--no-fov-filter", "--min-score", "0.95", "--min-score-small", "0.95"]
    code, out, err = run_cli(common + ["--out", str(tmp_path / "pl")], capsys)
    assert code == 0, err
    code, out, err = run_cli(common + ["--out", str(tmp_path / "plq"), "--quota-from", str(seeds),
                                       "--quota-min-score", "0.05"], capsys)
    assert code == 0, err
    got = label_quota(tmp_path / "plq")
    assert got[0] == 2 * n and got[1] == n and (label_quota(tmp_path / "pl") < got).any()
    assert "quota floors (large / small footprint): 0-30 m" in out
    code, out, err = run_cli(common + ["--out", str(tmp_path / "plx"), "--quota-from", str(tmp_path / "nope")],
                             capsys)
    assert code == 2 and "--quota-from" in err and not (tmp_path / "plx").exists()


# ----------------------------------------------------------------------------- length prior
def _ends(labels):
    """Both ends of each box's length axis in the camera's x-z plane, nearer end first."""
    u = np.column_stack([np.cos(labels.ry), -np.sin(labels.ry)])
    c = labels.loc[:, [0, 2]]
    a, b = c + u * labels.dims[:, 2:3] / 2, c - u * labels.dims[:, 2:3] / 2
    near_a = np.hypot(*a.T) <= np.hypot(*b.T)
    return np.where(near_a[:, None], a, b), np.where(near_a[:, None], b, a)


def test_length_prior_lengthens_far_car_wide_boxes_keeping_their_near_end():
    from modest_bench.kitti import Labels
    from modest_bench.reference.pseudo_labels import apply_length_prior, length_prior_length

    # camera frame: z ahead, x right; dims h w l. A far car seen from behind (length along z),
    # one seen from its side, one driving away to the left, a far pedestrian, a far long
    # truck, a near short car
    loc = [[2.0, 1.6, 40.0], [-6.0, 1.6, 55.0], [-20.0, 1.6, 45.0], [3.0, 1.6, 35.0], [1.0, 1.6, 60.0],
           [2.0, 1.6, 12.0]]
    dims = [[1.5, 1.8, 2.4], [1.5, 1.8, 3.0], [1.5, 1.9, 3.4], [1.7, 0.7, 0.6], [3.0, 2.4, 9.0], [1.5, 1.8, 2.8]]
    ry = [math.pi / 2, 0.0, math.pi / 4, 0.0, math.pi / 2, math.pi / 2]
    labels = Labels.from_boxes(loc, dims, ry)
    before = (labels.loc.copy(), labels.dims.copy())
    out, n = apply_length_prior(labels, 4.5)
    assert n == 3
    np.testing.assert_array_equal(labels.loc, before[0])  # the input is not modified
    np.testing.assert_array_equal(labels.dims, before[1])
    np.testing.assert_allclose(out.dims[:, 2], [4.5, 4.5, 4.5, 0.6, 9.0, 2.8])
    np.testing.assert_array_equal(out.dims[:, :2], labels.dims[:, :2])
    np.testing.assert_array_equal(out.ry, labels.ry)
    near0, far0 = _ends(labels)
    near1, far1 = _ends(out)
    np.testing.assert_allclose(near1, near0, atol=1e-12)  # the face the LiDAR saw stays
    # hand-worked: the car seen from behind grows 2.1 m away from the camera, its centre
    # 1.05 m further along z; the side-on one grows along x, away from the camera (left)
    np.testing.assert_allclose(out.loc[0], [2.0, 1.6, 41.05], atol=1e-12)
    np.testing.assert_allclose(out.loc[1], [-6.75, 1.6, 55.0], atol=1e-12)
    np.testing.assert_array_equal(out.loc[3:], labels.loc[3:])
    assert apply_length_prior(labels, 2.0)[1] == 0
    # the length: the median of the near car-wide boxes only (4.2, 4.4, 4.6, 5.0 -> 4.5)
    near = Labels.from_boxes([[0, 1.6, z] for z in (5, 10, 20, 29.9, 29.0, 31.0)],
                             [[1.5, 1.8, 4.2], [1.5, 1.6, 4.4], [1.5, 2.0, 4.6], [1.5, 1.9, 5.0], [1.7, 0.7, 0.7],
                              [1.5, 1.8, 1.0]], [0.0] * 6)
    assert length_prior_length([near, Labels.empty()]) == pytest.approx(4.5)
    assert length_prior_length([labels.subset([3])]) is None


def test_cli_pseudo_labels_length_prior(tmp_path, capsys):
    """The scene's GT as predictions with the far cars cut short at their far end: the prior
    gives them the near cars' median length (computed here from the predictions) and puts
    their far end back beyond the returns."""
    from modest_bench.kitti import Labels
    from test_detector_scene import build_scene_data

    root = build_scene_data(tmp_path / "d", n_train=6, n_test=1, seed=4)
    ds, pred = Dataset(root), tmp_path / "pred"
    cut = 0
    for fid in ds.split("train"):
        gt = ds.labels(fid)
        gt = Labels.from_boxes(gt.loc, gt.dims, gt.ry, type="Car")
        short = (gt.dims[:, 1] >= 1.5) & (gt.loc[:, 2] >= 30)
        # cut 1.5 m off the far end: keep the near end (the prior's rule, run backwards)
        loc, dims = gt.loc.copy(), gt.dims.copy()
        u = np.column_stack([np.cos(gt.ry), -np.sin(gt.ry)])
        away = np.where((u * loc[:, [0, 2]]).sum(1) >= 0, 1.0, -1.0)
        loc[short, 0] -= away[short] * 0.75 * u[short, 0]
        loc[short, 2] -= away[short] * 0.75 * u[short, 1]
        dims[short, 2] -= 1.5
        cut += int(short.sum())
        write_labels(pred / f"{fid}.txt", Labels.from_boxes(loc, dims, gt.ry, type="Car", score=np.full(len(gt), 0.9)))
    args = ["pseudo-labels", "--data", str(root), "--pred", str(pred), "--workers", "1", "--no-pp-filter"]
    code, out, err = run_cli(args + ["--out", str(tmp_path / "plain")], capsys)
    assert code == 0 and "length prior" not in out, err
    # the length: the median over the labels the filters keep, near and car-wide
    kept = [read_labels(tmp_path / "plain" / f"{fid}.txt") for fid in ds.split("train")]
    near_lengths = np.concatenate([k.dims[(k.dims[:, 1] >= 1.5) & (k.loc[:, 2] < 30), 2] for k in kept if len(k)])
    want = float(np.median(near_lengths))
    assert cut >= 3 and len(near_lengths) >= 5
    code, out, err = run_cli(args + ["--out", str(tmp_path / "prior"), "--length-prior"], capsys)
    assert code == 0, err
    grown = 0
    for fid in ds.split("train"):
        plain, prior = read_labels(tmp_path / "plain" / f"{fid}.txt"), read_labels(tmp_path / "prior" / f"{fid}.txt")
        assert len(plain) == len(prior)
        far = (plain.dims[:, 1] >= 1.5) & (plain.loc[:, 2] >= 30) & (plain.dims[:, 2] < want)
        grown += int(far.sum())
        np.testing.assert_allclose(prior.dims[far, 2], want, rtol=1e-9)
        np.testing.assert_array_equal(prior.dims[~far], plain.dims[~far])
        np.testing.assert_array_equal(prior.loc[~far], plain.loc[~far])
        np.testing.assert_allclose(_ends(prior)[0][far], _ends(plain)[0][far], atol=1e-6)
    assert grown >= 3 and f"length prior: {grown} far boxes lengthened to {want:.2f} m" in out
