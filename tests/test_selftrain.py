"""Self-training: the workspace, resume after a real kill, invalidation by changed inputs,
bad inputs naming the round, and one real run with the bev detector."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from modest_bench.cli import cli
from modest_bench.errors import ConfigError, ContractError, DataError, WorkError
from modest_bench.kitti import read_labels
from modest_bench.selftrain import selftrain

from test_detector_scene import build_scene_data
from test_plugin_entrypoint import make_plugin


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return build_scene_data(tmp_path_factory.mktemp("scene") / "data", n_train=6, n_test=4, seed=2)


@pytest.fixture()
def plugin(tmp_path, monkeypatch):
    root = make_plugin(tmp_path / "site")
    monkeypatch.syspath_prepend(str(root))
    yield root
    sys.modules.pop("mb_tiny_plugin", None)


@pytest.fixture()
def seeds(scene, tmp_path):
    """Seed labels: GT with the sizes jittered, type Dynamic (a copy the test may edit)."""
    out = tmp_path / "seeds"
    out.mkdir()
    rng = np.random.default_rng(0)
    for f in (scene / "ImageSets" / "train.txt").read_text().split():
        lab = read_labels(scene / "training" / "label_2" / f"{f}.txt").with_type("Dynamic")
        lab.dims = lab.dims * rng.uniform(0.9, 1.1, lab.dims.shape)
        from modest_bench.kitti import write_labels

        write_labels(out / f"{f}.txt", lab)
    return out


def _count(path: Path) -> int:
    return int(path.read_text()) if path.exists() else 0


def _run(scene, work, seeds, counter, **kw):
    opts = {"counter": str(counter), **kw.pop("detector_options", {})}
    return selftrain(scene, work, seeds=seeds, detector="tiny", rounds=kw.pop("rounds", 2), pp_filter=False,
                     detector_options=opts, workers=1, progress=False, **kw)


def test_workspace_resume_and_invalidation(plugin, scene, seeds, tmp_path):
    work, n = tmp_path / "work", tmp_path / "count"
    res = _run(scene, work, seeds, n)
    assert _count(n) == 3 and [r["skipped"] for r in res["rounds"]] == [False] * 3
    for r in range(3):
        rd = work / f"round_{r:02d}"
        for p in ("labels", "model", "pred_train", "pred_test", "eval.json", "DONE"):
            assert (rd / p).exists(), (r, p)
        done = json.loads((rd / "DONE").read_text())
        assert set(done["inputs"]) >= {"source", "data", "detector", "seed"}
        ev = json.loads((rd / "eval.json").read_text())
        assert "ap_bev_r40" in ev["methods"][f"R{r}"]
    # R0 trains on a copy of the seeds; R1 on R0's filtered predictions (the tiny oracle
    # predicts GT, so R1's labels are GT boxes)
    f0 = sorted((work / "round_00" / "labels").glob("*.txt"))[0]
    assert f0.read_bytes() == (seeds / f0.name).read_bytes()
    r1 = read_labels(work / "round_01" / "labels" / f0.name)
    gt = read_labels(scene / "training" / "label_2" / f0.name)
    assert len(r1) and np.allclose(np.sort(r1.loc[:, 2]), np.sort(gt.loc[:, 2]))
    summary = (work / "summary.md").read_text()
    assert all(f"| R{r} |" in summary for r in range(3)) and "0-80 m" in summary
    assert (work / "ap_vs_round.png").stat().st_size > 1000

    # nothing changed: nothing recomputed
    done0 = (work / "round_00" / "DONE").read_bytes()
    res = _run(scene, work, seeds, n)
    assert _count(n) == 3 and all(r["skipped"] for r in res["rounds"])
    assert (work / "round_00" / "DONE").read_bytes() == done0
    # one more round: only R3 runs
    _run(scene, work, seeds, n, rounds=3)
    assert _count(n) == 4
    # a changed seed file invalidates R0 and so every later round
    first = sorted(seeds.iterdir())[0]
    first.write_text(first.read_text().splitlines()[0] + "\n" if first.read_text() else "")
    res = _run(scene, work, seeds, n, rounds=3)
    assert _count(n) == 8 and not any(r["skipped"] for r in res["rounds"])
    # a changed detector option, too
    _run(scene, work, seeds, n, rounds=3, detector_options={"score": 0.8})
    assert _count(n) == 12
    # a changed seed of the detector, too
    _run(scene, work, seeds, n, rounds=3, detector_options={"score": 0.8}, seed=1)
    assert _count(n) == 16
    # an output deleted by hand is recomputed (with the rounds after it)
    import shutil

    shutil.rmtree(work / "round_02" / "pred_test")
    res = _run(scene, work, seeds, n, rounds=3, detector_options={"score": 0.8}, seed=1)
    assert _count(n) == 18 and [r["skipped"] for r in res["rounds"]] == [True, True, False, False]
    (work / "round_03" / "model" / "tiny.json").unlink()  # so is a lost checkpoint
    res = _run(scene, work, seeds, n, rounds=3, detector_options={"score": 0.8}, seed=1)
    assert _count(n) == 19 and [r["skipped"] for r in res["rounds"]] == [True, True, True, False]


def _cli(args, env):
    return subprocess.run([sys.executable, "-c", "from modest_bench.cli import main; main()", *args],
                          capture_output=True, text=True, env=env)


def test_killed_run_resumes_at_the_unfinished_round(plugin, scene, seeds, tmp_path):
    env = dict(os.environ, PYTHONPATH=str(plugin) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    work, n = tmp_path / "work", tmp_path / "count"
    base = ["selftrain", "--data", str(scene), "--seeds", str(seeds), "--detector", "tiny", "--rounds", "2",
            "--work", str(work), "--no-pp-filter", "--workers", "1", "-o", f"counter={n}"]
    # SIGKILL inside R1's training (the 2nd train call)
    p = _cli(base + ["-o", "kill_on_call=2"], env)
    assert p.returncode == -9, p.stderr
    assert (work / "round_00" / "DONE").is_file() and not (work / "round_01" / "DONE").exists()
    assert _count(n) == 1
    done0 = (work / "round_00" / "DONE").read_bytes()
    # kill_on_call is not part of the detector config, so R0 stays valid
    p = _cli(base, env)
    assert p.returncode == 0, p.stderr
    assert _count(n) == 3  # R1 and R2 only; R0 was not retrained
    assert (work / "round_00" / "DONE").read_bytes() == done0
    assert "reused finished rounds: R0" in p.stderr
    assert "| R2 |" in p.stdout


def test_malformed_predictions_name_the_round_and_keep_finished_ones(plugin, scene, seeds, tmp_path):
    work, n = tmp_path / "work", tmp_path / "count"
    with pytest.raises(WorkError, match=r"round 01 \(predict train\): detector 'tiny' wrote malformed "
                                        r"predictions: .*round_01.*\.txt:1: non-finite number"):
        _run(scene, work, seeds, n, detector_options={"malformed_from": 2})
    assert (work / "round_00" / "DONE").is_file() and not (work / "round_01" / "DONE").exists()
    assert (work / "summary.md").is_file() and "| R0 |" in (work / "summary.md").read_text()


def test_pp_filter_without_pp_scores_names_the_round(plugin, scene, seeds, tmp_path):
    work = tmp_path / "work"
    with pytest.raises(DataError, match=r"round 01 \(labels\)"):
        selftrain(scene, work, seeds=seeds, detector="tiny", rounds=1, pp_filter=True, workers=1, progress=False)
    assert (work / "round_00" / "DONE").is_file()


def test_bad_inputs(plugin, scene, seeds, tmp_path):
    with pytest.raises(ConfigError, match="seed labels are missing"):
        selftrain(scene, tmp_path / "w", detector="tiny")
    with pytest.raises(ConfigError, match="not both"):
        selftrain(scene, tmp_path / "w", seeds=seeds, supervised=True, detector="tiny")
    with pytest.raises(ConfigError, match="unknown detector 'nope'"):
        selftrain(scene, tmp_path / "w", seeds=seeds, detector="nope")
    with pytest.raises(ConfigError, match="'rounds' parameter"):
        selftrain(scene, tmp_path / "w", seeds=seeds, detector="tiny", rounds=-1)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ContractError, match=r"round 00 \(labels\): .*empty: no label file for any of the 6 train"):
        selftrain(scene, tmp_path / "w", seeds=empty, detector="tiny")
    assert not (tmp_path / "w" / "round_00").exists()
    with pytest.raises(ContractError, match=r"round 00 \(labels\): .*nowhere: seed label folder is missing"):
        selftrain(scene, tmp_path / "w", seeds=tmp_path / "nowhere", detector="tiny")


def test_cli_bad_inputs_exit_2(scene, seeds, tmp_path):
    runner = CliRunner()
    base = ["selftrain", "--data", str(scene), "--work", str(tmp_path / "w")]
    for extra, msg in ((["--seeds", str(seeds), "--supervised"], "not both"),
                       ([], "--seeds is required"),
                       (["--seeds", str(tmp_path / "nowhere")], "does not exist"),
                       (["--seeds", str(seeds), "--rounds", "-1"], "-1")):
        r = runner.invoke(cli, base + extra)
        assert r.exit_code == 2 and msg in r.output, (extra, r.output)
    env = dict(os.environ)
    p = _cli(base + ["--seeds", str(seeds), "--detector", "nope"], env)
    assert p.returncode == 2 and "unknown detector 'nope'" in p.stderr and "Traceback" not in p.stderr
    assert not (tmp_path / "w" / "round_00").exists()


def test_frames_without_seeds_are_left_out(plugin, scene, seeds, tmp_path):
    (seeds / "000003.txt").unlink()
    work = tmp_path / "w"
    selftrain(scene, work, seeds=seeds, detector="tiny", rounds=1, pp_filter=False, workers=1, progress=False)
    train = (scene / "ImageSets" / "train.txt").read_text().split()
    want = [f for f in train if f != "000003"]
    assert (work / "data" / "ImageSets" / "train.txt").read_text().split() == want
    assert (scene / "ImageSets" / "train.txt").read_text().split() == train  # DATA untouched
    for r in ("round_00", "round_01"):
        assert sorted(p.stem for p in (work / r / "labels").glob("*.txt")) == want
        assert sorted(p.stem for p in (work / r / "pred_train").glob("*.txt")) == want
    assert json.loads((work / "selftrain.json").read_text())["train_frames"] == 5


def test_supervised_and_warm_start(plugin, scene, tmp_path):
    work, n = tmp_path / "work", tmp_path / "count"
    selftrain(scene, work, supervised=True, detector="tiny", rounds=1, pp_filter=False, warm_start=True,
              detector_options={"counter": str(n)}, workers=1, progress=False)
    for f in (work / "round_00" / "labels").glob("*.txt"):
        assert f.read_bytes() == (scene / "training" / "label_2" / f.name).read_bytes()
    ck0 = json.loads((work / "round_00" / "model" / "tiny.json").read_text())
    ck1 = json.loads((work / "round_01" / "model" / "tiny.json").read_text())
    assert ck0["init"] is None and Path(ck1["init"]).resolve() == (work / "round_00" / "model" / "tiny.json").resolve()


def test_selftrain_with_bev(scene, seeds, tmp_path):
    pytest.importorskip("torch")
    opts = {"widths": [8, 8, 16], "epochs": 2, "batch_size": 3, "progress": False}
    res = selftrain(scene, tmp_path / "w", seeds=seeds, detector="bev", rounds=1, pp_filter=False,
                    detector_options=opts, workers=1, progress=False)
    assert [r["round"] for r in res["rounds"]] == [0, 1]
    assert (tmp_path / "w" / "round_01" / "model" / "bev.pt").is_file()
    # R1's labels are a filtered subset of R0's train predictions (bit-exact boxes)
    for f in (tmp_path / "w" / "round_01" / "labels").glob("*.txt"):
        pred = read_labels(tmp_path / "w" / "round_00" / "pred_train" / f.name)
        lab = read_labels(f)
        rows = {tuple(np.r_[pred.loc[i], pred.dims[i], pred.ry[i]]) for i in range(len(pred))}
        assert all(tuple(np.r_[lab.loc[i], lab.dims[i], lab.ry[i]]) in rows for i in range(len(lab)))


def test_pp_filter_on_the_synthetic_world(plugin, tiny_lyft_seeds, tiny_lyft_pp, tmp_path):
    """The real pipeline: converted synthetic Lyft data, PP scores and MODEST seeds; R1's labels
    are R0's train predictions after the PP filter, a subset of those kept without it."""
    from modest_bench.dataset import Dataset

    kept = {}
    for pp in (True, False):
        work = tmp_path / f"w{pp}"
        res = selftrain(tiny_lyft_pp, work, seeds=tiny_lyft_seeds, detector="tiny", rounds=1, pp_filter=pp,
                        workers=1, progress=False)
        assert [r["round"] for r in res["rounds"]] == [0, 1]
        frames = Dataset(work / "data").split("train")  # the seeded train frames
        assert 0 < len(frames) <= len(Dataset(tiny_lyft_pp).split("train"))
        kept[pp] = sum(len(read_labels(work / "round_01" / "labels" / f"{f}.txt")) for f in frames)
        total = sum(len(read_labels(work / "round_00" / "pred_train" / f"{f}.txt")) for f in frames)
        ev = json.loads((work / "round_01" / "eval.json").read_text())
        assert ev["counts"]["frames"] == len(Dataset(tiny_lyft_pp).split("test"))
    assert 0 < kept[True] <= kept[False] <= total


def test_min_score_floor_of_pseudo_labels(plugin, scene, seeds, tmp_path):
    """The tiny oracle scores 0.9: a floor above drops every pseudo-label, one below keeps them."""
    def r1_boxes(work):
        return sum(len(read_labels(p)) for p in (work / "round_01" / "labels").glob("*.txt"))

    runner = CliRunner()
    for floor, want_empty in (("0.95", True), ("0.5", False)):
        work = tmp_path / f"w{floor}"
        r = runner.invoke(cli, ["selftrain", "--data", str(scene), "--seeds", str(seeds), "--detector", "tiny",
                                "--rounds", "1", "--work", str(work), "--no-pp-filter", "--workers", "1",
                                "--min-score", floor])
        assert r.exit_code == 0, r.output
        assert (r1_boxes(work) == 0) == want_empty
        assert json.loads((work / "selftrain.json").read_text())["label_source"]["min_score"] == float(floor)
    # the small footprints' floor (< 1.5 m^2) is their own: above the oracle's 0.9 it drops
    # the pedestrians and keeps every car
    def r1_sizes(work):
        return [bool(w * l < 1.5) for p in sorted((work / "round_01" / "labels").glob("*.txt"))
                for _, w, l in read_labels(p).dims]

    work = tmp_path / "wsmall"
    r = runner.invoke(cli, ["selftrain", "--data", str(scene), "--seeds", str(seeds), "--detector", "tiny",
                            "--rounds", "1", "--work", str(work), "--no-pp-filter", "--workers", "1",
                            "--min-score", "0.5", "--min-score-small", "0.95"])
    assert r.exit_code == 0, r.output
    small = r1_sizes(tmp_path / "w0.5")
    assert any(small) and not all(small)
    assert r1_sizes(work) == [False] * small.count(False)
    assert json.loads((work / "selftrain.json").read_text())["label_source"]["min_score_small"] == 0.95


def test_height_prior_drops_small_low_labels(plugin, scene, seeds, tmp_path):
    """--min-height-small: R1 keeps no small footprint lower than it, every other label; the
    default (none) leaves the label source's hash as it was before the option existed."""
    from modest_bench.rounds import PseudoLabels

    def r1(work):
        return [(float(h), bool(w * l < 1.5)) for p in sorted((work / "round_01" / "labels").glob("*.txt"))
                for h, w, l in read_labels(p).dims]

    runner = CliRunner()
    base = ["selftrain", "--data", str(scene), "--seeds", str(seeds), "--detector", "tiny", "--rounds", "1",
            "--no-pp-filter", "--workers", "1", "--min-score", "0.5"]
    assert runner.invoke(cli, base + ["--work", str(tmp_path / "plain")]).exit_code == 0
    plain = r1(tmp_path / "plain")
    small_h = sorted(h for h, small in plain if small)
    assert len(small_h) >= 2 and any(not small for _, small in plain)
    prior = small_h[len(small_h) // 2]  # about half the small labels are lower
    r = runner.invoke(cli, base + ["--work", str(tmp_path / "prior"), "--min-height-small", str(prior)])
    assert r.exit_code == 0, r.output
    want = sorted(x for x in plain if not x[1] or x[0] >= prior)
    assert sorted(r1(tmp_path / "prior")) == want and len(want) < len(plain)
    assert json.loads((tmp_path / "prior" / "selftrain.json").read_text())["label_source"]["min_height_small"] == prior
    assert "min_height_small" not in PseudoLabels().config() and PseudoLabels(min_height_small=1.2).config()[
        "min_height_small"] == 1.2
    # a detector's pseudo_label_min_height_small is the default (bev sets one), the flag overrides it
    from modest_bench.detectors.base import get_detector

    det = get_detector("tiny", counter=str(tmp_path / "n"))
    det.pseudo_label_min_height_small = prior
    selftrain(scene, tmp_path / "attr", seeds=seeds, detector=det, rounds=1, pp_filter=False, workers=1,
              progress=False, filter_options={"min_score": 0.5})
    assert sorted(r1(tmp_path / "attr")) == want
    selftrain(scene, tmp_path / "off", seeds=seeds, detector=det, rounds=1, pp_filter=False, workers=1,
              progress=False, filter_options={"min_score": 0.5, "min_height_small": 0.0})
    assert sorted(r1(tmp_path / "off")) == sorted(plain)


def test_length_prior_lengthens_far_r1_labels(plugin, scene, seeds, tmp_path):
    """--length-prior: R1's labels are the plain ones with the far car-wide boxes given the
    near ones' median length (the reference's rule, applied here to the plain R1); off by
    default, on from a detector's pseudo_label_length_prior, off again with the flag."""
    from modest_bench.detectors.base import get_detector
    from modest_bench.reference.pseudo_labels import apply_length_prior, length_prior_length
    from modest_bench.rounds import PseudoLabels

    def r1(work):
        return {p.stem: read_labels(p) for p in sorted((work / "round_01" / "labels").glob("*.txt"))}

    runner = CliRunner()
    base = ["selftrain", "--data", str(scene), "--seeds", str(seeds), "--detector", "tiny", "--rounds", "1",
            "--no-pp-filter", "--workers", "1", "--min-score", "0.5"]
    assert runner.invoke(cli, base + ["--work", str(tmp_path / "plain")]).exit_code == 0
    r = runner.invoke(cli, base + ["--work", str(tmp_path / "prior"), "--length-prior"])
    assert r.exit_code == 0, r.output
    plain, prior = r1(tmp_path / "plain"), r1(tmp_path / "prior")
    length = length_prior_length(plain.values())
    grown = 0
    for fid, labels in plain.items():
        want, n = apply_length_prior(labels, length)
        grown += n
        np.testing.assert_allclose(prior[fid].dims, want.dims, atol=1e-9)
        np.testing.assert_allclose(prior[fid].loc, want.loc, atol=1e-9)
    assert grown >= 2
    assert json.loads((tmp_path / "prior" / "selftrain.json").read_text())["label_source"]["length_prior"] is True
    assert "length_prior" not in PseudoLabels().config() and PseudoLabels(length_prior=True).config()["length_prior"]
    with pytest.raises(ConfigError, match="length_prior must be True or False"):
        PseudoLabels(length_prior=1)
    det = get_detector("tiny", counter=str(tmp_path / "n"))
    det.pseudo_label_length_prior = True
    selftrain(scene, tmp_path / "attr", seeds=seeds, detector=det, rounds=1, pp_filter=False, workers=1,
              progress=False, filter_options={"min_score": 0.5})
    assert {f: l.dims.tolist() for f, l in r1(tmp_path / "attr").items()} == {f: l.dims.tolist()
                                                                           for f, l in prior.items()}
    selftrain(scene, tmp_path / "off", seeds=seeds, detector=det, rounds=1, pp_filter=False, workers=1,
              progress=False, filter_options={"min_score": 0.5, "length_prior": False})
    assert {f: l.dims.tolist() for f, l in r1(tmp_path / "off").items()} == {f: l.dims.tolist()
                                                                          for f, l in plain.items()}
    assert json.loads((tmp_path / "off" / "selftrain.json").read_text())["label_source"]["length_prior"] is False
    r = runner.invoke(cli, base + ["--work", str(tmp_path / "flag"), "--no-length-prior"])
    assert r.exit_code == 0 and json.loads((tmp_path / "flag" / "selftrain.json").read_text())[
        "label_source"]["length_prior"] is False


def test_length_prior_rounds_stops_the_prior_after_its_round(plugin, scene, seeds, tmp_path):
    """--length-prior-rounds 1: R1's labels and hash are --length-prior's, R2's are its own
    R1 predictions filtered as without the prior (the prior would have grown some), hashed
    as without it; the option needs the prior and is validated."""
    from modest_bench.reference.pseudo_labels import (apply_length_prior, filter_pseudo_labels,
                                                      length_prior_length)
    from modest_bench.rounds import PseudoLabels

    def labels(work, r):
        return {p.stem: read_labels(p) for p in sorted((work / f"round_{r:02d}" / "labels").glob("*.txt"))}

    def done(work, r):
        return json.loads((work / f"round_{r:02d}" / "DONE").read_text())["inputs"]["source"]

    runner = CliRunner()
    base = ["selftrain", "--data", str(scene), "--seeds", str(seeds), "--detector", "tiny", "--rounds", "2",
            "--no-pp-filter", "--workers", "1", "--min-score", "0.5"]
    for name, extra in (("prior", ["--length-prior"]), ("first", ["--length-prior-rounds", "1"])):
        r = runner.invoke(cli, base + ["--work", str(tmp_path / name), *extra])
        assert r.exit_code == 0, r.output
    prior, first = tmp_path / "prior", tmp_path / "first"
    assert {f: l.dims.tolist() for f, l in labels(first, 1).items()} == {f: l.dims.tolist()
                                                                      for f, l in labels(prior, 1).items()}
    assert done(first, 1) == done(prior, 1) and done(first, 1)["length_prior"] is True
    assert "length_prior" not in done(first, 2) and done(prior, 2)["length_prior"] is True
    want = tmp_path / "want"
    filter_pseudo_labels(first / "data", first / "round_01" / "pred_train", want, split="train", use_pp=False,
                         min_score=0.5, workers=1, progress=False)
    want = {p.stem: read_labels(p) for p in sorted(want.glob("*.txt"))}
    got = labels(first, 2)
    assert sorted(got) == sorted(want)
    for fid in want:
        np.testing.assert_allclose(got[fid].dims, want[fid].dims, atol=1e-9)
        np.testing.assert_allclose(got[fid].loc, want[fid].loc, atol=1e-9)
    length = length_prior_length(want.values())
    assert sum(apply_length_prior(ls, length)[1] for ls in want.values()) >= 1  # the prior would act here
    ls = json.loads((first / "selftrain.json").read_text())["label_source"]
    assert ls["length_prior"] is True and ls["length_prior_rounds"] == 1
    for bad in (0, True, 1.5):
        with pytest.raises(ConfigError, match="length_prior_rounds must be None or an int >= 1"):
            PseudoLabels(length_prior=True, length_prior_rounds=bad)
    with pytest.raises(ConfigError, match="length_prior_rounds needs length_prior=True"):
        PseudoLabels(length_prior_rounds=2)
    r = runner.invoke(cli, base + ["--work", str(tmp_path / "both"), "--length-prior-rounds", "1",
                                   "--no-length-prior"])
    assert r.exit_code == 2 and "not both" in r.output and not (tmp_path / "both").exists()


def test_quota_round_keeps_label_counts(plugin, scene, seeds, tmp_path):
    """The tiny oracle scores 0.9: a floor of 0.95 leaves no R1 label, unless R1 must keep
    the seeds' count in every depth band and footprint group (--quota-round 0), which brings
    the floor down to the oracle's score; --quota-round 1 starts only after R1."""
    def labels_of(work, r):
        return sum(len(read_labels(p)) for p in (work / f"round_{r:02d}" / "labels").glob("*.txt"))

    runner = CliRunner()
    base = ["selftrain", "--data", str(scene), "--seeds", str(seeds), "--detector", "tiny", "--rounds", "1",
            "--no-pp-filter", "--workers", "1", "--min-score", "0.95", "--quota-min-score", "0.5"]
    r = runner.invoke(cli, base + ["--work", str(tmp_path / "low"), "--min-score", "0.5"])
    assert r.exit_code == 0, r.output
    every = labels_of(tmp_path / "low", 1)
    assert every > 0
    for flag, want in ((["--no-quota"], 0), (["--quota-round", "0"], every), (["--quota-round", "1"], 0)):
        work = tmp_path / "w".join(flag)
        r = runner.invoke(cli, base + ["--work", str(work)] + flag)
        assert r.exit_code == 0, r.output
        assert labels_of(work, 1) == want, flag
        src = json.loads((work / "selftrain.json").read_text())["label_source"]
        assert src["quota_round"] == (None if flag == ["--no-quota"] else int(flag[1]))
        assert src["quota_min_score"] == 0.5
    r = runner.invoke(cli, base + ["--work", str(tmp_path / "wx"), "--no-quota", "--quota-round", "1"])
    assert r.exit_code == 2 and "not both" in r.output and not (tmp_path / "wx").exists()
    from modest_bench.rounds import PseudoLabels

    with pytest.raises(ConfigError, match="quota_round"):
        PseudoLabels(quota_round=-1)


def test_self_training_frames_need_not_be_seed_frames(plugin, scene, seeds, tmp_path):
    """Table 8: R0 trains on the seeded frames only, predicts on every self-training frame,
    and the later rounds train on all of them."""
    for f in ("000001", "000003", "000004"):
        (seeds / f"{f}.txt").unlink()
    train = (scene / "ImageSets" / "train.txt").read_text().split()
    seeded = [f for f in train if (seeds / f"{f}.txt").is_file()]
    work, n = tmp_path / "w", tmp_path / "count"
    res = _run(scene, work, seeds, n, rounds=1, train_scenes=1.0)
    assert [r["skipped"] for r in res["rounds"]] == [False, False]
    assert (work / "data_r0" / "ImageSets" / "train.txt").read_text().split() == seeded
    assert (work / "data" / "ImageSets" / "train.txt").read_text().split() == train
    assert sorted(p.stem for p in (work / "round_00" / "labels").glob("*.txt")) == seeded
    for r in ("round_00", "round_01"):
        assert sorted(p.stem for p in (work / r / "pred_train").glob("*.txt")) == train
    assert sorted(p.stem for p in (work / "round_01" / "labels").glob("*.txt")) == train
    cfg = json.loads((work / "selftrain.json").read_text())
    assert (cfg["r0_frames"], cfg["train_frames"], cfg["train_scenes"]) == (len(seeded), len(train), 1.0)
    # the same run again reuses both rounds; the default (seeded frames only) redoes them
    assert all(r["skipped"] for r in _run(scene, work, seeds, n, rounds=1, train_scenes=1.0)["rounds"])
    res = _run(scene, work, seeds, n, rounds=1)
    assert not any(r["skipped"] for r in res["rounds"])
    assert sorted(p.stem for p in (work / "round_01" / "labels").glob("*.txt")) == seeded
    # from the CLI as a user runs it
    r = CliRunner().invoke(cli, ["selftrain", "--data", str(scene), "--seeds", str(seeds), "--detector", "tiny",
                                 "--rounds", "1", "--work", str(tmp_path / "cli"), "--no-pp-filter",
                                 "--no-fov-filter", "--train-scenes", "1", "--workers", "1"])
    assert r.exit_code == 0, r.output
    assert sorted(p.stem for p in (tmp_path / "cli" / "round_01" / "labels").glob("*.txt")) == train
    assert json.loads((tmp_path / "cli" / "selftrain.json").read_text())["label_source"]["fov"] is False


def test_label_source_config_feeds_the_hash(plugin, scene, seeds, tmp_path):
    from modest_bench.rounds import PseudoLabels

    work, n = tmp_path / "w", tmp_path / "count"
    _run(scene, work, seeds, n, rounds=1)
    assert _count(n) == 2
    done1 = json.loads((work / "round_01" / "DONE").read_text())
    assert done1["inputs"]["source"]["kind"] == "pseudo-labels" and done1["inputs"]["source"]["fov"] is True
    # a changed label source redoes R1 only
    selftrain(scene, work, seeds=seeds, detector="tiny", rounds=1, workers=1, progress=False,
              detector_options={"counter": str(n)}, label_source=PseudoLabels(pp_filter=False, fov=False))
    assert _count(n) == 3
    assert json.loads((work / "selftrain.json").read_text())["label_source"]["fov"] is False
    with pytest.raises(ConfigError, match="unknown pseudo-label option"):
        _run(scene, work, seeds, n, rounds=1, filter_options={"gama": 0.5})
    with pytest.raises(ConfigError, match="not both"):
        _run(scene, work, seeds, n, rounds=1, label_source=PseudoLabels())


def test_handed_on_labels_are_the_label_source_applied(plugin, scene, seeds, tmp_path):
    """What the report reads: R1's own labels after R0, and after the last round the same
    filter selftrain would apply."""
    from modest_bench.reference.pseudo_labels import filter_pseudo_labels
    from modest_bench.selftrain import handed_on_labels

    work, n = tmp_path / "w", tmp_path / "count"
    _run(scene, work, seeds, n, rounds=1, filter_options={"nms_iou": 0.3})
    assert handed_on_labels(work, 0, tmp_path / "x") == work / "round_01" / "labels"
    got = handed_on_labels(work, 1, tmp_path / "after1")
    want = filter_pseudo_labels(work / "data", work / "round_01" / "pred_train", tmp_path / "want", use_pp=False,
                                nms_iou=0.3, workers=1, progress=False)
    assert {p.name: p.read_bytes() for p in got.iterdir()} == {p.name: p.read_bytes() for p in want.iterdir()}


def test_fov_rule_reaches_the_pseudo_labels_and_their_hash(plugin, scene, seeds, tmp_path):
    """--fov-rule label_2: R1's labels are R0's train predictions filtered with that rule,
    the round's hash records it, the default (the authors' centre test) hashes as before;
    a detector may name its own rule (pseudo_label_fov_rule); a bad rule is refused."""
    from modest_bench.detectors.base import get_detector
    from modest_bench.reference.pseudo_labels import filter_pseudo_labels
    from modest_bench.rounds import PseudoLabels

    def done(work):
        return json.loads((work / "round_01" / "DONE").read_text())["inputs"]["source"]

    runner = CliRunner()
    base = ["selftrain", "--data", str(scene), "--seeds", str(seeds), "--detector", "tiny", "--rounds", "1",
            "--no-pp-filter", "--workers", "1", "--min-score", "0.5"]
    r = runner.invoke(cli, base + ["--work", str(tmp_path / "l2"), "--fov-rule", "label_2"])
    assert r.exit_code == 0, r.output
    work = tmp_path / "l2"
    want = tmp_path / "want"
    filter_pseudo_labels(work / "data", work / "round_00" / "pred_train", want, split="train", use_pp=False,
                         min_score=0.5, workers=1, progress=False, fov_rule="label_2")
    got = {p.stem: read_labels(p).loc.tolist() for p in sorted((work / "round_01" / "labels").glob("*.txt"))}
    assert got == {p.stem: read_labels(p).loc.tolist() for p in sorted(want.glob("*.txt"))}
    assert done(work)["fov_rule"] == "label_2"
    assert "fov_rule" not in PseudoLabels().config() and PseudoLabels(fov_rule="label_2").config()["fov_rule"]
    det = get_detector("tiny", counter=str(tmp_path / "n"))
    det.pseudo_label_fov_rule = "label_2"
    selftrain(scene, tmp_path / "attr", seeds=seeds, detector=det, rounds=1, pp_filter=False, workers=1,
              progress=False, filter_options={"min_score": 0.5})
    assert done(tmp_path / "attr")["fov_rule"] == "label_2"
    with pytest.raises(ConfigError, match="fov_rule must be one of"):
        PseudoLabels(fov_rule="middle")
    r = runner.invoke(cli, base + ["--work", str(tmp_path / "bad"), "--fov-rule", "middle"])
    assert r.exit_code == 2 and "--fov-rule" in r.output and not (tmp_path / "bad").exists()
