"""The built-in ``bev`` detector: grid features, targets and decoding against brute force,
augmentation consistency, learning on a hand-made scene (AP computed here with shapely,
independently of the package), determinism, the prediction contract, bad inputs."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from modest_bench.dataset import Dataset
from modest_bench.detectors import bev_refine
from modest_bench.detectors.base import get_detector
from modest_bench.detectors.bev_data import Grid, augment, bev_features, decode, make_targets
from modest_bench.errors import ConfigError, ContractError
from modest_bench.geometry import labels_to_lidar, points_in_boxes
from modest_bench.kitti import read_labels

from test_detector_scene import build_scene_data

torch = pytest.importorskip("torch")

#: a small, fast network for tests; the default one is for the demo world
FAST = dict(widths=(8, 16, 32), batch_size=4, progress=False, threads=2)


# ----------------------------------------------------------------------------- numpy side
def test_bev_features_match_brute_force():
    rng = np.random.default_rng(1)
    g = Grid(x_range=(0.0, 8.0), y_range=(-4.0, 4.0), z_range=(-2.0, 2.0), cell=1.0, stride=1, z_slices=2)
    pts = np.column_stack([rng.uniform(-1, 9, 400), rng.uniform(-5, 5, 400), rng.uniform(-2.5, 2.5, 400)])
    f = bev_features(pts, g)
    assert f.shape == (4, 8, 8)
    want = np.zeros((4, 8, 8))
    top = np.zeros((8, 8))
    for x, y, z in pts:
        if not (0 <= x < 8 and -4 <= y < 4 and -2 <= z < 2):
            continue
        i, j, k = int(x), int(y + 4), int((z + 2) / 2)
        want[k, i, j] += 1
        want[2, i, j] += 1
        top[i, j] = max(top[i, j], (z + 2) / 4 + 1e-3)
    np.testing.assert_allclose(f[:2], np.log1p(want[:2]), rtol=1e-6)
    np.testing.assert_allclose(f[2], np.log1p(want[2]), rtol=1e-6)
    np.testing.assert_allclose(f[3], np.minimum(top, 1), rtol=1e-6)


def _axis(boxes):
    """The same boxes with their yaw modulo pi, in [-pi/2, pi/2) (the same footprints)."""
    out = np.array(boxes, np.float64)
    out[:, 6] = (out[:, 6] + np.pi / 2) % np.pi - np.pi / 2
    return out


@pytest.mark.parametrize("heading", ["axis", "signed"])
def test_targets_decode_round_trip(heading):
    g = Grid(cell=0.5, stride=2)
    boxes = np.array([[10.3, -3.7, -1.0, 4.5, 1.9, 1.6, 0.3],
                      [33.9, 12.2, -0.9, 0.7, 0.6, 1.8, -2.9],
                      [60.1, 0.4, -1.1, 10.0, 2.5, 3.0, 1.6]])
    heat, reg, mask = make_targets(boxes, g, heading=heading)
    assert heat.shape == (1, 80, 80) and reg.shape == (8, 80, 80)
    assert mask.sum() == 3 and heat.max() == 1.0
    peaks = heat[0] == 1.0
    out, scores = decode(heat[0], reg, peaks, g, 0.5, 10, heading=heading)
    assert np.all(scores == 1.0)
    got = out[np.lexsort((out[:, 1], out[:, 0]))]
    want = (_axis(boxes) if heading == "axis" else boxes)[np.lexsort((boxes[:, 1], boxes[:, 0]))]
    np.testing.assert_allclose(got, want, atol=1e-5)
    # the Gaussian falls off away from the centre
    i, j = int(10.3), int((-3.7 + 40) / 1.0)
    assert heat[0, i, j] == 1.0 and 0 < heat[0, i + 1, j] < 1


def test_axis_heading_does_not_see_a_boxs_front():
    """A box and the same box turned half a turn (a seed does not know the front) train the
    very same targets with axis headings; with signed ones their yaw channels are opposite,
    so a network taught both predicts their mean, about zero, and its yaw at random."""
    g = Grid(cell=0.5, stride=2)
    box = np.array([[20.3, 3.1, -1.0, 4.5, 1.9, 1.6, 0.7]])
    turned = box.copy()
    turned[0, 6] -= np.pi
    for heading, same in (("axis", True), ("signed", False)):
        a, b = make_targets(box, g, heading=heading)[1], make_targets(turned, g, heading=heading)[1]
        assert np.allclose(a, b, atol=1e-6) == same
    signed = make_targets(box, g, heading="signed")[1] + make_targets(turned, g, heading="signed")[1]
    assert np.abs(signed[6:]).max() < 1e-6  # sin and cos of the two labels cancel


def test_small_boxes_peak_on_their_own_heatmap():
    g = Grid(cell=0.5, stride=2)
    boxes = np.array([[10.3, -3.7, -1.0, 4.5, 1.9, 1.6, 0.3],
                      [33.9, 12.2, -0.9, 0.7, 0.6, 1.8, -2.9],
                      [20.2, 5.1, -1.2, 1.8, 0.6, 1.7, 1.0]])
    heat, reg, mask = make_targets(boxes, g, small_area=1.5)
    one, reg1, _ = make_targets(boxes, g)
    assert heat.shape == (2, 80, 80) and one.shape == (1, 80, 80)
    # the car peaks on map 0 only, the pedestrian and the cyclist on map 1 only
    assert (heat[0] == 1.0).sum() == 1 and (heat[1] == 1.0).sum() == 2
    assert heat[0, 10, 36] == 1.0 and heat[1, 33, 52] == 1.0 and heat[1, 20, 45] == 1.0
    np.testing.assert_array_equal(heat.max(0), one[0])
    np.testing.assert_array_equal(reg, reg1)
    out, _ = decode(heat, reg, heat == 1.0, g, 0.5, 10)
    np.testing.assert_allclose(out[np.lexsort((out[:, 1], out[:, 0]))],
                               _axis(boxes)[np.lexsort((boxes[:, 1], boxes[:, 0]))], atol=1e-5)


def test_focal_loss_normalises_each_heatmap_by_its_own_peaks():
    torch = pytest.importorskip("torch")
    from modest_bench.detectors.bev_model import focal_loss

    gen = torch.Generator().manual_seed(0)
    logits = torch.randn(2, 2, 6, 7, generator=gen)
    target = torch.rand(2, 2, 6, 7, generator=gen) * 0.9
    target[0, 0, 1, 1] = target[1, 0, 3, 4] = target[0, 0, 5, 6] = 1.0   # three peaks on map 0
    target[1, 1, 2, 2] = 1.0                                             # one on map 1
    weight = torch.ones(2, 1, 6, 7)
    both = focal_loss(logits, target, weight)
    apart = sum(focal_loss(logits[:, c:c + 1], target[:, c:c + 1], weight) for c in range(2))
    torch.testing.assert_close(both, apart)
    # by hand for map 1: its single peak divides its loss by 1, not by the four peaks of both maps
    p = torch.sigmoid(logits[:, 1]).clamp(1e-4, 1 - 1e-4)
    t = target[:, 1]
    pos = t.eq(1).float()
    hand = -(torch.log(p) * (1 - p) ** 2 * pos + torch.log(1 - p) * p ** 2 * (1 - t) ** 4 * (1 - pos)).sum()
    torch.testing.assert_close(focal_loss(logits[:, 1:], target[:, 1:], weight), hand)


def test_peaks_take_each_heatmaps_own_window():
    """bev_model.peaks against brute force (a cell is a peak when no cell of its k x k window,
    inside the map, is higher), with ties, a window per map, 1 keeping every cell."""
    from modest_bench.detectors.bev_model import peaks

    rng = np.random.default_rng(3)
    heat = np.round(rng.random((2, 3, 9, 11)), 1).astype(np.float32)   # rounding makes ties

    def brute(h, k):
        out = np.zeros(h.shape, bool)
        r = k // 2
        for i in range(h.shape[0]):
            for j in range(h.shape[1]):
                out[i, j] = h[i, j] >= h[max(0, i - r):i + r + 1, max(0, j - r):j + r + 1].max()
        return out

    for kernels in ((3,), (3, 1), (3, 5), (1, 3)):
        got = peaks(torch.from_numpy(heat), kernels).numpy()
        for b in range(2):
            for g in range(3):
                np.testing.assert_array_equal(got[b, g], brute(heat[b, g], kernels[min(g, len(kernels) - 1)]))
    assert peaks(torch.from_numpy(heat), (3, 1)).numpy()[:, 1:].all()


def test_neighbour_cells_regress_the_same_box():
    """With reg_radius 1 a peak one cell off the centre decodes to the very box; where two
    boxes are neighbours, each keeps its own centre cell."""
    g = Grid(cell=0.5, stride=2)
    boxes = np.array([[10.3, -3.7, -1.0, 4.5, 1.9, 1.6, 0.3],
                      [11.6, -2.2, -0.9, 0.7, 0.6, 1.8, -2.9]])   # centre cells (10, 36) and (11, 37)
    heat, reg, mask = make_targets(boxes, g, reg_radius=1)
    assert (mask == 1.0).sum() == 2 and np.all(mask >= 0) and np.all(mask <= 1)
    _, reg0, mask0 = make_targets(boxes, g, reg_radius=0)
    np.testing.assert_array_equal(reg[:, mask0 == 1], reg0[:, mask0 == 1])
    # a cell next to both centres goes to the smaller box (as a shared centre cell does)
    for (i, j), want in (((9, 35), boxes[0]), ((11, 35), boxes[0]), ((10, 36), boxes[0]), ((12, 38), boxes[1]),
                         ((11, 37), boxes[1]), ((10, 37), boxes[1]), ((11, 36), boxes[1])):
        assert mask[i, j] > 0
        peaks = np.zeros_like(heat[0], bool)
        peaks[i, j] = True
        out, _ = decode(np.ones_like(heat[0]), reg, peaks, g, 0.5, 10)
        np.testing.assert_allclose(out[0], _axis(want[None])[0], atol=1e-5)
    # two cells away nothing is learnt
    assert mask[8, 36] == 0 and mask[13, 37] == 0


def _box_points(box, n, rng):
    """``n`` points uniformly inside a LiDAR box."""
    x, y, z, l, w, h, yaw = box
    u = rng.uniform(-0.5, 0.5, (n, 3)) * np.array([l, w, h])
    c, s = math.cos(yaw), math.sin(yaw)
    return np.column_stack([x + u[:, 0] * c - u[:, 1] * s, y + u[:, 0] * s + u[:, 1] * c, z + u[:, 2]])


def test_gt_sampling_pastes_what_fits_and_clears_its_place():
    from scipy.spatial import cKDTree

    from modest_bench.detectors.bev_data import object_database, paste_objects

    rng = np.random.default_rng(3)
    scene_box = np.array([[12.0, 0.0, -1.0, 4.4, 1.9, 1.6, 0.2]])
    ground = np.column_stack([rng.uniform(0, 40, 3000), rng.uniform(-15, 15, 3000), np.full(3000, -1.8)])
    scene = np.vstack([ground, _box_points(scene_box[0], 60, rng)])
    # another frame: one object that overlaps the scene's box, two that overlap each other,
    # one free, one with too few points to be in the database
    far = [[12.5, 0.5, -1.0, 4.0, 1.8, 1.5, 0.0], [25.0, 8.0, -1.0, 4.0, 1.8, 1.5, 0.0],
           [26.0, 8.5, -1.0, 4.0, 1.8, 1.5, 1.0], [30.0, -6.0, -1.2, 0.7, 0.7, 1.7, 0.0],
           [5.0, -10.0, -1.0, 4.0, 1.8, 1.5, 0.0]]
    counts = [30, 30, 30, 12, 4]
    other = np.vstack([np.column_stack([rng.uniform(0, 40, 500), rng.uniform(-15, 15, 500), np.full(500, -1.8)])]
                      + [_box_points(b, n, rng) for b, n in zip(far, counts)])
    db_boxes, db_points = object_database([{"points": other, "boxes": np.array(far)}])
    # the 4-point one is out; the two that overlap share some points
    assert len(db_boxes) == 4 and [len(db_points[i]) for i in (0, 3)] == [30, 12]
    assert min(len(db_points[i]) for i in (1, 2)) >= 30
    for tree in (None, cKDTree(scene[:, :2])):
        pts, boxes = paste_objects(scene, scene_box, db_boxes, db_points, 40, np.random.default_rng(0), tree)
        np.testing.assert_array_equal(boxes, np.vstack([scene_box, [far[3]]]))
        # the scene's points in the pedestrian's place are gone, its 12 are added
        from modest_bench.geometry import points_in_boxes

        gone = points_in_boxes(scene, np.array([far[3]]))[:, 0]
        assert len(pts) == len(scene) - gone.sum() + 12
        np.testing.assert_allclose(pts[-12:], db_points[3])
        assert points_in_boxes(pts, np.array([far[3]]))[:, 0].sum() == 12
    # a full scene takes nothing
    pts, boxes = paste_objects(scene, scene_box, db_boxes, db_points, 1, np.random.default_rng(0))
    assert pts is scene and len(boxes) == 1


def test_grid_rejects_bad_spans():
    with pytest.raises(ConfigError, match="x_range"):
        Grid(x_range=(0.0, 81.0), cell=0.5, stride=2)
    with pytest.raises(ConfigError, match="cell"):
        Grid(cell=-1.0)


@pytest.mark.parametrize("flip,angle,scale", [(False, 0.0, 1.0), (True, 0.0, 1.0), (True, 0.4, 1.05),
                                              (False, -0.25, 0.95)])
def test_augment_keeps_points_in_their_boxes(flip, angle, scale):
    rng = np.random.default_rng(2)
    boxes = np.array([[12.0, 3.0, -1.0, 4.5, 1.9, 1.6, 0.7], [25.0, -6.0, -0.9, 0.7, 0.7, 1.8, -1.2]])
    pts = np.column_stack([rng.uniform(0, 30, 20000), rng.uniform(-10, 10, 20000), rng.uniform(-2, 1, 20000)])
    before = points_in_boxes(pts, boxes)
    pts_in, boxes_in = pts.copy(), boxes.copy()
    p2, b2 = augment(pts, boxes, flip, angle, scale)
    np.testing.assert_array_equal(pts, pts_in)  # inputs untouched
    np.testing.assert_array_equal(boxes, boxes_in)
    # faces are inclusive, so compare away from the faces only
    shrink = boxes * np.array([1, 1, 1, 0.98, 0.98, 0.98, 1])
    inner = points_in_boxes(pts, shrink)
    after = points_in_boxes(p2, b2)
    assert np.all(after[inner]) and before.sum() > 50
    assert not np.any(after & ~points_in_boxes(pts, boxes * np.array([1, 1, 1, 1.02, 1.02, 1.02, 1])))


# ----------------------------------------------------------------------------- AP, independently
def _poly(lab, i):
    from shapely.geometry import Polygon

    x, z, l, w, ry = lab.loc[i, 0], lab.loc[i, 2], lab.dims[i, 2], lab.dims[i, 1], lab.ry[i]
    c, s = math.cos(ry), math.sin(ry)
    return Polygon([(x + dx * c + dz * s, z - dx * s + dz * c)
                    for dx, dz in ((l / 2, w / 2), (-l / 2, w / 2), (-l / 2, -w / 2), (l / 2, -w / 2))])


def ap_bev_r40(pred_dir, gt_dir, frames, thr):
    """KITTI-style R40 AP in camera BEV: greedy by score, strict IoU > thr, shapely polygons."""
    dets, n_gt = [], 0
    for f in frames:
        g = read_labels(Path(gt_dir) / f"{f}.txt")
        p = read_labels(Path(pred_dir) / f"{f}.txt")
        n_gt += len(g)
        gp = [_poly(g, i) for i in range(len(g))]
        for i in range(len(p)):
            pp = _poly(p, i)
            dets.append((p.score[i], f, [pp.intersection(q).area / pp.union(q).area for q in gp]))
    dets.sort(key=lambda d: -d[0])
    used, tp = set(), []
    for _, f, ious in dets:
        best, arg = thr, None
        for j, v in enumerate(ious):
            if v > best and (f, j) not in used:
                best, arg = v, j
        tp.append(arg is not None)
        if arg is not None:
            used.add((f, arg))
    if not dets:
        return 0.0
    ctp = np.cumsum(tp)
    rec, prec = ctp / n_gt, ctp / np.arange(1, len(tp) + 1)
    return 100 * float(np.mean([prec[rec >= r - 1e-12].max(initial=0) for r in np.arange(1, 41) / 40]))


# ----------------------------------------------------------------------------- training
@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return build_scene_data(tmp_path_factory.mktemp("scene") / "data", n_train=24, n_test=12, seed=0)


@pytest.fixture(scope="module")
def trained(scene, tmp_path_factory):
    work = tmp_path_factory.mktemp("bev")
    det = get_detector("bev", epochs=16, lr=4e-3, **FAST)
    ckpt = det.train(scene, "train", scene / "training" / "label_2", work / "model", seed=0)
    det.predict(scene, "test", ckpt, work / "pred")
    return det, ckpt, work / "pred"


def test_bev_learns_on_gt(scene, trained, tmp_path):
    det, ckpt, pred = trained
    frames = (scene / "ImageSets" / "test.txt").read_text().split()
    gt = scene / "training" / "label_2"
    ap = ap_bev_r40(pred, gt, frames, 0.25)
    # an untrained network of the same shape is the chance level
    untrained = get_detector("bev", epochs=1, lr=1e-9, **FAST)
    ck0 = untrained.train(scene, "train", gt, tmp_path / "m0", seed=0)
    untrained.predict(scene, "test", ck0, tmp_path / "p0")
    ap0 = ap_bev_r40(tmp_path / "p0", gt, frames, 0.25)
    assert ap >= 50.0, f"AP_BEV@0.25 {ap:.1f} on the hand-made scene"
    assert ap > ap0 + 40, (ap, ap0)


def _vertical_error(pred_dir, gt_dir, frames):
    """Mean |bottom| + |top| error (m, camera y) of predictions within 1 m of a GT centre."""
    err = []
    for f in frames:
        g, p = read_labels(Path(gt_dir) / f"{f}.txt"), read_labels(Path(pred_dir) / f"{f}.txt")
        for i in range(len(p)):
            d = np.hypot(g.loc[:, 0] - p.loc[i, 0], g.loc[:, 2] - p.loc[i, 2])
            if len(d) and d.min() < 1.0:
                j = int(np.argmin(d))  # camera y points down: loc is the bottom, loc - h the top
                err.append(abs(p.loc[i, 1] - g.loc[j, 1]) + abs((p.loc[i, 1] - p.dims[i, 0]) - (g.loc[j, 1] - g.dims[j, 0])))
    return float(np.mean(err)), len(err)


def test_gt_sampling_trains_on_pasted_objects(scene):
    from modest_bench.dataset import Dataset
    from modest_bench.detectors.bev_data import object_database

    det = get_detector("bev", gt_sampling=12, **FAST)
    ds = Dataset(scene)
    samples = [det._load_frame(ds, f, scene / "training" / "label_2") for f in ds.split("train")]
    database = object_database(samples)
    assert len(database[0]) > 12
    fr = samples[0]
    _, _, _, mask0, _ = det._sample(fr, None, database)  # no augmentation: nothing pasted
    _, heat, _, mask, _ = det._sample(fr, np.random.default_rng(0), database)
    assert (mask0 >= 1).sum() == len(fr["boxes"]) < 12
    # every pasted object that fits is a centre to learn, up to 12 objects in all
    assert len(fr["boxes"]) < (mask >= 1).sum() <= 12 and (heat == 1.0).sum() == (mask >= 1).sum()


def test_second_stage_fits_boxes_to_their_points(scene, trained, tmp_path):
    det, ckpt, pred = trained
    frames = (scene / "ImageSets" / "test.txt").read_text().split()
    gt = scene / "training" / "label_2"
    assert torch.load(ckpt, weights_only=True)["refine"] is not None
    get_detector("bev", refine=False, **FAST).predict(scene, "test", ckpt, tmp_path / "first")
    e1, n1 = _vertical_error(tmp_path / "first", gt, frames)
    e2, n2 = _vertical_error(pred, gt, frames)
    assert n1 > 20 and n2 == n1  # the same boxes in BEV, only z and height change
    assert e2 < 0.75 * e1, (e2, e1)


def _size_error(pred_dir, gt_dir, frames):
    """Mean |l| + |w| error (m) of predictions within 1 m of a GT centre, and their loc/ry/h."""
    err, rest = [], []
    for f in frames:
        g, p = read_labels(Path(gt_dir) / f"{f}.txt"), read_labels(Path(pred_dir) / f"{f}.txt")
        for i in range(len(p)):
            d = np.hypot(g.loc[:, 0] - p.loc[i, 0], g.loc[:, 2] - p.loc[i, 2])
            if len(d) and d.min() < 1.0:
                j = int(np.argmin(d))  # KITTI dims are h, w, l
                err.append(abs(p.dims[i, 2] - g.dims[j, 2]) + abs(p.dims[i, 1] - g.dims[j, 1]))
        rest.append(np.column_stack([p.loc, p.ry, p.dims[:, 0]]))
    return float(np.mean(err)), np.concatenate(rest)


def test_second_stage_refits_extents(scene, trained, tmp_path):
    """refine_extents (the default): the same network and the same boxes but for their
    length and width, which the fit on the training frames brings no further from GT than
    the network's own sizes (``refine_extents=False`` on the same checkpoint)."""
    _, ckpt, pred = trained
    frames = (scene / "ImageSets" / "test.txt").read_text().split()
    gt = scene / "training" / "label_2"
    coef = torch.load(ckpt, weights_only=True)["refine_bev"]
    assert len(coef) == 2 and coef[0] is not None  # one fit per footprint group; the scene has cars
    assert all(len(axis) == len(bev_refine.EXTENT_FEATURES) for g in coef if g is not None for axis in g)
    get_detector("bev", refine_extents=False, **FAST).predict(scene, "test", ckpt, tmp_path / "off")
    e_on, rest_on = _size_error(pred, gt, frames)
    e_off, rest_off = _size_error(tmp_path / "off", gt, frames)
    np.testing.assert_array_equal(rest_on, rest_off)
    assert e_on <= e_off + 0.05, (e_on, e_off)
    # the extent floor (the default) only ever lengthens or widens a box, and here it does
    get_detector("bev", extent_floor=False, **FAST).predict(scene, "test", ckpt, tmp_path / "nofloor")
    on = np.concatenate([read_labels(pred / f"{f}.txt").dims for f in frames])
    off = np.concatenate([read_labels(tmp_path / "nofloor" / f"{f}.txt").dims for f in frames])
    assert on.shape == off.shape and np.all(on[:, 0] == off[:, 0]) and np.all(on[:, 1:] >= off[:, 1:] - 1e-6)
    assert np.any(on[:, 1:] > off[:, 1:] + 1e-3)


def _on_and_off(scene, trained, tmp_path, **option):
    """(frame, labels with ``option``, labels without) of the test split, same checkpoint."""
    _, ckpt, off_dir = trained
    pred = tmp_path / "on"
    get_detector("bev", **option, **FAST).predict(scene, "test", ckpt, pred)
    for f in Dataset(scene).split("test"):
        yield f, read_labels(pred / f"{f}.txt"), read_labels(off_dir / f"{f}.txt")


def test_second_stage_moves_boxes_to_hold_their_returns(scene, trained, tmp_path):
    """contain=True: the same boxes as the default (off) on the same checkpoint but for their
    BEV centres, each moved only where that box left some of its inner returns out, and then
    holding all of them (brute force with points_in_boxes)."""
    ds = Dataset(scene)
    moved = 0
    for f, on, off in _on_and_off(scene, trained, tmp_path, contain=True):
        assert len(on) == len(off)
        if not len(on):
            continue
        np.testing.assert_array_equal(on.dims, off.dims)
        np.testing.assert_array_equal(on.score, off.score)
        np.testing.assert_array_equal(on.ry, off.ry)
        calib = ds.calib(f)
        b_on, b_off = labels_to_lidar(on, calib), labels_to_lidar(off, calib)
        pf = bev_refine.PointFrame(ds.points(f)[:, :3])
        for a, b in zip(b_on, b_off):
            g = pf.ground(b)
            u, v, _ = pf.inner(b, g)
            c, s = math.cos(b[6]), math.sin(b[6])
            held = np.column_stack([b[0] + u * c - v * s, b[1] + u * s + v * c, np.full(len(u), a[2])])
            if np.abs(a[:2] - b[:2]).max() > 0.011:  # KITTI files keep centimetres
                moved += 1
                assert not points_in_boxes(held, b[None])[:, 0].all()  # it had left some out
                # along each axis the returns' spread fits, the moved box holds them all
                # (within the files' rounding)
                d = held[:, :2] - a[:2]
                for axis, size in (((c, s), a[3]), ((-s, c), a[4])):
                    w = d @ np.asarray(axis)
                    if np.ptp(w) <= size - 0.03:
                        assert np.abs(w).max() <= size / 2 + 0.015
    assert moved > 0
    # off (the default) hashes as the checkpoints and workspaces from before the option
    assert "contain" not in get_detector("bev").config() and get_detector("bev", contain=True).config()["contain"]



def test_second_stage_recentres_small_boxes_on_their_returns(scene, trained, tmp_path):
    """recentre=True: on the same checkpoint, the vehicles are the default's (off), and each
    small box is the default's moved as bev_refine.recentre moves it (within the files'
    centimetres), NMS dropping any that then overlap a better one."""
    ds = Dataset(scene)
    moved = 0
    for f, on, off in _on_and_off(scene, trained, tmp_path, recentre=True):
        if not len(off):
            assert not len(on)
            continue
        calib = ds.calib(f)
        b_on, b_off = labels_to_lidar(on, calib), labels_to_lidar(off, calib)
        small_off = b_off[:, 3] * b_off[:, 4] < 1.5
        big_on = b_on[:, 3] * b_on[:, 4] >= 1.5
        np.testing.assert_allclose(b_on[big_on], b_off[~small_off], atol=1e-9)
        pf = bev_refine.PointFrame(ds.points(f)[:, :3])
        ground = np.array([pf.ground(b) for b in b_off])
        want = bev_refine.recentre(pf, b_off, ground, small_off)[small_off]
        for a in b_on[~big_on]:
            d = np.abs(want[:, :2] - a[:2]).max(1)
            assert d.min() < 0.02, f
            moved += int(np.abs(b_off[small_off][d.argmin(), :2] - a[:2]).max() > 0.011)
        assert len(b_on[~big_on]) <= small_off.sum()
    assert moved > 0
    assert "recentre" not in get_detector("bev").config() and get_detector("bev", recentre=True).config()["recentre"]


def test_small_peak_kernel_one_adds_the_small_maps_other_cells(scene, trained, tmp_path):
    """small_peak_kernel=1, with the view filter, NMS and the second stage off so that every
    candidate is written: the default's boxes all again (its candidates are a subset), and
    more (the small map's cells that are not 3x3 peaks)."""
    _, ckpt, _ = trained
    raw = dict(FAST, fov_filter=False, refine=False, nms_iou=1.0, max_objects=100_000)
    for name, k in (("k3", 3), ("k1", 1)):
        get_detector("bev", small_peak_kernel=k, **raw).predict(scene, "test", ckpt, tmp_path / name)
    extra = 0
    for f in Dataset(scene).split("test"):
        k3 = (tmp_path / "k3" / f"{f}.txt").read_text().splitlines()
        k1 = (tmp_path / "k1" / f"{f}.txt").read_text().splitlines()
        assert set(k3) <= set(k1), f
        extra += len(k1) - len(k3)
    assert extra > 0
    assert "small_peak_kernel" not in get_detector("bev").config()
    assert get_detector("bev", small_peak_kernel=1).config()["small_peak_kernel"] == 1
    assert "small_peak_kernel" not in get_detector("bev", small_peak_kernel=1, small_area=0).config()


def test_predictions_follow_the_contract(scene, trained):
    _, _, pred = trained
    frames = (scene / "ImageSets" / "test.txt").read_text().split()
    assert sorted(p.stem for p in pred.glob("*.txt")) == sorted(frames)
    assert not [p for p in pred.parent.iterdir() if p.name.startswith(".")]  # no temporaries left
    total = 0
    for f in frames:
        lines = [ln.split() for ln in (pred / f"{f}.txt").read_text().splitlines()]
        assert all(len(ln) == 16 and ln[0] == "Dynamic" for ln in lines)
        lab = read_labels(pred / f"{f}.txt", require_score=True)
        total += len(lab)
        if len(lab):
            assert np.all((lab.score >= 0) & (lab.score <= 1))
            assert np.all(lab.loc[:, 2] > 0)  # in front of the camera
            assert np.all(lab.score[:-1] >= lab.score[1:])
    assert total > 0
    try:
        from modest_bench.evaluation import load_predictions
    except ImportError:
        return
    loaded = load_predictions(pred, frames, strict=True)
    assert sorted(loaded) == sorted(frames)


def test_training_is_deterministic(scene, tmp_path):
    small = dict(FAST, epochs=1)
    labels = scene / "training" / "label_2"
    a = get_detector("bev", **small).train(scene, "train", labels, tmp_path / "a", seed=3)
    # device=cpu is what auto means without CUDA: the same run, the same bytes
    dev = "cpu" if not torch.cuda.is_available() else "auto"
    b = get_detector("bev", device=dev, **small).train(scene, "train", labels, tmp_path / "b", seed=3)
    c = get_detector("bev", **small).train(scene, "train", labels, tmp_path / "c", seed=4)
    sa, sb, sc = (torch.load(p, weights_only=True)["state_dict"] for p in (a, b, c))
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    # byte-identical files, so self-training's DONE hashes of two identical runs match
    # (torch.save names its zip archive after the file it writes: a temporary's random name)
    assert a.read_bytes() == b.read_bytes()
    assert not all(torch.equal(sa[k], sc[k]) for k in sa)
    det = get_detector("bev", **small)
    det.predict(scene, "test", a, tmp_path / "pa")
    det.predict(scene, "test", b, tmp_path / "pb")
    for f in (tmp_path / "pa").iterdir():
        assert f.read_bytes() == (tmp_path / "pb" / f.name).read_bytes()


def test_warm_start_continues_from_checkpoint(scene, trained, tmp_path):
    _, ckpt, _ = trained
    det = get_detector("bev", epochs=1, lr=1e-9, **FAST)
    out = det.train(scene, "train", scene / "training" / "label_2", tmp_path / "w", seed=0, init_checkpoint=ckpt)
    s0 = torch.load(ckpt, weights_only=True)["state_dict"]
    s1 = torch.load(out, weights_only=True)["state_dict"]
    conv = [k for k in s0 if k.endswith("weight") and s0[k].dim() == 4]
    assert all(torch.allclose(s0[k], s1[k], atol=1e-5) for k in conv)
    other = get_detector("bev", epochs=1, widths=(8, 16, 16), progress=False)
    with pytest.raises(ConfigError, match="warm start"):
        other.train(scene, "train", scene / "training" / "label_2", tmp_path / "w2", seed=0, init_checkpoint=ckpt)


def test_device_option():
    auto, cpu = get_detector("bev", device="auto"), get_detector("bev", device="cpu")
    want = "cuda" if torch.cuda.is_available() else "cpu"
    assert auto.config()["device"] == want and cpu.config()["device"] == "cpu"
    if want == "cpu":  # same hash for resuming: auto on a CPU machine is a CPU run
        assert auto.config() == cpu.config()
        with pytest.raises(ConfigError, match="'cuda' but torch sees no CUDA device"):
            get_detector("bev", device="cuda").config()
    with pytest.raises(ConfigError, match="'device' parameter of the bev detector must be one of"):
        get_detector("bev", device="gpu")


def _view_frame(tmp_path, rule):
    """A frame's detector inputs on a dataset whose meta names ``rule`` as label_2's (None: none)."""
    import json

    from modest_bench.dataset import Dataset
    from test_detector_scene import IMAGE_SIZE, scene_calib

    root = build_scene_data(tmp_path / "view", n_train=1, n_test=1)
    meta = json.loads((root / "meta.json").read_text())
    if rule is not None:
        meta["label_2_rule"] = rule
    (root / "meta.json").write_text(json.dumps(meta))
    return Dataset(root), {"calib": scene_calib(), "image_size": IMAGE_SIZE}


@pytest.mark.parametrize("data_rule, option, kept", [
    ("corners-all", "label_2", {20, 8}), (None, "label_2", {20}),
    ("corners-all", "centre", {20}), (None, "corners-front", {20, 8})])
def test_view_rule_keeps_what_label_2_keeps(tmp_path, data_rule, option, kept):
    # a car in front; one beside the camera whose centre projects 4 degrees outside the
    # image (half-angle 42.4 deg) while its front corners are inside it; one far outside
    boxes = np.array([[20.0, 0.0, -1.0, 4.5, 1.9, 1.6, 0.0],
                      [8.0, 8.5, -1.0, 4.5, 1.9, 1.6, 0.0],
                      [5.0, 20.0, -1.0, 4.5, 1.9, 1.6, 0.0]])
    assert math.degrees(math.atan2(8.5, 8.0)) > math.degrees(math.atan2(640, 700)) > \
        math.degrees(math.atan2(8.5 - 0.95, 8.0 + 2.25))
    det = get_detector("bev", fov_rule=option, **FAST)
    ds, fr = _view_frame(tmp_path, data_rule)
    fr["fov_rule"] = det._data_fov_rule(ds)
    heat, reg, _ = make_targets(boxes, det.grid, small_area=det.small_area, heading=det.heading)
    out, scores = det._frame_boxes(fr, heat, reg, heat == 1.0)
    assert {int(round(x)) for x in out[:, 0]} == kept and np.all(scores == 1.0)
    assert det.config()["fov_rule"] == option


def test_view_rule_errors(tmp_path):
    from modest_bench.errors import DataError

    with pytest.raises(ConfigError, match="'fov_rule' parameter of the bev detector"):
        get_detector("bev", fov_rule="center")
    ds, _ = _view_frame(tmp_path, "corners-most")
    with pytest.raises(DataError, match=r"meta\.json: unknown label_2_rule 'corners-most'"):
        get_detector("bev", **FAST)._data_fov_rule(ds)


# ----------------------------------------------------------------------------- bad input
def test_bad_options_are_config_errors():
    with pytest.raises(ConfigError, match="'epochs' parameter of the bev detector"):
        get_detector("bev", epochs=0)
    with pytest.raises(ConfigError, match="bad options"):
        get_detector("bev", epochz=3)
    with pytest.raises(ConfigError, match="x_range"):
        get_detector("bev", x_range="far")
    with pytest.raises(ConfigError, match="'small_peak_kernel' parameter .*one of 1, 3, 5, 7"):
        get_detector("bev", small_peak_kernel=2)


def test_missing_label_file_names_it(scene, tmp_path):
    labels = tmp_path / "labels"
    labels.mkdir()
    for f in (scene / "ImageSets" / "train.txt").read_text().split()[1:]:
        (labels / f"{f}.txt").write_text("")
    with pytest.raises(ContractError, match=r"000000\.txt: label file is missing"):
        get_detector("bev", **FAST).train(scene, "train", labels, tmp_path / "m", seed=0)
    assert not (tmp_path / "m" / "bev.pt").exists()


def test_malformed_label_names_file_and_line(scene, tmp_path):
    labels = tmp_path / "labels"
    labels.mkdir()
    for f in (scene / "ImageSets" / "train.txt").read_text().split():
        (labels / f"{f}.txt").write_text("")
    (labels / "000003.txt").write_text("Dynamic 0 0 0 0 0 0 0 1.5 1.8 4.0 1 1.7 10 0\n"
                                       "Dynamic 0 0 0 0 0 0 0 1.5 -1 4.0 1 1.7 10 0.5\n")
    with pytest.raises(ContractError, match=r"000003\.txt:2: non-positive size"):
        get_detector("bev", **FAST).train(scene, "train", labels, tmp_path / "m", seed=0)


def test_bad_checkpoint_is_rejected_and_nothing_written(scene, tmp_path):
    bad = tmp_path / "x.pt"
    bad.write_bytes(b"not a checkpoint")
    out = tmp_path / "pred"
    with pytest.raises(ContractError, match="not a bev checkpoint"):
        get_detector("bev", **FAST).predict(scene, "test", bad, out)
    assert not out.exists()
    with pytest.raises(ContractError, match="checkpoint is missing"):
        get_detector("bev", **FAST).predict(scene, "test", tmp_path / "none.pt", out)


def test_torch_is_an_extra(scene, tmp_path):
    """The core (registry, bev options, selftrain) imports without torch; training says what to install."""
    import subprocess
    import sys

    code = ("import sys; sys.modules['torch'] = None\n"
            "import modest_bench.detectors, modest_bench.selftrain, modest_bench.detectors.bev as b\n"
            "from modest_bench.errors import ConfigError\n"
            "d = modest_bench.detectors.get_detector('bev')\n"
            "try:\n"
            f"    d.train({str(scene)!r}, 'train', {str(scene / 'training' / 'label_2')!r}, {str(tmp_path)!r}, 0)\n"
            "except ConfigError as e:\n"
            "    print(e)\n")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert "needs PyTorch: pip install 'modest-bench[detector]'" in p.stdout
    p = subprocess.run([sys.executable, "-c", "import sys, modest_bench.detectors.bev, modest_bench.cli.train; "
                        "print('torch' in sys.modules)"], capture_output=True, text=True)
    assert p.stdout.strip() == "False", p.stderr
