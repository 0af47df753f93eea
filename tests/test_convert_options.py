"""Convert options that restore modest-bench's former choices or pick a subset:
--sample-tokens (the authors' 2019 Lyft set), --label-2-rule centre, --train-frames all,
--test-frames traversals; run as a user runs them."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from pyquaternion import Quaternion

from helpers import run_cli
from modest_bench.dataset import Dataset
from modest_bench.kitti import read_labels


def _lyft_sdk(raw):
    from lyft_dataset_sdk.lyftdataset import LyftDataset

    jp = next(p.parent for p in Path(raw).glob("*/sample_data.json"))
    return LyftDataset(data_path=raw, json_path=jp, verbose=False)


def test_sample_tokens_convert_only_the_listed_samples(tiny_lyft_raw, tmp_path, capsys):
    sdk = _lyft_sdk(tiny_lyft_raw)
    samples = sorted(s["token"] for s in sdk.sample)
    listed = samples[::2]
    tokens = tmp_path / "tokens.txt"
    tokens.write_text("\n".join(listed) + "\n\n")
    out = tmp_path / "data"
    code, _, err = run_cli(["convert", "lyft", "--raw", tiny_lyft_raw, "--out", out, "--sample-tokens", tokens,
                            "--workers", "1", "--quiet"], capsys)
    assert code == 0, err
    ds = Dataset(out)
    assert sorted(r["tokens"]["sample"] for r in ds.frames.values()) == sorted(listed)
    assert ds.meta["sample_tokens"]["listed"] == ds.meta["sample_tokens"]["found"] == len(listed)
    # none of them in the dataset, or an empty file: one line, exit 2, nothing written
    tokens.write_text("not-a-token\n")
    code, _, err = run_cli(["convert", "lyft", "--raw", tiny_lyft_raw, "--out", tmp_path / "x",
                            "--sample-tokens", tokens, "--quiet"], capsys)
    assert code == 2 and "none of the --sample-tokens" in err and not (tmp_path / "x").exists()
    tokens.write_text("\n")
    code, _, err = run_cli(["convert", "lyft", "--raw", tiny_lyft_raw, "--out", tmp_path / "x",
                            "--sample-tokens", tokens, "--quiet"], capsys)
    assert code == 2 and "no sample token" in err and not (tmp_path / "x").exists()


def test_former_choices_behind_options(tiny_lyft_raw, tiny_lyft_data, tmp_path, capsys):
    out = tmp_path / "data"
    code, _, err = run_cli(["convert", "lyft", "--raw", tiny_lyft_raw, "--out", out, "--label-2-rule", "centre",
                            "--train-frames", "all", "--test-frames", "traversals", "--workers", "1", "--quiet"],
                           capsys)
    assert code == 0, err
    ds, default = Dataset(out), Dataset(tiny_lyft_data)
    meta = ds.meta
    assert (meta["label_2_rule"], meta["train_frames"], meta["test_frames"]) == ("centre", "all", "traversals")
    # --train-frames all: every train keyframe; the default keeps the indexed ones
    train_keys = sorted(f for f, r in ds.frames.items() if r["keyframe"] and r["split"] == "train")
    assert ds.split("train") == train_keys and set(default.split("train")) < set(train_keys)
    assert ds.traversals.keys() == default.traversals.keys()
    # --test-frames traversals: the test keyframes with >= 2 traversals among the test sequences
    assert 0 < len(ds.split("test")) < len(default.split("test"))
    # --label-2-rule centre: the box centre, moved through the SDK to the real camera,
    # projects into the image in front of it
    sdk = _lyft_sdk(tiny_lyft_raw)
    from lyft_dataset_sdk.utils.geometry_utils import view_points

    changed = 0
    for fid in default.split("test")[::3]:
        tokens = ds.frames[fid]["tokens"]
        lidar_sd, cam_sd = sdk.get("sample_data", tokens["lidar"]), sdk.get("sample_data", tokens["camera"])
        pose = sdk.get("ego_pose", lidar_sd["ego_pose_token"])
        cam = sdk.get("calibrated_sensor", cam_sd["calibrated_sensor_token"])
        visible = []
        sample = sdk.get("sample", tokens["sample"])
        for ann in (sdk.get("sample_annotation", a) for a in sample["anns"]):
            if ann["category_name"] not in ("car", "truck", "bus", "other_vehicle", "emergency_vehicle",
                                            "pedestrian", "bicycle", "motorcycle"):
                continue
            c = Quaternion(pose["rotation"]).inverse.rotate(np.array(ann["translation"]) - pose["translation"])
            c = Quaternion(cam["rotation"]).inverse.rotate(c - np.array(cam["translation"]))
            uv = view_points(c.reshape(3, 1), np.array(cam["camera_intrinsic"]), normalize=True)
            visible.append(c[2] > 0 and 0 <= uv[0, 0] < cam_sd["width"] and 0 <= uv[1, 0] < cam_sd["height"])
        assert len(read_labels(ds.path("label_2", fid))) == sum(visible), fid
        changed += len(read_labels(default.path("label_2", fid))) != sum(visible)
    assert changed, "the authors' rule and the centre rule agree on every checked frame"
    assert json.loads((out / ".convert_plan.json").read_text())["label_2_rule"] == "centre"
