"""``modest-bench train`` / ``predict`` as a user runs them, and the ``command`` detector."""

from __future__ import annotations

import shlex
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from modest_bench.cli import cli
from modest_bench.detectors.base import get_detector
from modest_bench.errors import ConfigError, WorkError
from modest_bench.kitti import read_labels

from test_detector_scene import build_scene_data

PY = shlex.quote(sys.executable)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return build_scene_data(tmp_path_factory.mktemp("scene") / "data", n_train=5, n_test=3, seed=4)


def _main(args):
    return subprocess.run([sys.executable, "-c", "from modest_bench.cli import main; main()", *args],
                          capture_output=True, text=True)


def test_train_predict_cli_with_bev(scene, tmp_path):
    pytest.importorskip("torch")
    labels = scene / "training" / "label_2"
    before = {p.name: p.read_bytes() for p in labels.iterdir()}
    r = CliRunner().invoke(cli, ["train", "--data", str(scene), "--labels", str(labels), "--work", str(tmp_path / "m"),
                                 "-o", "epochs=1", "-o", "widths=[8,8,16]", "-o", "progress=false", "--seed", "1"])
    assert r.exit_code == 0, r.output
    ckpt = Path(r.output.strip().splitlines()[-1])
    assert ckpt == tmp_path / "m" / "bev.pt" and ckpt.is_file()
    out = tmp_path / "pred"
    r = CliRunner().invoke(cli, ["predict", "--data", str(scene), "--checkpoint", str(ckpt), "--split", "test",
                                 "--out", str(out), "-o", "progress=false"])
    assert r.exit_code == 0, r.output
    assert "3 frames" in r.output and len(list(out.glob("*.txt"))) == 3
    # inputs never modified
    assert {p.name: p.read_bytes() for p in labels.iterdir()} == before


def test_cli_bad_input_one_line_exit_2(scene, tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"junk")
    p = _main(["predict", "--data", str(scene), "--checkpoint", str(bad), "--out", str(tmp_path / "o")])
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "bad.pt: not a bev checkpoint" in p.stderr
    assert not (tmp_path / "o").exists()
    p = _main(["train", "--data", str(scene), "--labels", str(tmp_path / "nowhere"), "--work", str(tmp_path / "m")])
    assert p.returncode == 2 and "does not exist" in p.stderr
    p = _main(["train", "--data", str(scene), "--labels", str(scene / "training" / "label_2"),
               "--work", str(tmp_path / "m"), "-o", "epochs=0"])
    assert p.returncode == 2 and "The 'epochs' parameter of the bev detector must be an int >= 1" in p.stderr
    assert "Traceback" not in p.stderr
    p = _main(["predict", "--data", str(scene), "--checkpoint", str(bad), "--out", str(tmp_path / "o"),
               "--split", "nope"])
    assert p.returncode == 2


# ----------------------------------------------------------------------------- command
TRAIN = (f"{PY} -c \"import sys, pathlib; pathlib.Path(sys.argv[1]).write_text(sys.argv[2] + ' ' + sys.argv[3])\" "
         "{checkpoint} {labels} {seed}")
# an oracle: copies GT label_2 with a score of 0.5 for every frame of the split
PREDICT = (f"{PY} -c \"import sys, pathlib; d, ck, out = map(pathlib.Path, sys.argv[1:4]); "
           "assert ck.read_text(); "
           "[(out / (f + '.txt')).write_text(''.join(l.strip() + ' 0.5\\n' for l in "
           "(d / 'training/label_2' / (f + '.txt')).read_text().splitlines())) "
           "for f in pathlib.Path(sys.argv[4]).read_text().split()]\" {data} {checkpoint} {out} {frames}")


def test_command_detector_round_trip(scene, tmp_path):
    det = get_detector("command", train_cmd=TRAIN, predict_cmd=PREDICT)
    ck = det.train(scene, "train", scene / "training" / "label_2", tmp_path / "my model", seed=7)
    assert ck.read_text().endswith(" 7") and "label_2" in ck.read_text()
    out = det.predict(scene, "test", ck, tmp_path / "pred")
    for f in (scene / "ImageSets" / "test.txt").read_text().split():
        lab = read_labels(out / f"{f}.txt", require_score=True)
        gt = read_labels(scene / "training" / "label_2" / f"{f}.txt")
        assert len(lab) == len(gt) and set(lab.score) <= {0.5}
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".pred")]


def test_command_detector_failures(scene, tmp_path):
    with pytest.raises(ConfigError, match=r"unknown placeholder \{labelz\}"):
        get_detector("command", train_cmd="x {labelz}", predict_cmd=PREDICT)
    with pytest.raises(ConfigError, match="'predict_cmd' parameter"):
        get_detector("command", train_cmd=TRAIN)
    det = get_detector("command", train_cmd="true", predict_cmd=PREDICT)
    with pytest.raises(WorkError, match="wrote no checkpoint"):
        det.train(scene, "train", scene / "training" / "label_2", tmp_path / "m", seed=0)
    det = get_detector("command", train_cmd=f"{PY} -c \"import sys; print('boom'); sys.exit(3)\"", predict_cmd=PREDICT)
    with pytest.raises(WorkError, match=r"exited with code 3: boom \(log: .*train.log\)"):
        det.train(scene, "train", scene / "training" / "label_2", tmp_path / "m", seed=0)
    # malformed predictions: the temporary folder is discarded, the message names the file
    ck = tmp_path / "ck"
    ck.write_text("x")
    bad = f"{PY} -c \"import pathlib, sys; [pathlib.Path(sys.argv[1], f + '.txt').write_text('Dynamic 1 2\\n') " \
          "for f in pathlib.Path(sys.argv[2]).read_text().split()]\" {out} {frames}"
    det = get_detector("command", train_cmd=TRAIN, predict_cmd=bad)
    out = tmp_path / "pred"
    with pytest.raises(WorkError, match=r"malformed predictions: .*pred/00000\d\.txt:1: expected 15 or 16 fields"):
        det.predict(scene, "test", ck, out)
    assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".pred")]
    missing = f"{PY} -c \"pass\" {{out}}"
    det = get_detector("command", train_cmd=TRAIN, predict_cmd=missing)
    with pytest.raises(WorkError, match="missing"):
        det.predict(scene, "test", ck, out)


def test_command_detector_via_cli_exit_codes(scene, tmp_path):
    p = _main(["train", "--data", str(scene), "--labels", str(scene / "training" / "label_2"), "--detector", "command",
               "-o", "train_cmd=exit 1", "-o", f"predict_cmd={PREDICT}", "--work", str(tmp_path / "m")])
    assert p.returncode == 1 and "train command exited with code 1" in p.stderr
    p = _main(["train", "--data", str(scene), "--labels", str(scene / "training" / "label_2"), "--detector", "command",
               "-o", "train_cmd=x {bad}", "-o", f"predict_cmd={PREDICT}", "--work", str(tmp_path / "m")])
    assert p.returncode == 2 and "unknown placeholder {bad}" in p.stderr
