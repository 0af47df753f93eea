"""`eval` on a label set with a manifest.json (seeds) scores the frames the manifest
lists; the dataset identity and protocol come from meta.json (old DATA: the guess)."""

from __future__ import annotations

import json
import shutil

from helpers import run_cli
from modest_bench.dataset import Dataset, dataset_identity


def test_seeds_are_scored_on_their_manifest_frames(tiny_lyft_data, tiny_lyft_seeds, tmp_path, capsys):
    # a seeds folder whose producer skipped every third train frame (no file, not listed)
    seeds = tmp_path / "seeds"
    shutil.copytree(tiny_lyft_seeds, seeds)
    manifest = json.loads((seeds / "manifest.json").read_text())
    for fid in sorted(manifest["frames"])[::3]:
        del manifest["frames"][fid]
        manifest["skipped"][fid] = "skipped by the test"
        (seeds / f"{fid}.txt").unlink()
    (seeds / "manifest.json").write_text(json.dumps(manifest))
    train = Dataset(tiny_lyft_data).split("train")
    listed = sorted(manifest["frames"])
    assert manifest["split"] == "train" and 0 < len(listed) < len(train)
    tiny_lyft_seeds = seeds
    out = tmp_path / "seeds.json"
    code, _, err = run_cli(["eval", tiny_lyft_seeds, "--data", tiny_lyft_data, "--json", out], capsys)
    assert code == 0, err
    assert f"scoring the {len(listed)} frames of split 'train'" in err
    result = json.loads(out.read_text())
    assert result["counts"]["frames"] == len(listed)
    # the same as naming those frames by hand
    frames = tmp_path / "frames.txt"
    frames.write_text("".join(f + "\n" for f in listed))
    by_hand = tmp_path / "by_hand.json"
    code, _, err = run_cli(["eval", tiny_lyft_seeds, "--data", tiny_lyft_data, "--split", "train",
                            "--frames", frames, "--json", by_hand], capsys)
    assert code == 0, err
    assert json.loads(by_hand.read_text())["methods"] == result["methods"]
    # a manifest naming a frame outside the asked split: one line, exit 2
    code, _, err = run_cli(["eval", tiny_lyft_seeds, "--data", tiny_lyft_data, "--split", "test"], capsys)
    assert code == 2 and "manifest.json lists frame" in err and "not in split 'test'" in err


def test_identity_from_meta_and_the_fallback(tiny_lyft_data, tiny_nuscenes_data, tmp_path):
    assert (Dataset(tiny_lyft_data).dataset, Dataset(tiny_lyft_data).protocol) == ("lyft", "modest-lyft")
    assert (Dataset(tiny_nuscenes_data).dataset, Dataset(tiny_nuscenes_data).protocol) == \
        ("nuscenes", "modest-nuscenes")
    # DATA converted before meta.json recorded them: the guess from "source"
    assert dataset_identity({"source": "nuscenes"}) == ("nuscenes", "modest-nuscenes")
    assert dataset_identity({"source": "lyft"}) == ("lyft", "modest-lyft")
    assert dataset_identity({"dataset": "kitti", "source": "kitti"}) == ("kitti", "kitti")
    old = tmp_path / "old"
    shutil.copytree(tiny_nuscenes_data, old, ignore=shutil.ignore_patterns("training"))
    meta = json.loads((old / "meta.json").read_text())
    del meta["dataset"], meta["protocol"]
    (old / "meta.json").write_text(json.dumps(meta))
    assert Dataset(old).protocol == "modest-nuscenes"
