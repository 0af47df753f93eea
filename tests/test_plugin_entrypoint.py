"""Third-party detectors: a tiny package registered through the entry-point group
``modest_bench.detectors`` is found by name and used by ``train``/``predict`` and
self-training; a broken plug-in is a clear error."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from click.testing import CliRunner

from modest_bench.cli import cli
from modest_bench.detectors.base import available_detectors, get_detector
from modest_bench.errors import ConfigError

from test_detector_scene import build_scene_data

PLUGIN = '''
"""A test detector: "trains" by recording the labels it saw, "predicts" the ground truth
of DATA (an oracle, so evaluation is meaningful). Counts its train calls in a file."""
import hashlib, json, os, signal
from pathlib import Path

from modest_bench.dataset import Dataset
from modest_bench.detectors.base import write_prediction_dir
from modest_bench.kitti import read_labels


class TinyDetector:
    name = "tiny"

    def __init__(self, counter=None, kill_on_call=0, malformed_from=0, score=0.9, label=""):
        self.counter, self.kill_on_call = counter, kill_on_call
        self.malformed_from, self.score, self.label = malformed_from, score, label

    def config(self):
        return {"score": self.score, "malformed_from": self.malformed_from, "label": self.label}

    def train(self, data, split, labels_dir, workdir, seed, init_checkpoint=None):
        n = 0
        if self.counter:
            p = Path(self.counter)
            n = int(p.read_text()) + 1 if p.exists() else 1
            if self.kill_on_call and n == self.kill_on_call:
                os.kill(os.getpid(), signal.SIGKILL)  # a real kill, mid-round
            p.write_text(str(n))
        frames = Dataset(data).split(split)
        h = hashlib.sha256()
        for f in frames:
            h.update((Path(labels_dir) / f"{f}.txt").read_bytes())
        Path(workdir).mkdir(parents=True, exist_ok=True)
        ck = Path(workdir) / "tiny.json"
        ck.write_text(json.dumps({"labels": h.hexdigest(), "seed": seed, "call": n,
                                  "init": None if init_checkpoint is None else str(init_checkpoint)}))
        return ck

    def predict(self, data, split, checkpoint, out_dir):
        call = json.loads(Path(checkpoint).read_text())["call"]
        ds = Dataset(data)
        frames = ds.split(split)
        if self.malformed_from and call >= self.malformed_from:
            out = Path(out_dir)
            out.mkdir(parents=True, exist_ok=True)
            for f in frames:
                (out / f"{f}.txt").write_text("Dynamic 0 0 0 0 0 0 0 1.5 1.8 nan 1 1.7 10 0 0.5\\n")
            return out
        preds = {}
        for f in frames:
            lab = ds.labels(f).with_type("Dynamic")
            lab.score = [self.score] * len(lab)
            import numpy as np
            lab.score = np.asarray(lab.score, float)
            preds[f] = lab
        return write_prediction_dir(out_dir, preds, frames)


class NotADetector:
    def __init__(self, **kw):
        pass
'''


def make_plugin(root: Path, entries: str = "tiny = mb_tiny_plugin:TinyDetector") -> Path:
    """A package + dist-info with an entry point in ``root`` (put ``root`` on sys.path)."""
    root.mkdir(parents=True, exist_ok=True)
    (root / "mb_tiny_plugin.py").write_text(PLUGIN)
    di = root / "mb_tiny_plugin-0.1.dist-info"
    di.mkdir(exist_ok=True)
    (di / "METADATA").write_text("Metadata-Version: 2.1\nName: mb-tiny-plugin\nVersion: 0.1\n")
    (di / "entry_points.txt").write_text(f"[modest_bench.detectors]\n{textwrap.dedent(entries)}\n")
    return root


@pytest.fixture()
def plugin(tmp_path, monkeypatch):
    root = make_plugin(tmp_path / "site", "tiny = mb_tiny_plugin:TinyDetector\n"
                                          "notadet = mb_tiny_plugin:NotADetector\n"
                                          "broken = mb_tiny_plugin_missing:Nope")
    monkeypatch.syspath_prepend(str(root))
    yield root
    sys.modules.pop("mb_tiny_plugin", None)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return build_scene_data(tmp_path_factory.mktemp("scene") / "data", n_train=4, n_test=3, seed=1)


def test_builtins_are_registered_by_entry_point():
    from importlib.metadata import entry_points

    names = {ep.name for ep in entry_points(group="modest_bench.detectors")}
    assert {"bev", "openpcdet", "command"} <= names
    assert {"bev", "openpcdet", "command"} <= set(available_detectors())


def test_plugin_is_found_and_used(plugin, scene, tmp_path):
    assert "tiny" in available_detectors()
    det = get_detector("tiny", counter=str(tmp_path / "n"))
    assert type(det).__module__ == "mb_tiny_plugin"
    ck = det.train(scene, "train", scene / "training" / "label_2", tmp_path / "m", 0)
    det.predict(scene, "test", ck, tmp_path / "p")
    assert (tmp_path / "n").read_text() == "1"
    assert len(list((tmp_path / "p").glob("*.txt"))) == 3


def test_plugin_via_cli(plugin, scene, tmp_path):
    r = CliRunner().invoke(cli, ["train", "--data", str(scene), "--labels", str(scene / "training" / "label_2"),
                                 "--detector", "tiny", "-o", f"counter={tmp_path / 'n'}", "--work", str(tmp_path / "w")])
    assert r.exit_code == 0, r.output
    ckpt = r.output.strip().splitlines()[-1]
    assert Path(ckpt).is_file()
    r = CliRunner().invoke(cli, ["predict", "--data", str(scene), "--checkpoint", ckpt, "--detector", "tiny",
                                 "--split", "test", "--out", str(tmp_path / "pred")])
    assert r.exit_code == 0, r.output
    assert "3 frames" in r.output


def test_plugin_in_a_fresh_process(tmp_path, scene):
    """The entry point is read from package metadata, as an installed plug-in is."""
    root = make_plugin(tmp_path / "site")
    env = dict(os.environ, PYTHONPATH=str(root) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    p = subprocess.run([sys.executable, "-m", "modest_bench.cli", "train", "--data", str(scene), "--labels",
                        str(scene / "training" / "label_2"), "--detector", "tiny", "--work", str(tmp_path / "w")],
                       capture_output=True, text=True, env=env)
    if p.returncode != 0 and "No module named modest_bench.cli.__main__" in p.stderr:
        p = subprocess.run([sys.executable, "-c", "from modest_bench.cli import main; main()", "train", "--data",
                            str(scene), "--labels", str(scene / "training" / "label_2"), "--detector", "tiny",
                            "--work", str(tmp_path / "w")], capture_output=True, text=True, env=env)
    assert p.returncode == 0, p.stderr
    assert (tmp_path / "w" / "tiny.json").is_file()


def test_unknown_and_broken_plugins(plugin):
    with pytest.raises(ConfigError, match="unknown detector 'nope'.*available: .*tiny"):
        get_detector("nope")
    with pytest.raises(ConfigError, match="'broken'.*failed to load: ModuleNotFoundError"):
        get_detector("broken")
    with pytest.raises(ConfigError, match="no train\\(\\)/predict\\(\\)"):
        get_detector("notadet")
    with pytest.raises(ConfigError, match="bad options"):
        get_detector("tiny", colour="red")


def test_cli_unknown_detector_exits_2(scene, tmp_path):
    p = subprocess.run([sys.executable, "-c", "from modest_bench.cli import main; main()", "train", "--data",
                        str(scene), "--labels", str(scene / "training" / "label_2"), "--detector", "nope",
                        "--work", str(tmp_path / "w")], capture_output=True, text=True)
    assert p.returncode == 2
    assert p.stderr.strip().count("\n") == 0 and "unknown detector 'nope'" in p.stderr
    assert not (tmp_path / "w").exists()
    r = CliRunner().invoke(cli, ["train", "--data", str(scene), "--labels", str(scene / "training" / "label_2"),
                                 "-o", "epochs", "--work", str(tmp_path / "w")])
    assert r.exit_code == 2 and "KEY=VALUE" in r.output
