"""`modest-bench validate` and the prediction-file contract: every rejection is one line
naming the file (and line or pickle entry), exit code 2; a pickle with anything but
plain data is refused by name."""

from __future__ import annotations

import collections
import os
import pickle

import numpy as np
import pytest

from helpers import run_cli
from modest_bench.errors import ContractError
from modest_bench.evaluation.loading import load_predictions, load_result_pkl, read_frame_list
from modest_bench.kitti import Labels, write_labels
from test_eval_cli import to_result_pkl

FRAMES = ["000000", "000001", "000002"]
GOOD = "Car 0.0 0 0.1 0.0 0.0 10.0 10.0 1.5 1.8 4.2 1.0 1.6 12.0 0.3 0.8\n"




@pytest.fixture
def setup(tmp_path):
    gt = tmp_path / "gt"
    pred = tmp_path / "pred"
    gt.mkdir()
    pred.mkdir()
    for f in FRAMES:
        (gt / f"{f}.txt").write_text(GOOD[: GOOD.rfind(" ")] + "\n")
        (pred / f"{f}.txt").write_text(GOOD * 2)
    (pred / "000002.txt").write_text("")  # an empty file means "no objects"
    return tmp_path, gt, pred


def test_valid_folder(setup, capsys):
    _, gt, pred = setup
    code, out, err = run_cli(["validate", pred, "--gt", gt], capsys)
    assert code == 0, err
    assert "OK, 3 frames (1 empty), 4 boxes" in out


BAD_LINES = {
    "malformed": ("Car 0 0 0 0 0 10 10 1.5 1.8 4.2 1 1.6 12\n", "expected 15 or 16 fields", 2),
    "not_a_number": ("Car 0 0 0 0 0 10 10 1.5 1.8 abc 1 1.6 12 0.3 0.5\n", "'abc' is not a number", 2),
    "nan": ("Car 0 0 0 0 0 10 10 1.5 nan 4.2 1 1.6 12 0.3 0.5\n", "non-finite", 2),
    "inf_score": ("Car 0 0 0 0 0 10 10 1.5 1.8 4.2 1 1.6 12 0.3 inf\n", "non-finite", 2),
    "zero_size": ("Car 0 0 0 0 0 10 10 1.5 0 4.2 1 1.6 12 0.3 0.5\n", "non-positive size", 2),
    "negative_size": ("Car 0 0 0 0 0 10 10 -1.5 1 4.2 1 1.6 12 0.3 0.5\n", "non-positive size", 2),
}


@pytest.mark.parametrize("case", sorted(BAD_LINES))
def test_bad_lines_name_file_and_line(setup, capsys, case):
    _, gt, pred = setup
    line, msg, lineno = BAD_LINES[case]
    (pred / "000001.txt").write_text(GOOD + line)
    code, out, err = run_cli(["validate", pred, "--gt", gt], capsys)
    assert code == 2
    assert err.count("\n") == 1, err
    assert f"000001.txt:{lineno}: " in err and msg in err, err


def test_score_range_only_with_strict(setup, capsys):
    _, gt, pred = setup
    (pred / "000000.txt").write_text("\n" + GOOD + GOOD.replace(" 0.8\n", " 1.5\n"))
    assert run_cli(["validate", pred, "--gt", gt], capsys)[0] == 0
    code, _, err = run_cli(["validate", pred, "--gt", gt, "--strict"], capsys)
    assert code == 2 and "000000.txt:3: score 1.5 is outside [0, 1]" in err, err


def test_missing_unknown_and_bad_ids(setup, capsys):
    root, gt, pred = setup
    (pred / "000001.txt").unlink()
    code, _, err = run_cli(["validate", pred, "--gt", gt], capsys)
    assert code == 2 and "000001.txt: missing frame 000001" in err
    (pred / "000001.txt").write_text("")
    (pred / "000007.txt").write_text("")
    code, _, err = run_cli(["validate", pred, "--gt", gt], capsys)
    assert code == 2 and "unknown frame 000007" in err
    (pred / "000007.txt").unlink()
    (pred / "0001.bad.txt").write_text("")
    code, _, err = run_cli(["validate", pred, "--gt", gt], capsys)
    assert code == 2 and "bad frame id '0001.bad'" in err


def test_mixed_score_columns_rejected(setup, capsys):
    _, gt, pred = setup
    (pred / "000001.txt").write_text(GOOD[: GOOD.rfind(" ")] + "\n")
    code, _, err = run_cli(["validate", pred, "--gt", gt], capsys)
    assert code == 2 and "000001.txt" in err and "score" in err


def test_frames_file(setup, capsys):
    root, gt, pred = setup
    f = root / "frames.txt"
    f.write_text("000000\n000001\n000000\n")
    code, _, err = run_cli(["validate", pred, "--gt", gt, "--frames", f], capsys)
    assert code == 2 and "frames.txt:3: duplicate frame 000000" in err
    f.write_text("000000\n00 01\n")
    with pytest.raises(ContractError, match="frames.txt:2: bad frame id"):
        read_frame_list(f)


def _labels(n=2, score=0.7):
    loc = np.tile([1.0, 1.6, 12.0], (n, 1))
    return Labels.from_boxes(loc, np.tile([1.5, 1.8, 4.2], (n, 1)), np.zeros(n), score=np.full(n, score))


@pytest.mark.parametrize("proto", [2, 4, 5])
def test_result_pkl_round_trip(tmp_path, proto):
    labels = {f: _labels(i) for i, f in enumerate(FRAMES)}
    pkl = to_result_pkl(tmp_path / "result.pkl", labels, protocol=proto)
    got = load_result_pkl(pkl, FRAMES)
    for f in FRAMES:
        np.testing.assert_allclose(got[f].boxes_camera(), labels[f].boxes_camera(), rtol=1e-6)
        np.testing.assert_allclose(got[f].score, labels[f].score, rtol=1e-6)


class Sneaky:
    def __reduce__(self):
        return (os.system, ("echo pwned",))


@pytest.mark.parametrize("payload, msg", [
    (Sneaky(), "refusing to load posix.system"),
    (collections.OrderedDict(a=1), "refusing to load collections.OrderedDict"),
])
def test_result_pkl_refuses_code(tmp_path, payload, msg, capsys):
    pkl = tmp_path / "result.pkl"
    pkl.write_bytes(pickle.dumps([payload]))
    with pytest.raises(ContractError) as e:
        load_result_pkl(pkl, FRAMES)
    assert msg.split()[-1].split(".")[-1] in str(e.value) and "refusing to load" in str(e.value)
    gt = tmp_path / "gt"
    gt.mkdir()
    for f in FRAMES:
        (gt / f"{f}.txt").write_text("")
    code, out, err = run_cli(["validate", pkl, "--gt", gt], capsys)
    assert code == 2 and "refusing to load" in err and "pwned" not in out


def _pkl_entries(tmp_path, entries):
    pkl = tmp_path / "result.pkl"
    pkl.write_bytes(pickle.dumps(entries))
    return pkl


def _entry(fid, n=1, **over):
    e = {"frame_id": fid, "name": np.array(["Car"] * n), "score": np.full(n, 0.5),
         "location": np.tile([0, 1.6, 10.0], (n, 1)), "dimensions": np.tile([4.2, 1.5, 1.8], (n, 1)),
         "rotation_y": np.zeros(n)}
    e.update(over)
    return e


@pytest.mark.parametrize("case, msg", [
    ("duplicate", "entry 3: duplicate frame 000001 (first in entry 1)"),
    ("unknown", "entry 3: unknown frame 000009"),
    ("missing", "missing frame 000002"),
    ("bad_id", "entry 0: bad frame id 5"),
    ("nan", "entry 1 (frame 000001), box 0: non-finite number in 'location'"),
    ("size", "entry 1 (frame 000001), box 1: non-positive size"),
    ("shape", "entry 1 (frame 000001): 'rotation_y' has shape (3,), expected (2,)"),
    ("not_list", "expected a list of per-frame dicts"),
])
def test_result_pkl_contract(tmp_path, case, msg):
    entries = [_entry("000000"), _entry("000001", 2), _entry("000002", 0)]
    if case == "duplicate":
        entries.append(_entry("000001"))
    elif case == "unknown":
        entries.append(_entry("000009"))
    elif case == "missing":
        entries = entries[:2]
    elif case == "bad_id":
        entries[0]["frame_id"] = 5
    elif case == "nan":
        entries[1]["location"] = np.array([[np.nan, 1, 1], [0, 1, 1]])
    elif case == "size":
        entries[1]["dimensions"] = np.array([[4, 1.5, 1.8], [4, 0, 1.8]])
    elif case == "shape":
        entries[1]["rotation_y"] = np.zeros(3)
    elif case == "not_list":
        entries = {"000000": entries[0]}
    pkl = _pkl_entries(tmp_path, entries)
    with pytest.raises(ContractError) as e:
        load_result_pkl(pkl, FRAMES)
    assert str(e.value).startswith(str(pkl)) and msg in str(e.value), str(e.value)


def test_strict_scores_in_pkl(tmp_path):
    pkl = _pkl_entries(tmp_path, [_entry("000000", score=np.array([1.2])), _entry("000001"), _entry("000002")])
    load_result_pkl(pkl, FRAMES)
    with pytest.raises(ContractError, match=r"entry 0 \(frame 000000\), box 0: score 1.2"):
        load_result_pkl(pkl, FRAMES, strict=True)


def test_predictions_not_found(tmp_path):
    with pytest.raises(ContractError, match="predictions not found"):
        load_predictions(tmp_path / "nope", FRAMES)


def test_validate_against_data_split(tmp_path, capsys):
    data = tmp_path / "DATA"
    (data / "ImageSets").mkdir(parents=True)
    (data / "ImageSets" / "train.txt").write_text("000000\n000001\n")
    (data / "meta.json").write_text("{}")
    pred = tmp_path / "p"
    pred.mkdir()
    for f in ("000000", "000001"):
        write_labels(pred / f"{f}.txt", _labels(1))
    code, out, err = run_cli(["validate", pred, "--data", data, "--split", "train"], capsys)
    assert code == 0, err
    code, _, err = run_cli(["validate", pred, "--data", data, "--split", "test"], capsys)
    assert code == 2 and "split 'test' is missing" in err
