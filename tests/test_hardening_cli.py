"""Issue 16, the other verbs, as a user hits them: label files with a BOM or binary bytes,
DontCare predictions, hostile pickles, a 1e6-line frame, a full or wrong output path,
stale PP caches, `--overwrite` on folders the tool did not write, kill -9 and Ctrl-C,
and the self-training help. Each test failed before its fix."""

from __future__ import annotations

import json
import os
import pickle
import re
import shutil
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import run_cli
from test_eval_cli import write_set
from test_eval_slow import random_world
from test_hardening_convert import one_error_line

from modest_bench.kitti import Labels

ROOT = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-c", "from modest_bench.cli import main; main()"]


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("hard")
    gt, pred, frames = random_world(5, n_frames=12)
    write_set(root / "gt", gt)
    write_set(root / "pred", pred)
    return {"root": root, "gt": gt, "pred": pred, "frames": frames}


def eval_json(capsys, pred, gt, out):
    res = run_cli(["eval", pred, "--gt", gt, "--json", out], capsys)
    assert res.code == 0, res.err[-1500:]
    (m,) = json.loads(Path(out).read_text())["methods"].values()
    m.pop("source")  # the folder's path
    return m


# ----------------------------------------------------------------------------- row 3
def test_gt_files_with_a_bom_keep_their_first_box(world, tmp_path, capsys):
    bom = tmp_path / "gt_bom"
    bom.mkdir()
    for p in (world["root"] / "gt").iterdir():
        (bom / p.name).write_bytes(b"\xef\xbb\xbf" + p.read_bytes())
    want = eval_json(capsys, world["root"] / "pred", world["root"] / "gt", tmp_path / "a.json")
    got = eval_json(capsys, world["root"] / "pred", bom, tmp_path / "b.json")
    assert got == want


# ----------------------------------------------------------------------------- row 4
def test_a_binary_label_file_is_one_line(world, tmp_path, capsys):
    gt = tmp_path / "gt"
    shutil.copytree(world["root"] / "gt", gt)
    (gt / f"{world['frames'][2]}.txt").write_bytes(bytes(range(256)))
    res = run_cli(["eval", world["root"] / "pred", "--gt", gt], capsys)
    assert res.code == 2
    one_error_line(res, f"{world['frames'][2]}.txt", "not a text label file")


class _Reduce:
    def __init__(self, fn, args):
        self.fn, self.args = fn, args

    def __reduce__(self):
        return self.fn, self.args


@pytest.mark.parametrize("case", ["unknown codec", "huge array"])
def test_a_hostile_result_pkl_is_one_line(world, tmp_path, capsys, case):
    import _codecs

    from numpy.core.multiarray import _reconstruct

    obj = (_Reduce(_codecs.encode, ("abc", "no-such-codec")) if case == "unknown codec"
           else _Reduce(_reconstruct, (np.ndarray, (10 ** 14,), b"b")))
    pkl = tmp_path / "result.pkl"
    pkl.write_bytes(pickle.dumps([obj], protocol=2))
    res = run_cli(["eval", pkl, "--gt", world["root"] / "gt"], capsys)
    assert res.code == 2
    one_error_line(res, "result.pkl", "not a readable pickle")


def test_an_output_path_the_system_refuses_is_one_line_exit_1(world, tmp_path, capsys):
    (tmp_path / "afile").write_text("x")
    res = run_cli(["eval", world["root"] / "pred", "--gt", world["root"] / "gt",
                   "--json", tmp_path / "afile" / "res.json"], capsys)
    assert res.code == 1
    one_error_line(res, "afile")


def test_a_frames_jsonl_or_traversals_row_missing_a_key_is_one_line(tiny_lyft_data, tmp_path, capsys):
    data = tmp_path / "data"
    shutil.copytree(tiny_lyft_data, data, ignore=shutil.ignore_patterns("pp_score"), symlinks=True)
    path = data / "traversals.jsonl"
    rows = path.read_text().splitlines()
    path.write_text("\n".join([rows[0], json.dumps({"frame": "000001"}), *rows[2:]]) + "\n")
    res = run_cli(["pp-score", "--data", data, "--workers", "1"], capsys)
    assert res.code == 2
    one_error_line(res, "traversals.jsonl:2", "'traversals'")
    path.write_text("\n".join(rows) + "\n")
    path = data / "frames.jsonl"
    rows = path.read_text().splitlines()
    path.write_text("\n".join([*rows[:4], json.dumps({"sequence": "x"}), *rows[5:]]) + "\n")
    res = run_cli(["pp-score", "--data", data, "--workers", "1"], capsys)
    assert res.code == 2
    one_error_line(res, "frames.jsonl:5", "'id'")


# ----------------------------------------------------------------------------- row 12
def test_dontcare_predictions_are_skipped(world, tmp_path, capsys):
    pred = tmp_path / "pred"
    shutil.copytree(world["root"] / "pred", pred)
    f = pred / f"{world['frames'][0]}.txt"
    f.write_text(f.read_text() + "DontCare -1 -1 -10 503.89 169.71 590.61 190.13 -1 -1 -1 -1000 -1000 -1000 -10 0.5\n")
    want = eval_json(capsys, world["root"] / "pred", world["root"] / "gt", tmp_path / "a.json")
    assert eval_json(capsys, pred, world["root"] / "gt", tmp_path / "b.json") == want


# ----------------------------------------------------------------------------- eval memory
def test_a_million_line_frame_is_refused_in_bounded_memory(world, tmp_path):
    pred = tmp_path / "pred"
    shutil.copytree(world["root"] / "pred", pred)
    line = "Dynamic 0.0 0 0.1 0.0 0.0 10.0 10.0 1.5 1.6 3.9 1.0 1.5 20.0 0.1 0.5\n"
    (pred / f"{world['frames'][1]}.txt").write_text(line * 1_000_000)
    script = ("import resource, subprocess, sys\n"
              "r = subprocess.run(sys.argv[1:], capture_output=True, text=True)\n"
              "print(r.returncode, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)\n"
              "print(r.stderr)\n")
    out = subprocess.run([sys.executable, "-c", script, *CLI, "eval", str(pred), "--gt",
                          str(world["root"] / "gt")], capture_output=True, text=True, timeout=300).stdout
    code, rss_kb = map(int, out.splitlines()[0].split())
    err = "\n".join(out.splitlines()[1:])
    assert code == 2, err[-1500:]
    assert "Traceback" not in err and "at most 100000 boxes" in err, err[-1500:]
    assert rss_kb < 600_000, f"peak RSS {rss_kb / 1e3:.0f} MB"  # it took 1.26 GB


# ----------------------------------------------------------------------------- rows 10, 14
def pp_copy(tiny_lyft_pp, dst: Path) -> Path:
    shutil.copytree(tiny_lyft_pp, dst, copy_function=shutil.copy2, symlinks=True)
    return dst


def test_pp_score_reuses_only_checked_scores_and_counts_frames(tiny_lyft_pp, tmp_path, capsys):
    data = pp_copy(tiny_lyft_pp, tmp_path / "data")
    frames = {r["id"]: r for r in map(json.loads, (data / "frames.jsonl").read_text().splitlines())}
    scored = sorted(json.loads((data / "pp_score" / "manifest.json").read_text())["frames"])
    seq = frames[scored[0]]["sequence"]
    bad = [f for f in scored if frames[f]["sequence"] == seq][:3]
    assert len(bad) == 3
    good = {f: (data / "pp_score" / f"{f}.npy").read_bytes() for f in scored}
    for f in bad:  # a stale copy, a truncated file, a foreign array
        np.save(data / "pp_score" / f"{f}.npy", np.zeros(5, np.float32))
    res = run_cli(["pp-score", "--data", data, "--workers", "1"], capsys)
    assert res.code == 0, res.err[-1500:]
    assert "3 frames computed" in res.out, res.out
    assert {f: (data / "pp_score" / f"{f}.npy").read_bytes() for f in scored} == good
    # the bar counts frames: 3 of them, in one run of 3
    assert re.search(r"\b3/3\b", res.err) and "frame/s" in res.err.replace("s/frame", "frame/s"), res.err[-800:]
    assert not re.search(r"\b1/1\b", res.err), res.err[-800:]

    # a scan rewritten in place (same size): its frame's score is recomputed
    vel = data / "training" / "velodyne" / f"{bad[0]}.bin"
    pts = np.fromfile(vel, np.float32).reshape(-1, 4)
    pts[:, 2] += 0.5
    time.sleep(0.01)
    pts.tofile(vel)
    res = run_cli(["pp-score", "--data", data, "--workers", "1"], capsys)
    assert res.code == 0
    computed = int(re.search(r"(\d+) frames computed", res.out).group(1))
    assert computed >= 1
    assert (data / "pp_score" / f"{bad[0]}.npy").read_bytes() != good[bad[0]]


# ----------------------------------------------------------------------------- row 11
def test_seeds_overwrite_keeps_a_users_files(tiny_lyft_pp, tmp_path, capsys):
    out = tmp_path / "seeds"
    out.mkdir()
    (out / "README.txt").write_text("mine\n")
    (out / "notes.txt").write_text("mine too\n")
    res = run_cli(["seeds", "--data", tiny_lyft_pp, "--out", out, "--overwrite", "--workers", "1"], capsys)
    assert res.code == 2
    one_error_line(res, str(out), "not a seeds folder")
    assert sorted(p.name for p in out.iterdir()) == ["README.txt", "notes.txt"]


def test_synth_overwrite_does_not_trust_any_synth_json(tmp_path, capsys):
    out = tmp_path / "raw"
    out.mkdir()
    (out / "synth.json").write_text('{"preset": "my own simulator"}\n')
    (out / "drive.bag").write_bytes(b"\0" * 1000)
    res = run_cli(["synth", "--preset", "tiny", "--out", out, "--overwrite", "--quiet"], capsys)
    assert res.code == 2
    one_error_line(res, str(out), "refusing")
    assert sorted(p.name for p in out.iterdir()) == ["drive.bag", "synth.json"]


def test_pseudo_labels_refuse_a_foreign_out_before_any_work(tmp_path, tiny_lyft_pp, capsys):
    """--overwrite of a folder modest-bench did not write is refused first: before the
    predictions are read (here they would be missing) and nothing in it is touched."""
    out = tmp_path / "labels"
    out.mkdir()
    (out / "000001.txt").write_text("my own labels\n")
    pred = tmp_path / "pred"
    pred.mkdir()
    res = run_cli(["pseudo-labels", "--data", tiny_lyft_pp, "--pred", pred, "--out", out, "--overwrite",
                   "--workers", "1"], capsys)
    assert res.code == 2
    one_error_line(res, str(out), "refusing")
    assert [p.name for p in out.iterdir()] == ["000001.txt"] and (out / "000001.txt").read_text() == "my own labels\n"


def test_a_prediction_folder_replaces_only_its_own_kind(tmp_path):
    from modest_bench.detectors.base import write_prediction_dir
    from modest_bench.errors import ConfigError

    mine = tmp_path / "results"
    mine.mkdir()
    (mine / "000000.txt").write_text("my hand-made labels\n")
    with pytest.raises(ConfigError, match="refusing to delete"):
        write_prediction_dir(mine, {}, ["000000"])
    assert (mine / "000000.txt").read_text() == "my hand-made labels\n"
    ours = write_prediction_dir(tmp_path / "pred", {}, ["000000"])
    write_prediction_dir(ours, {"000000": Labels.empty(with_score=True)}, ["000000"])  # ours: replaced


# ----------------------------------------------------------------------------- rows 5, 8, 9, Ctrl-C
def _children(pid: int) -> list:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid and fields[0] != "Z":
                out.append(int(d.name))
    return out


def _running(pid: int) -> bool:
    try:
        return (Path(f"/proc/{pid}") / "stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _wait(pred, timeout):
    end = time.time() + timeout
    while time.time() < end:
        v = pred()
        if v:
            return v
        time.sleep(0.05)
    return pred()


def test_kill_9_leaves_no_workers_and_the_next_run_no_temp(tmp_path):
    out = tmp_path / "raw"
    proc = subprocess.Popen([*CLI, "synth", "--preset", "tiny", "--out", str(out), "--workers", "2", "--quiet"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        workers = _wait(lambda: len(_children(proc.pid)) >= 2 and _children(proc.pid), 120)
        assert workers, "synth started no worker processes"
        assert _wait(lambda: list(tmp_path.glob(".raw.*")), 60)
        time.sleep(1.0)
        proc.kill()
        proc.wait()
    finally:
        if proc.poll() is None:
            proc.kill()
    gone = _wait(lambda: not [w for w in workers if _running(w)], 10)
    assert gone, f"workers {[w for w in workers if _running(w)]} outlived their killed parent"
    assert list(tmp_path.glob(".raw.*")), "the kill left no temporary folder to clean"
    old = os.umask(0o022)
    try:
        done = subprocess.run([*CLI, "synth", "--preset", "tiny", "--out", str(out), "--quiet"],
                              capture_output=True, text=True, timeout=600)
    finally:
        os.umask(old)
    assert done.returncode == 0, done.stderr[-1500:]
    assert list(tmp_path.glob(".raw.*")) == []
    assert stat.S_IMODE(out.stat().st_mode) == 0o755


def test_ctrl_c_is_exit_130_and_leaves_nothing(tmp_path):
    out = tmp_path / "raw"
    # a non-interactive shell's background job inherits SIGINT ignored, and Python then
    # installs no handler for it: the child gets the default back, as a terminal's
    # foreground process has it, so the test does not depend on how pytest was started
    proc = subprocess.Popen([*CLI, "synth", "--preset", "tiny", "--out", str(out), "--workers", "1", "--quiet"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    assert _wait(lambda: list(tmp_path.glob(".raw.*")), 120)
    time.sleep(1.0)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err[-1500:]
    assert err.strip().splitlines()[-1] == "Aborted." and "Traceback" not in err
    assert not out.exists() and list(tmp_path.glob(".raw.*")) == []
    readme = (ROOT / "README.md").read_text()
    assert "130" in readme and "Ctrl-C" in readme


# ----------------------------------------------------------------------------- row 16
def test_selftrain_help_says_the_min_score_the_code_uses(capsys):
    from modest_bench.detectors.bev import BEVDetector

    res = run_cli(["selftrain", "--help"], capsys)
    assert res.code == 0
    text = " ".join(res.out.split())
    assert f"bev {BEVDetector.pseudo_label_min_score}" in text, text
    assert f"bev {BEVDetector.pseudo_label_min_score_small}" in text, text
    assert f"pseudo_label_quota_round; bev {BEVDetector.pseudo_label_quota_round})" in text, text
    assert f"pseudo_label_min_height_small; bev {BEVDetector.pseudo_label_min_height_small};" in text, text
    assert f"pseudo_label_length_prior; bev {'on' if BEVDetector.pseudo_label_length_prior else 'off'};" in text, text


def test_selftrain_with_an_unknown_detector_creates_no_workspace(tiny_lyft_data, tmp_path, capsys):
    seeds = tmp_path / "seeds"
    seeds.mkdir()
    train = (tiny_lyft_data / "ImageSets" / "train.txt").read_text().split()[:3]
    for f in train:
        shutil.copy(tiny_lyft_data / "training" / "label_2" / f"{f}.txt", seeds / f"{f}.txt")
    work = tmp_path / "work"
    res = run_cli(["selftrain", "--data", tiny_lyft_data, "--seeds", seeds, "--detector", "bevv",
                   "--work", work, "--rounds", "1"], capsys)
    assert res.code == 2
    one_error_line(res, "bevv")
    assert not work.exists()


# ----------------------------------------------------------------------------- row 15, Ray
def test_ray_survives_a_killed_worker_and_keeps_the_terminal_clean(tiny_lyft_pp, tmp_path):
    pytest.importorskip("ray")
    data = tmp_path / "data"
    shutil.copytree(tiny_lyft_pp, data, ignore=shutil.ignore_patterns("pp_score"), symlinks=True)
    proc = subprocess.Popen([*CLI, "pp-score", "--data", str(data), "--executor", "ray", "--workers", "2"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def ray_task():
        for d in Path("/proc").iterdir():
            try:
                if d.name.isdigit() and (d / "cmdline").read_bytes().startswith(b"ray::_call"):
                    return int(d.name)
            except OSError:
                continue
        return None

    try:
        pid = _wait(ray_task, 240)
        assert pid, "no Ray task started"
        time.sleep(1.0)
        os.kill(pid, signal.SIGKILL)  # a worker dies mid-task: Ray retries it
        out, err = proc.communicate(timeout=600)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err[-1500:]
    assert out.splitlines() == [ln for ln in out.splitlines() if ln.startswith("pp-score:")], out[-1500:]
    assert "raylet" not in out + err, (out + err)[-1500:]
    for f in json.loads((tiny_lyft_pp / "pp_score" / "manifest.json").read_text())["frames"]:
        assert (data / "pp_score" / f"{f}.npy").read_bytes() == (tiny_lyft_pp / "pp_score" / f"{f}.npy").read_bytes(), f
