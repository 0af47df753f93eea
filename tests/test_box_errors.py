"""Box errors against GT (modest_bench.box_errors) on hand-made cases: labels moved and
resized by known amounts read back as those amounts, per range; the IoU 0.5 shortfall of
hand-placed boxes, each failing for one known reason, against IoUs computed by shapely."""

from __future__ import annotations

import math

import numpy as np
from shapely.geometry import Polygon

from modest_bench.box_errors import iou_shortfall, iou_shortfall_table, label_box_errors, label_box_table
from modest_bench.dataset import Dataset
from modest_bench.kitti import Labels, read_labels, write_labels

from test_detector_scene import build_scene_data


def test_label_box_errors_read_back_known_shifts(tmp_path):
    data = build_scene_data(tmp_path / "data", n_train=6, n_test=2, seed=4)
    frames = Dataset(data).split("train")
    moved = tmp_path / "moved"
    moved.mkdir()
    n = 0
    for f in frames:
        g = read_labels(data / "training" / "label_2" / f"{f}.txt")
        loc, dims = g.loc.copy(), g.dims.copy()
        loc[:, 1] -= 0.3  # camera y is down: 0.3 m up
        dims[:, 0] -= 0.2  # h w l
        dims[:, 1] += 0.1
        dims[:, 2] -= 0.4
        loc[:, 0] += 0.5  # 0.5 m aside in BEV: still the nearest GT within 1 m
        write_labels(moved / f"{f}.txt", Labels.from_boxes(loc, dims, g.ry, type=list(g.type)))
        n += len(g)
    (moved / f"{frames[0]}.txt").write_text("")  # a frame without labels counts nothing
    n -= len(read_labels(data / "training" / "label_2" / f"{frames[0]}.txt"))
    e = label_box_errors(data, {"moved": moved}, frames, ranges=((0, 30), (30, 80)))["moved"]
    assert sum(c["n"] for c in e.values()) == n > 0
    for c in e.values():
        if c["n"]:
            assert np.allclose([c["bottom"], c["height"], c["length"], c["width"]], [0.3, -0.2, -0.4, 0.1])
    assert "+0.30 / -0.20" in label_box_table({"moved": e})
    assert "-0.40 / +0.10" in label_box_table({"moved": e}, ("length", "width"))


def _poly(x, z, l, w, ry):
    """A camera box's BEV footprint in (x, z), built independently of modest_bench.iou."""
    c, s = math.cos(ry), math.sin(ry)
    pts = [(dl * l / 2, dw * w / 2) for dl, dw in ((1, 1), (1, -1), (-1, -1), (-1, 1))]
    # KITTI ry turns the length axis from camera x towards -z
    return Polygon([(x + u * c + v * s, z - u * s + v * c) for u, v in pts])


def _iou(a, b):
    pa, pb = _poly(*a), _poly(*b)
    return pa.intersection(pb).area / pa.union(pb).area


def test_iou_shortfall_names_the_error_that_costs_iou_half(tmp_path):
    data = build_scene_data(tmp_path / "data", n_train=2, n_test=2, seed=5)
    ds = Dataset(data)
    fid = ds.split("test")[0]
    # one hand-placed car per range, replacing the frame's GT (x z l w ry, camera)
    gt = [(2.0, 10.0, 4.0, 2.0, 0.0), (-3.0, 40.0, 4.0, 2.0, 0.3), (1.0, 60.0, 4.0, 2.0, -0.2), (5.0, 20.0, 4.0, 2.0, 1.0)]
    pred = [(2.0, 10.0, 1.6, 2.0, 0.0),    # too short: IoU 0.4, the GT's size fixes it
            (-3.0 + 1.5 * math.cos(0.3), 40.0 - 1.5 * math.sin(0.3), 4.0, 2.0, 0.3),  # 1.5 m along: centre
            (1.0, 60.0, 4.0, 2.0, -0.2 + math.radians(60)),  # turned 60 degrees: yaw
            (5.0, 20.0, 3.5, 2.0, 1.0)]    # good enough as it is
    want_iou = [_iou(g, p) for g, p in zip(gt, pred)]
    assert 0.25 <= min(want_iou[:3]) and max(want_iou[:3]) < 0.5 <= want_iou[3]

    def write(folder, boxes):
        folder.mkdir(exist_ok=True)
        b = np.array(boxes)
        loc = np.column_stack([b[:, 0], np.full(len(b), 1.6), b[:, 1]])
        dims = np.column_stack([np.full(len(b), 1.5), b[:, 3], b[:, 2]])
        write_labels(folder / f"{fid}.txt", Labels.from_boxes(loc, dims, b[:, 4], type=["Car"] * len(b)))

    write(data / "training" / "label_2", gt)
    write(tmp_path / "pred", pred + [(30.0, 30.0, 4.0, 2.0, 0.0)])  # a false positive changes nothing
    s = iou_shortfall(data, {"p": tmp_path / "pred"}, [fid], ranges=((0, 30), (30, 50), (50, 80)))["p"]
    # 0-30 m: the short box (fixed only by size) and the good one
    assert s["0-30"] == {"n": 2, "reach": 50.0, "size": 100.0, "yaw": 50.0, "centre": 50.0}
    assert s["30-50"] == {"n": 1, "reach": 0.0, "size": 0.0, "yaw": 0.0, "centre": 100.0}
    assert s["50-80"] == {"n": 1, "reach": 0.0, "size": 0.0, "yaw": 100.0, "centre": 0.0}
    assert "50 / 100 / 50 / 50 (2)" in iou_shortfall_table({"p": s})


def test_iou_shortfall_ignores_boxes_below_the_low_iou(tmp_path):
    data = build_scene_data(tmp_path / "data", n_train=2, n_test=2, seed=5)
    fid = Dataset(data).split("test")[0]
    far = tmp_path / "pred"
    far.mkdir()
    write_labels(far / f"{fid}.txt", Labels.from_boxes([[500.0, 1.6, 500.0]], [[1.5, 2.0, 4.0]], [0.0]))
    s = iou_shortfall(data, {"p": far}, [fid])["p"]
    assert all(c["n"] == 0 and c["reach"] is None for c in s.values())
    assert iou_shortfall_table({"p": s}).count("| - ") == 3
