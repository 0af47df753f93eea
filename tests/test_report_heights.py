"""The report's label-heights table on a hand-made case: labels moved up and shortened by
known amounts must read back as those amounts, per range."""

from __future__ import annotations

import numpy as np

from modest_bench.dataset import Dataset
from modest_bench.kitti import Labels, read_labels, write_labels
from modest_bench.report import label_heights, label_heights_table

from test_detector_scene import build_scene_data


def test_label_heights_reads_back_known_shifts(tmp_path):
    data = build_scene_data(tmp_path / "data", n_train=6, n_test=2, seed=4)
    frames = Dataset(data).split("train")
    moved = tmp_path / "moved"
    moved.mkdir()
    n = 0
    for f in frames:
        g = read_labels(data / "training" / "label_2" / f"{f}.txt")
        loc, dims = g.loc.copy(), g.dims.copy()
        loc[:, 1] -= 0.3  # camera y is down: 0.3 m up
        dims[:, 0] -= 0.2
        loc[:, 0] += 0.5  # 0.5 m aside in BEV: still the nearest GT within 1 m
        write_labels(moved / f"{f}.txt", Labels.from_boxes(loc, dims, g.ry, type=list(g.type)))
        n += len(g)
    (moved / f"{frames[0]}.txt").write_text("")  # a frame without labels counts nothing
    n -= len(read_labels(data / "training" / "label_2" / f"{frames[0]}.txt"))
    h = label_heights(data, {"moved": moved}, frames, ranges=((0, 30), (30, 80)))["moved"]
    assert sum(c["n"] for c in h.values()) == n > 0
    for c in h.values():
        if c["n"]:
            assert np.isclose(c["bottom"], 0.3) and np.isclose(c["height"], -0.2)
    table = label_heights_table({"moved": h})
    assert "| moved | " in table and "+0.30 / -0.20" in table
