"""`modest-bench eval` / `validate` on a converted dataset (the synthetic Lyft world through
the real converter): GT handed back as predictions must score as the 41-point rule
says, per range, through --data DATA --split test."""

from __future__ import annotations

import json

import numpy as np
import pytest

from helpers import run_cli
from modest_bench.dataset import Dataset
from modest_bench.kitti import write_labels




def expected_r40(n_gt: int) -> float:
    """Perfect detections with distinct scores: min(n, 41) thresholds, precision 1."""
    return 0.0 if n_gt == 0 else 100.0 * (min(n_gt, 41) - 1) / 40


@pytest.fixture(scope="module")
def gt_as_predictions(tiny_lyft_data, tmp_path_factory):
    ds = Dataset(tiny_lyft_data)
    out = tmp_path_factory.mktemp("gtpred") / "oracle"
    rng = np.random.default_rng(0)
    total = 0
    for fid in ds.split("test"):
        lab = ds.labels(fid, "label_2")
        lab.score = rng.permutation(len(lab)) / max(len(lab), 1) * 0.5 + 0.5 - total * 1e-6
        total += len(lab)
        write_labels(out / f"{fid}.txt", lab.with_type("Dynamic"))
    return out


def test_oracle_on_converted_dataset(tiny_lyft_data, gt_as_predictions, tmp_path, capsys):
    code, out, err = run_cli(["validate", gt_as_predictions, "--data", tiny_lyft_data], capsys)
    assert code == 0 and "OK" in out, err
    res_path = tmp_path / "eval.json"
    code, out, err = run_cli(["eval", gt_as_predictions, "--data", tiny_lyft_data, "--split", "test",
                              "--json", res_path], capsys)
    assert code == 0, err
    res = json.loads(res_path.read_text())
    n_test = len(Dataset(tiny_lyft_data).split("test"))
    assert res["counts"]["frames"] == n_test and res["counts"]["gt"] > 0
    m = res["methods"]["oracle"]
    for rng, n in res["counts"]["gt_by_range"].items():
        for key in ("ap_bev_r40", "ap_3d_r40"):
            assert m[key]["0.5"][rng] == pytest.approx(expected_r40(n)), (key, rng, n)
        if n:
            assert m["max_recall_3d"]["0.5"]["all"][rng] == pytest.approx(100.0)
            assert m["label_quality_bev"]["0.5"][rng]["precision"] == pytest.approx(100.0)
    # every object (label_full) is at least the front-camera GT: recall can only drop
    code, _, err = run_cli(["eval", gt_as_predictions, "--data", tiny_lyft_data, "--gt-labels", "label_full",
                            "--json", tmp_path / "full.json"], capsys)
    assert code == 0, err
    full = json.loads((tmp_path / "full.json").read_text())
    assert full["counts"]["gt"] >= res["counts"]["gt"]
    assert (full["methods"]["oracle"]["label_quality_bev"]["0.5"]["0-80"]["recall"]
            <= m["label_quality_bev"]["0.5"]["0-80"]["recall"] + 1e-9)


def test_wrong_split_is_rejected(tiny_lyft_data, gt_as_predictions, capsys):
    code, _, err = run_cli(["validate", gt_as_predictions, "--data", tiny_lyft_data, "--split", "train"], capsys)
    assert code == 2 and ("missing frame" in err or "unknown frame" in err), err
