"""Oracle label sets (modest_bench.oracles): the split of a round's labels by GT against
shapely, and the sets of a real self-training workspace against the files they come from."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
from shapely.geometry import Polygon

from modest_bench.errors import ContractError
from modest_bench.kitti import Labels, read_labels, write_labels
from modest_bench.oracles import SETS, split_by_gt, write_oracle_sets
from modest_bench.selftrain import selftrain

from test_selftrain import plugin  # noqa: F401  (the tiny detector plug-in, a fixture)


def _poly(x, z, l, w, ry):
    # KITTI camera box footprint in the x-z plane: length along (cos ry, -sin ry)
    c, s = np.cos(ry), np.sin(ry)
    u, v = np.array([c, -s]), np.array([s, c])
    pts = [np.array([x, z]) + a * l / 2 * u + b * w / 2 * v for a, b in ((1, 1), (1, -1), (-1, -1), (-1, 1))]
    return Polygon(pts)


def _labels(rows, types=None):
    loc = [(x, 1.5, z) for x, z, *_ in rows]
    dims = [(1.6, w, l) for _, _, l, w, _ in rows]
    return Labels.from_boxes(loc, dims, [r[4] for r in rows], type=types or "Dynamic")


def test_split_by_gt_matches_shapely(tmp_path):
    gt_rows = [(0.0, 20.0, 4.0, 2.0, 0.3), (5.0, 30.0, 4.0, 2.0, 0.0)]
    lab_rows = [
        (0.0, 20.0, 4.0, 2.0, 0.3),     # the object itself
        (0.5, 20.5, 4.0, 2.0, 0.6),     # rotated and shifted, still on it
        (8.0, 30.0, 4.0, 2.0, 0.0),     # 3 m along its length: IoU 2 / 14 with the second
        (-8.0, 40.0, 0.6, 0.6, 0.0),    # on nothing
        (9.0, 12.0, 4.0, 2.0, 0.0),     # on the DontCare region only
    ]
    gt = _labels(gt_rows + [(9.0, 12.0, 4.0, 2.0, 0.0)], types=["Car", "Truck", "DontCare"])
    (tmp_path / "gt").mkdir()
    (tmp_path / "lab").mkdir()
    write_labels(tmp_path / "gt" / "000001.txt", gt)
    write_labels(tmp_path / "lab" / "000001.txt", _labels(lab_rows))
    lines = (tmp_path / "lab" / "000001.txt").read_text().splitlines()
    gpolys = [_poly(*r) for r in gt_rows]
    expect = []
    for r in lab_rows:
        p = _poly(*r)
        expect.append(max(p.intersection(g).area / p.union(g).area for g in gpolys) >= 0.25)
    assert expect == [True, True, False, False, False]  # the case is the one meant
    true, false = split_by_gt(tmp_path / "lab", tmp_path / "gt", ["000001"])["000001"]
    assert true == [ln for ln, e in zip(lines, expect) if e]
    assert false == [ln for ln, e in zip(lines, expect) if not e]
    # a stricter IoU moves the shifted label to the false ones, by shapely's IoU of it
    p = _poly(*lab_rows[1])
    iou = p.intersection(gpolys[0]).area / p.union(gpolys[0]).area
    true, false = split_by_gt(tmp_path / "lab", tmp_path / "gt", ["000001"], iou=iou + 0.01)["000001"]
    assert true == lines[:1] and false == lines[1:]


def test_split_by_gt_names_a_broken_file(tmp_path):
    (tmp_path / "gt").mkdir()
    (tmp_path / "lab").mkdir()
    (tmp_path / "gt" / "000001.txt").write_text("")
    (tmp_path / "lab" / "000001.txt").write_text("Dynamic 0 0 0 0 0 0 0 1.5 1.6\n")
    with pytest.raises(ContractError, match="000001.txt"):
        split_by_gt(tmp_path / "lab", tmp_path / "gt", ["000001"])


def _boxes(path):
    lab = read_labels(path)
    return Counter(tuple(np.round(b, 4)) for b in lab.boxes_camera())


def test_oracle_sets_of_a_real_round(plugin, tiny_lyft_seeds, tiny_lyft_pp, tmp_path):
    work = tmp_path / "work"
    selftrain(tiny_lyft_pp, work, seeds=tiny_lyft_seeds, detector="tiny", rounds=1, pp_filter=True,
              workers=1, progress=False)
    labels = work / "round_01" / "labels"
    frames = sorted(p.stem for p in labels.glob("*.txt"))
    before = {f: (labels / f"{f}.txt").read_bytes() for f in frames}
    sets = write_oracle_sets(work, 1, tmp_path / "oracles", workers=1)
    assert sorted(sets) == sorted(SETS)
    gt_dir = tiny_lyft_pp / "training" / "label_2"
    n_true = n_false = n_view = n_pp = n_gt = 0
    for f in frames:
        assert (labels / f"{f}.txt").read_bytes() == before[f]  # inputs are never modified
        for n in SETS:
            assert (sets[n] / f"{f}.txt").is_file()
        assert (sets["gt"] / f"{f}.txt").read_bytes() == (gt_dir / f"{f}.txt").read_bytes()
        gt, view, pp = (_boxes(sets[n] / f"{f}.txt") for n in ("gt", "gt_view", "gt_pp"))
        assert not (view - gt) and not (pp - view)  # each filter only drops GT boxes
        lines = [ln for ln in (labels / f"{f}.txt").read_text().splitlines() if ln.strip()]
        true = [ln for ln in (sets["labels_true"] / f"{f}.txt").read_text().splitlines() if ln.strip()]
        mixed = [ln for ln in (sets["gt_pp_false"] / f"{f}.txt").read_text().splitlines() if ln.strip()]
        pp_lines = [ln for ln in (sets["gt_pp"] / f"{f}.txt").read_text().splitlines() if ln.strip()]
        assert mixed[:len(pp_lines)] == pp_lines
        false = mixed[len(pp_lines):]
        # the round's labels, each in one of the two (the false ones without a score column)
        assert Counter(true) + Counter(false) == \
            Counter(ln if ln in set(true) else " ".join(ln.split()[:15]) for ln in lines)
        # each true label overlaps a GT box by shapely's IoU >= 0.25, each false one does not
        g = read_labels(gt_dir / f"{f}.txt")
        gpolys = [_poly(b[0], b[2], b[3], b[5], b[6]) for b, t in zip(g.boxes_camera(), g.type) if t != "DontCare"]
        for group, want in ((true, True), (false, False)):
            for ln in group:
                v = ln.split()
                p = _poly(float(v[11]), float(v[13]), float(v[10]), float(v[9]), float(v[14]))
                best = max((p.intersection(q).area / p.union(q).area for q in gpolys), default=0.0)
                assert (best >= 0.25) is want, (f, ln, best)
        n_true += len(true); n_false += len(false)
        n_view += sum(view.values()); n_pp += sum(pp.values()); n_gt += sum(gt.values())
    assert sorted(p.stem for p in sets["gt"].glob("*.txt")) == frames
    assert n_true + n_false == sum(len(read_labels(labels / f"{f}.txt")) for f in frames)
    assert n_true > 0 and n_gt >= n_view > n_pp > 0  # the PP filter drops some GT (parked cars)
