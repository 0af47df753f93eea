"""`modest-bench eval` as a user runs it (the console entry point), and `evaluate()`:
folders and result.pkl, --data and --gt, JSON layout, tables, plots, and bad input
(one line, exit code 2, nothing written, inputs untouched)."""

from __future__ import annotations

import hashlib
import json
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest

from helpers import run_cli
from modest_bench.evaluation import evaluate, latex_table, markdown_table
from modest_bench.kitti import Labels, write_labels
from test_eval_slow import assert_close, random_world, slow_evaluate


def write_set(folder: Path, labels: dict):
    folder.mkdir(parents=True, exist_ok=True)
    for fid, lab in labels.items():
        write_labels(folder / f"{fid}.txt", lab)
    return folder


def to_result_pkl(path: Path, labels: dict, protocol=4):
    """The OpenPCDet layout: dimensions are l h w."""
    out = []
    for fid, lab in labels.items():
        n = len(lab)
        out.append({"frame_id": fid, "name": np.array(["Dynamic"] * n), "score": np.asarray(lab.score, np.float32),
                    "location": lab.loc.astype(np.float32), "dimensions": lab.dims[:, [2, 0, 1]].astype(np.float32),
                    "rotation_y": lab.ry.astype(np.float32), "bbox": lab.bbox, "alpha": lab.alpha,
                    "truncated": lab.truncated, "occluded": lab.occluded})
    path.write_bytes(pickle.dumps(out, protocol=protocol))
    return path


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("evalworld")
    gt, pred, frames = random_world(3, n_frames=30)
    _, pred_b, _ = random_world(4, n_frames=30)
    write_set(root / "gt", gt)
    write_set(root / "det_a", pred)
    write_set(root / "det_b", pred_b)
    seeds = {f: Labels(lab.type, lab.truncated, lab.occluded, lab.alpha, lab.bbox, lab.dims, lab.loc, lab.ry)
             for f, lab in pred.items()}
    write_set(root / "seeds", {f: s.with_type("Dynamic") for f, s in seeds.items()})
    # a converted-dataset-shaped folder: meta.json, ImageSets/test.txt, training/label_2
    data = root / "DATA"
    write_set(data / "training" / "label_2", gt)
    (data / "ImageSets").mkdir(parents=True)
    (data / "ImageSets" / "test.txt").write_text("".join(f + "\n" for f in frames))
    (data / "meta.json").write_text("{}")
    return {"root": root, "gt": gt, "pred": pred, "pred_b": pred_b, "frames": frames, "data": data}




def tree_hash(folder: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(folder.rglob("*")):
        if p.is_file():
            h.update(p.name.encode() + p.read_bytes())
    return h.hexdigest()


def test_evaluate_matches_slow_reference(world):
    from modest_bench.evaluation.protocol import get_protocol

    res = evaluate({"a": world["root"] / "det_a"}, gt_dir=world["root"] / "gt")
    slow = slow_evaluate(world["gt"], world["pred"], world["frames"], get_protocol())
    assert_close(res["methods"]["a"], slow)
    assert res["counts"] == {"frames": 30, "gt": sum(len(v) for v in world["gt"].values()),
                             "pred": sum(len(v) for v in world["pred"].values()),
                             "gt_by_range": res["counts"]["gt_by_range"]}
    assert res["tool"]["name"] == "modest-bench" and res["protocol"]["range_mode"] == "hard"


def test_cli_json_layout_and_table(world, tmp_path, capsys):
    r = world["root"]
    before = tree_hash(r)
    out = tmp_path / "res.json"
    code, stdout, err = run_cli(["eval", r / "det_a", r / "det_b", r / "seeds", "--gt", r / "gt",
                                 "--json", out, "--name", "A", "--name", "B", "--name", "S",
                                 "--latex", "--plots", tmp_path / "plots"], capsys)
    assert code == 0, err
    res = json.loads(out.read_text())
    assert list(res["methods"]) == ["A", "B", "S"]
    m = res["methods"]["A"]
    for key in ("ap_bev_r40", "ap_3d_r40", "ap_bev_r11", "ap_3d_r11"):
        assert set(m[key]) == {"0.25", "0.5"}
        assert set(m[key]["0.25"]) == {"0-30", "30-50", "50-80", "0-80"}
    assert set(m["max_recall_bev"]["0.5"]) == {"Car", "Truck", "Pedestrian", "Cyclist", "all"}
    assert set(m["label_quality_bev"]["0.25"]["0-80"]) >= {"precision", "recall"}
    assert res["methods"]["S"]["has_score"] is False and m["has_score"] is True
    cur = res["curves"]["A"]["3d"]["0.5"]["30-50"]
    assert len(cur["precision"]) == 41 and len(cur["recall"]) == 41
    # the table: one row per method, AP_BEV / AP_3D per range
    row = next(line for line in stdout.splitlines() if line.startswith("| A |"))
    bev, d3 = m["ap_bev_r40"]["0.25"]["0-30"], m["ap_3d_r40"]["0.25"]["0-30"]
    assert f"{bev:.1f} / {d3:.1f}" in row
    assert "\\begin{tabular}" in stdout
    assert sorted(p.name for p in (tmp_path / "plots").iterdir()) == [
        "pr_3d_iou0.25.png", "pr_3d_iou0.5.png", "pr_bev_iou0.25.png", "pr_bev_iou0.5.png"]
    assert (tmp_path / "plots" / "pr_bev_iou0.25.png").read_bytes()[:4] == b"\x89PNG"
    assert tree_hash(r) == before, "inputs were modified"


def test_data_split_and_result_pkl_give_the_same_numbers(world, tmp_path, capsys):
    pkl = to_result_pkl(tmp_path / "result.pkl", world["pred"])
    a = evaluate({"pkl": pkl}, data=world["data"], split="test")
    b = evaluate({"txt": world["root"] / "det_a"}, gt_dir=world["root"] / "gt")
    # result.pkl holds float32 boxes: tiny IoU differences only
    assert_close(a["methods"]["pkl"], {k: v for k, v in b["methods"]["txt"].items()
                                       if k.startswith(("ap_", "max_recall"))}, tol=0.01)
    code, stdout, err = run_cli(["eval", pkl, "--data", world["data"], "--split", "test"], capsys)
    assert code == 0, err
    # a result.pkl is named after its folder (OpenPCDet writes .../epoch_N/result.pkl)
    assert f"| {pkl.parent.name} |" in stdout


def test_frames_subset_and_soft_mode(world, tmp_path, capsys):
    r = world["root"]
    sub = world["frames"][:10]
    (tmp_path / "frames.txt").write_text("\n".join(sub) + "\n")
    sub_pred = tmp_path / "sub"
    write_set(sub_pred, {f: world["pred"][f] for f in sub})
    out = tmp_path / "o.json"
    code, _, err = run_cli(["eval", sub_pred, "--gt", r / "gt", "--frames", tmp_path / "frames.txt",
                            "--range-mode", "soft", "--iou", "0.3", "--json", out], capsys)
    assert code == 0, err
    res = json.loads(out.read_text())
    assert res["counts"]["frames"] == 10 and res["protocol"]["range_mode"] == "soft"
    assert list(res["methods"]["sub"]["ap_bev_r40"]) == ["0.3"]


def test_markdown_and_latex_helpers(world):
    res = evaluate({"a": world["root"] / "det_a"}, gt_dir=world["root"] / "gt")
    md = markdown_table(res, iou=0.25, kinds=("ap", "label_quality", "max_recall"))
    assert md.count("| a |") == 3 and "Precision / Recall" in md and "Pedestrian" in md
    tex = latex_table(res, iou=0.5, interp="r11")
    assert "(R11)" in tex and tex.count("\\begin{tabular}") == 1


def test_class_recall_table_is_the_result_by_class_and_range(world):
    """The supplementary's per-class, per-range recall: every cell is the result's number."""
    res = evaluate({"a": world["root"] / "det_a"}, gt_dir=world["root"] / "gt")
    md = markdown_table(res, iou=0.5, kinds=("class_recall",))
    rows = {line.split(" | ")[0].lstrip("| "): line.strip("| ").split(" | ")[1:]
            for line in md.splitlines() if line.startswith("| a ")}
    ranges = [f"{lo:g}-{hi:g}" for lo, hi in res["protocol"]["ranges"]]
    rec = res["methods"]["a"]["max_recall_bev"]["0.5"]
    assert sorted(rows) == sorted(f"a {c}" for c in res["protocol"]["classes"])
    for c in res["protocol"]["classes"]:
        want = ["-" if rec[c][r] is None else f"{rec[c][r]:.1f}" for r in ranges]
        assert rows[f"a {c}"] == want


@pytest.mark.parametrize("case", ["both_gt_sources", "no_gt_source", "names_mismatch", "dup_names",
                                  "missing_frame", "bad_iou", "split_with_gt"])
def test_cli_bad_usage_exit_2_nothing_written(world, tmp_path, capsys, case):
    r = world["root"]
    out = tmp_path / "o.json"
    det = r / "det_a"
    args = {
        "both_gt_sources": ["eval", det, "--gt", r / "gt", "--data", world["data"]],
        "no_gt_source": ["eval", det],
        "names_mismatch": ["eval", det, "--gt", r / "gt", "--name", "x", "--name", "y"],
        "dup_names": ["eval", det, det, "--gt", r / "gt"],
        "missing_frame": None,
        "bad_iou": ["eval", det, "--gt", r / "gt", "--iou", "1.5"],
        "split_with_gt": ["eval", det, "--gt", r / "gt", "--split", "train"],
    }[case]
    if case == "missing_frame":
        partial = tmp_path / "partial"
        shutil.copytree(det, partial)
        (partial / f"{world['frames'][5]}.txt").unlink()
        args = ["eval", partial, "--gt", r / "gt"]
    code, stdout, err = run_cli(args + ["--json", out], capsys)
    assert code == 2, (case, err)
    # click prints usage lines before a usage error; a bad input is one line
    assert err.strip().splitlines()[-1].startswith("Error:") and "Traceback" not in err, err
    if case in ("missing_frame", "bad_iou"):
        assert len(err.strip().splitlines()) == 1, err
    assert not out.exists()
    if case == "missing_frame":
        assert f"{world['frames'][5]}.txt" in err and "missing frame" in err


def test_realdata_kitti_labels(realdata, tmp_path):
    """Real KITTI label files (with DontCare and Misc lines) as GT under the kitti preset,
    perfect predictions: 9 pooled objects, so R40 = 8/40 and R11 = 3/11."""
    from modest_bench.kitti import read_labels

    gt_dir = realdata / "kitti" / "training" / "label_2"
    pred = tmp_path / "pred"
    keep = {"Car", "Van", "Truck", "Tram", "Pedestrian", "Person_sitting", "Cyclist"}
    n = 0
    for p in sorted(gt_dir.glob("*.txt")):
        lab = read_labels(p, types=keep)
        n += len(lab)
        lab.score = np.linspace(0.9, 0.5, len(lab))
        write_labels(pred / p.name, lab)
    assert n == 9
    res = evaluate({"perfect": pred}, gt_dir=gt_dir, protocol="kitti")
    m = res["methods"]["perfect"]
    assert res["counts"]["gt"] == 9
    assert m["ap_bev_r40"]["0.5"]["0-80"] == pytest.approx(20.0)
    assert m["ap_3d_r11"]["0.5"]["0-80"] == pytest.approx(300 / 11)
    assert m["max_recall_3d"]["0.5"]["all"]["0-80"] == pytest.approx(100.0)
    assert m["label_quality_bev"]["0.5"]["0-80"]["precision"] == pytest.approx(100.0)
