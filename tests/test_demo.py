"""The main job as a user runs it, on the tiny world: one end-to-end run, then a rerun
that must resume without retraining; the report must say what the evaluator says."""

import json
import os

import pytest

from helpers import run_cli
from modest_bench.evaluation import evaluate
from modest_bench.report import findings




@pytest.fixture(scope="module")
def demo_out(tmp_path_factory, tiny_lyft_raw):
    out = tmp_path_factory.mktemp("demo") / "out"
    out.mkdir()
    os.symlink(tiny_lyft_raw, out / "raw")  # the session's tiny world: no second synth
    code = run_cli(["demo", "--preset", "tiny", "--rounds", "1", "--out", str(out), "--workers", "2",
                "--epochs", "1"]).code
    assert code == 0
    return out


def test_report_rows_are_the_evaluators_numbers(demo_out):
    work = demo_out / "work"
    preds = {"MODEST-PP (R0)": work / "modest-pp" / "round_00" / "pred_test",
             "MODEST (R0)": work / "modest" / "round_00" / "pred_test",
             "MODEST (R1)": work / "modest" / "round_01" / "pred_test",
             "Supervised": work / "supervised" / "round_00" / "pred_test"}
    fresh = evaluate({k: str(v) for k, v in preds.items()}, data=str(demo_out / "data"), split="test")
    saved = json.loads((demo_out / "eval_test.json").read_text())
    report = (demo_out / "report.md").read_text()
    for name in preds:
        for metric in ("ap_bev_r40", "ap_3d_r40"):
            assert saved["methods"][name][metric] == fresh["methods"][name][metric]
        row = next(line for line in report.splitlines() if line.startswith(f"| {name} |"))
        bev = fresh["methods"][name]["ap_bev_r40"]["0.25"]["0-80"]
        assert row.split("|")[5].strip().startswith(f"{bev:.1f} /")
    quality = json.loads((demo_out / "eval_labels_train.json").read_text())
    frames = sorted(json.loads((demo_out / "seeds" / "modest" / "manifest.json").read_text())["frames"])
    seeds = evaluate({"MODEST seeds": str(demo_out / "seeds" / "modest")}, data=str(demo_out / "data"),
                     split="train", frames=frames)
    q = seeds["methods"]["MODEST seeds"]["label_quality_bev"]["0.25"]["0-80"]
    assert quality["methods"]["MODEST seeds"]["label_quality_bev"]["0.25"]["0-80"] == q
    assert q["precision"] > 0
    assert f"| MODEST seeds | " in report and f"{q['precision']:.1f} / {q['recall']:.1f} |" in report
    # what the false seeds lie on: the small ones counted from the files themselves (KITTI
    # w, l, z), the false ones split without loss, the report's row the evaluator's
    small = 0
    for f in (demo_out / "seeds" / "modest").glob("*.txt"):
        for line in f.read_text().splitlines():
            v = line.split()
            small += float(v[9]) * float(v[10]) < 1.5 and 0 <= float(v[13]) < 80
    assert q["small"]["n_pred"] == small > 0
    assert q["false_on_gt"] + q["false_on_nothing"] == q["n_pred"] - q["tp_pred"]
    sm = q["small"]
    assert sm["false_on_gt"] + sm["false_on_nothing"] == sm["n_pred"] - sm["tp_pred"]
    assert (f"| MODEST seeds | {q['false_on_gt']} | {q['false_on_nothing']} | {sm['n_pred']} | "
            f"{sm['precision']:.1f} | {sm['false_on_gt']} | {sm['false_on_nothing']} |") in report
    for png in ("pp_histogram.png", "ap_vs_round.png"):
        assert (demo_out / "figures" / png).stat().st_size > 1000


def test_rows_learn_from_the_same_frames(demo_out):
    seeds = demo_out / "seeds"
    frames = sorted(json.loads((seeds / "modest" / "manifest.json").read_text())["frames"])
    assert frames and sorted(json.loads((seeds / "modest-pp" / "manifest.json").read_text())["frames"]) == frames
    gt = sorted(p.stem for p in (seeds / "gt").glob("*.txt"))
    assert gt == frames
    for fid in frames:
        assert (seeds / "gt" / f"{fid}.txt").read_text() == \
            (demo_out / "data" / "training" / "label_2" / f"{fid}.txt").read_text()


def test_findings_follow_the_numbers(demo_out):
    test = json.loads((demo_out / "eval_test.json").read_text())
    quality = json.loads((demo_out / "eval_labels_train.json").read_text())
    saved = json.loads((demo_out / "findings.json").read_text())
    assert [f["holds"] for f in saved] == [ok for _, ok, _ in findings(test, quality, 1)]
    p = {n: quality["methods"][n]["label_quality_bev"]["0.25"]["0-80"]["precision"]
         for n in ("MODEST seeds", "MODEST-PP seeds")}
    assert saved[0]["holds"] == (p["MODEST seeds"] > p["MODEST-PP seeds"])


def test_rerun_resumes_without_retraining(demo_out):
    done = sorted((demo_out / "work").glob("*/round_*/DONE"))
    assert len(done) == 4  # MODEST R0, R1; MODEST-PP R0; supervised R0
    before = {p: p.stat().st_mtime_ns for p in done}
    report = (demo_out / "report.md").read_text()
    assert run_cli(["demo", "--preset", "tiny", "--rounds", "1", "--out", str(demo_out), "--workers", "2",
                "--epochs", "1"]).code == 0
    assert {p: p.stat().st_mtime_ns for p in done} == before
    strip = lambda s: s.split("## Time per stage")[0]  # noqa: E731
    assert strip((demo_out / "report.md").read_text()) == strip(report)


def test_bad_options_exit_2(tmp_path):
    assert run_cli(["demo", "--preset", "huge", "--out", str(tmp_path / "x")]).code == 2
    assert run_cli(["demo", "--rounds", "-1", "--out", str(tmp_path / "x")]).code == 2
    assert not (tmp_path / "x").exists()


def test_report_shows_every_round_per_class(demo_out):
    """The per-round tables repeat each round's own eval.json (trend, IoU 0.5, per-class recall)."""
    report = (demo_out / "report.md").read_text()
    lines = report.splitlines()
    trend = lines.index("## MODEST round by round on test (0-80 m; change from R0 in brackets)")
    per_class = lines.index("### Max recall per class, per round (BEV IoU 0.25, 0-80 m)")
    r0, r1 = (json.loads((demo_out / "work" / "modest" / f"round_0{r}" / "eval.json").read_text())["methods"][f"R{r}"]
              for r in (0, 1))
    rows = [ln for ln in lines[trend:trend + 6] if ln.startswith("| R")]
    assert len(rows) == 2
    b0, b1 = r0["ap_bev_r40"]["0.5"]["0-80"], r1["ap_bev_r40"]["0.5"]["0-80"]
    assert rows[1].split("|")[3].strip() == f"{b1:.1f} ({b1 - b0:+.1f})"
    rec = [ln for ln in lines[per_class:per_class + 6] if ln.startswith("| R1 |")][0].split("|")[2:-1]
    classes = list(json.loads((demo_out / "eval_test.json").read_text())["protocol"]["classes"]) + ["all"]
    assert [c.strip() for c in rec] == [f"{r1['max_recall_bev']['0.25'][c]['0-80']:.1f}" for c in classes]


def test_report_says_why_iou_half_is_missed(demo_out):
    """The shortfall table: a row per round and the supervised one, each the json's cells,
    the json what iou_shortfall finds in those rounds' test predictions."""
    from modest_bench.box_errors import iou_shortfall
    from modest_bench.dataset import Dataset

    lines = (demo_out / "report.md").read_text().splitlines()
    at = lines.index("### Why IoU 0.5 is missed (test, per round)")
    rows = {ln.split("|")[1].strip(): ln.split("|")[2:-1] for ln in lines[at:at + 10]
            if ln.startswith("| ") and "---" not in ln and not ln.startswith("| method")}
    assert list(rows) == ["R0", "R1", "Supervised"]
    s = json.loads((demo_out / "iou_shortfall_test.json").read_text())
    for name, cells in rows.items():
        for c, cell in zip(s[name].values(), cells):
            want = "-" if c["n"] == 0 else f"{c['reach']:.0f} / {c['size']:.0f} / {c['yaw']:.0f} / {c['centre']:.0f} ({c['n']})"
            assert cell.strip() == want
    work = demo_out / "work"
    folders = {"R0": work / "modest" / "round_00" / "pred_test", "R1": work / "modest" / "round_01" / "pred_test",
               "Supervised": work / "supervised" / "round_00" / "pred_test"}
    data = demo_out / "data"
    assert iou_shortfall(data, folders, Dataset(data).split("test")) == s
