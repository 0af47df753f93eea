"""`modest-bench convert kitti`: a real 6-frame KITTI object folder imported as DATA
that eval, train and predict take (Table 3, "Sup. (KITTI)")."""

from __future__ import annotations

import json

import numpy as np
import pytest

from helpers import run_cli
from modest_bench.dataset import Dataset
from modest_bench.kitti import read_calib, read_labels

GROUP = {"Car": "Car", "Van": "Car", "Truck": "Truck", "Tram": "Truck", "Pedestrian": "Pedestrian",
         "Person_sitting": "Pedestrian", "Cyclist": "Cyclist"}


@pytest.fixture(scope="module")
def kitti(realdata):
    return realdata / "kitti"


@pytest.fixture(scope="module")
def kitti_data(kitti, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("kitti")
    (tmp / "train.txt").write_text("000000\n000001\n000002\n")
    (tmp / "test.txt").write_text("000003\n000004\n000005\n")
    out = tmp / "data"
    code, _, _ = run_cli(["convert", "kitti", "--raw", kitti, "--out", out, "--train-list", tmp / "train.txt",
                          "--test-list", tmp / "test.txt", "--workers", "1", "--quiet"])
    assert code == 0
    return out


def test_import_keeps_kitti_as_it_is(kitti, kitti_data):
    ds = Dataset(kitti_data)
    assert (ds.dataset, ds.protocol) == ("kitti", "kitti")
    assert ds.split("train") == ["000000", "000001", "000002"] and ds.split("test") == ds.split("val")
    assert ds.traversals == {}
    n = 0
    for fid in ds.split("train") + ds.split("test"):
        raw = (kitti / "training" / "velodyne" / f"{fid}.bin").read_bytes()
        assert ds.path("velodyne", fid, ".bin").read_bytes() == raw
        np.testing.assert_array_equal(ds.calib(fid).P2, read_calib(kitti / "training" / "calib" / f"{fid}.txt").P2)
        np.testing.assert_array_equal(ds.pose(fid), np.eye(4))
        # the label lines of the mobile types, read as plain text, grouped
        lines = [ln.split() for ln in (kitti / "training" / "label_2" / f"{fid}.txt").read_text().splitlines()]
        want = [(GROUP[p[0]], [float(v) for v in p[1:]]) for p in lines if p and p[0] in GROUP]
        got = ds.labels(fid)
        assert list(got.type) == [t for t, _ in want]
        for k, (_, vals) in enumerate(want):
            np.testing.assert_allclose(got.loc[k], vals[10:13])
            np.testing.assert_allclose(got.dims[k], vals[7:10])
            np.testing.assert_allclose(got.bbox[k], vals[3:7])
            assert got.ry[k] == vals[13] and got.occluded[k] == vals[1]
        assert read_labels(ds.path("label_full", fid)).loc.tolist() == got.loc.tolist()
        n += len(want)
    meta = json.loads((kitti_data / "meta.json").read_text())
    assert sum(meta["counts"]["gt"]["label_2"].values()) == n > 5


def test_eval_train_predict_take_it(kitti_data, tmp_path, capsys):
    pytest.importorskip("torch")
    code, _, err = run_cli(["train", "--data", kitti_data, "--labels", kitti_data / "training" / "label_2",
                            "--work", tmp_path / "m", "-o", "epochs=1", "-o", "widths=[8,8,16]",
                            "-o", "progress=false"], capsys)
    assert code == 0, err
    code, _, err = run_cli(["predict", "--data", kitti_data, "--checkpoint", tmp_path / "m" / "bev.pt",
                            "--split", "test", "--out", tmp_path / "pred", "-o", "progress=false"], capsys)
    assert code == 0, err
    assert sorted(p.stem for p in (tmp_path / "pred").glob("*.txt")) == ["000003", "000004", "000005"]
    code, out, err = run_cli(["eval", tmp_path / "pred", "--data", kitti_data, "--json", tmp_path / "r.json"], capsys)
    assert code == 0, err
    result = json.loads((tmp_path / "r.json").read_text())
    assert result["protocol"]["name"] == "kitti" and result["counts"]["frames"] == 3


def test_bad_input_names_the_file(kitti, tmp_path, capsys):
    raw = tmp_path / "raw"
    for kind in ("velodyne", "calib", "label_2", "image_2"):
        (raw / "training" / kind).mkdir(parents=True)
        for p in (kitti / "training" / kind).iterdir():
            (raw / "training" / kind / p.name).write_bytes(p.read_bytes())
    (raw / "training" / "label_2" / "000004.txt").write_text("Car 0 0 0 1 2 3 4 1.5 x 4 1 1 10 0\n")
    code, _, err = run_cli(["convert", "kitti", "--raw", raw, "--out", tmp_path / "out", "--quiet"], capsys)
    assert code == 2 and "000004.txt:1" in err and "'x' is not a number" in err
    assert not (tmp_path / "out").exists()
