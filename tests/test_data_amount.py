"""The paper's data-amount experiments from the CLI: seeds from a fraction of the train
scenes (Table 8, Fig. 6), and the PP score from the first N traversals (Fig. 6)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from helpers import run_cli
from modest_bench.dataset import Dataset
from modest_bench.errors import ConfigError
from modest_bench.reference.pp_score import load_pp_score, pp_score_frame_reference
from modest_bench.reference.seeds import LEGACY
from modest_bench.subsets import scene_order, scene_subset


def scenes_of(ds, frames):
    return {ds.frames[f]["sequence"] for f in frames}


def test_scene_subsets_are_nested_whole_scenes(tiny_lyft_data):
    ds = Dataset(tiny_lyft_data)
    train = ds.split("train")
    order = scene_order(ds, train)
    assert sorted(order) == sorted(scenes_of(ds, train))
    prev = set()
    for frac in (0.01, 0.25, 0.5, 0.75, 1.0):
        sub = scene_subset(ds, train, frac)
        scenes = scenes_of(ds, sub)
        assert len(scenes) == max(1, int(np.ceil(frac * len(order) - 1e-9)))
        assert prev <= scenes  # nested
        # whole scenes, in the split's order
        assert sub == [f for f in train if ds.frames[f]["sequence"] in scenes]
        prev = scenes
    assert scene_subset(ds, train, 1.0) == train
    assert scene_subset(ds, train, 0.5) == scene_subset(Dataset(tiny_lyft_data), train, 0.5)  # fixed
    with pytest.raises(ConfigError, match="'fraction'"):
        scene_subset(ds, train, 0.0)


def test_cli_seeds_from_a_fraction_of_the_scenes(tiny_lyft_pp, tmp_path, capsys):
    ds = Dataset(tiny_lyft_pp)
    out = tmp_path / "seeds"
    code, stdout, err = run_cli(["seeds", "--data", tiny_lyft_pp, "--out", out, "--scenes", "0.5",
                                 "--workers", "1"], capsys)
    assert code == 0, err
    manifest = json.loads((out / "manifest.json").read_text())
    asked = set(manifest["frames"]) | set(manifest["skipped"])
    assert asked == set(scene_subset(ds, ds.split("train"), 0.5))
    assert sorted(p.stem for p in out.glob("*.txt")) == sorted(manifest["frames"])
    code, _, err = run_cli(["seeds", "--data", tiny_lyft_pp, "--out", tmp_path / "bad", "--scenes", "0"], capsys)
    assert code == 2 and "--scenes" in err
    # --legacy records modest-bench's earlier rules in the manifest
    code, _, err = run_cli(["seeds", "--data", tiny_lyft_pp, "--out", tmp_path / "legacy", "--scenes", "0.5",
                            "--legacy", "--workers", "1"], capsys)
    assert code == 0, err
    params = json.loads((tmp_path / "legacy" / "manifest.json").read_text())["params"]
    assert all(params[k] == v for k, v in LEGACY.items()) and manifest["params"]["box_bottom"] == "scan"


def test_cli_pp_score_from_the_first_traversals(tmp_path, capsys):
    from test_pp_score import build_world

    data = build_world(tmp_path / "data", n_traversals=4)
    ds = Dataset(data)
    many = [f for f in ds.split("train") if len(ds.traversals.get(f, [])) >= 3]
    assert many
    code, _, err = run_cli(["pp-score", "--data", data, "--max-traversals", "2", "--workers", "1"], capsys)
    assert code == 0, err
    manifest = json.loads((data / "pp_score" / "manifest.json").read_text())
    assert manifest["params"]["max_traversals"] == 2 and max(manifest["frames"].values()) == 2
    for fid in many[:2]:
        want = pp_score_frame_reference(ds, fid, ds.traversals[fid][:2])
        np.testing.assert_allclose(load_pp_score(data, fid), want, atol=1e-6)
        assert not np.allclose(want, pp_score_frame_reference(ds, fid, ds.traversals[fid]), atol=1e-3)
    code, _, err = run_cli(["pp-score", "--data", data, "--max-traversals", "1"], capsys)
    assert code == 2 and "--max-traversals" in err
