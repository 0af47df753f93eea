"""Seeds on the embedded synthetic Lyft world: MODEST beats MODEST-PP on precision
(PROTOCOL.md: 62.7 vs 27.8 at BEV IoU 0.25, 0-80 m, on real Lyft), measured with the
benchmark's own evaluator; and seeds on real data structures (manifest, KITTI files)."""

from __future__ import annotations

import numpy as np
import pytest

from modest_bench.dataset import Dataset
from modest_bench.evaluation import evaluate
from modest_bench.geometry import labels_to_lidar
from modest_bench.kitti import read_labels
from modest_bench.reference.pp_score import load_pp_score
from modest_bench.reference.seeds import SeedParams, generate_seeds, read_seeds_manifest, seeds_for_frame


@pytest.fixture(scope="module")
def both_variants(tiny_lyft_seeds, tiny_lyft_pp, tmp_path_factory):
    frames = sorted(read_seeds_manifest(tiny_lyft_seeds)["frames"])
    pp = generate_seeds(tiny_lyft_pp, tmp_path_factory.mktemp("seeds") / "modest-pp", variant="modest-pp",
                        workers=1, progress=False, frames=frames)
    return frames, tiny_lyft_seeds, pp


def test_modest_precision_clearly_above_modest_pp(both_variants, tiny_lyft_pp):
    frames, modest, pp = both_variants
    assert len(frames) >= 10
    result = evaluate({"modest": modest, "modest-pp": pp}, data=tiny_lyft_pp, split="train", frames=frames)
    q = {name: m["label_quality_bev"]["0.25"]["0-80"] for name, m in result["methods"].items()}
    assert q["modest"]["n_pred"] >= 30 and q["modest-pp"]["n_pred"] >= 30, q
    assert q["modest"]["precision"] > q["modest-pp"]["precision"] + 15, q
    # and not by finding nothing: MODEST recalls most of what MODEST-PP does (on Lyft the
    # paper has 35.7 vs 38.6: MODEST-PP also finds the persistent parked cars)
    assert q["modest"]["recall"] >= 0.7 * q["modest-pp"]["recall"], q


def test_seed_files_are_the_frames_seeds(both_variants, tiny_lyft_pp):
    frames, modest, _ = both_variants
    ds = Dataset(tiny_lyft_pp)
    man = read_seeds_manifest(modest)
    assert man["complete"] and man["variant"] == "modest"
    # every train frame is either written or skipped with a reason
    assert set(man["frames"]) | set(man["skipped"]) == set(ds.split("train"))
    assert all(reason for reason in man["skipped"].values())
    fid = max(man["frames"], key=man["frames"].get)
    calib = ds.calib(fid)
    boxes, info = seeds_for_frame(ds.points(fid), load_pp_score(tiny_lyft_pp, fid), calib, ds.image_size(fid),
                                  SeedParams.from_dict(man["params"]))
    labels = read_labels(modest / f"{fid}.txt")
    assert len(labels) == len(boxes) == man["frames"][fid] > 0
    np.testing.assert_allclose(labels_to_lidar(labels, calib)[:, :6], boxes[:, :6], atol=1e-9)
    # the synthetic road is flat below the sensor (Lyft roof mount, 1.83 m)
    assert 1.6 < info["plane"][3] < 2.1, info["plane"]


def test_fast_equals_reference_on_a_synthetic_frame(tiny_lyft_pp, tiny_lyft_seeds):
    ds = Dataset(tiny_lyft_pp)
    man = read_seeds_manifest(tiny_lyft_seeds)
    fid = sorted(man["frames"])[0]
    pts, tau = ds.points(fid), load_pp_score(tiny_lyft_pp, fid)
    for variant in ("modest", "modest-pp"):
        p = SeedParams.for_variant(variant)
        fast, info_f = seeds_for_frame(pts, tau, ds.calib(fid), ds.image_size(fid), p)
        ref, info_r = seeds_for_frame(pts, tau, ds.calib(fid), ds.image_size(fid), p, fast=False)
        assert info_f == info_r, f"{variant} frame {fid}"
        np.testing.assert_allclose(fast, ref, rtol=0, atol=1e-5, err_msg=f"{variant} frame {fid}")


def test_cli_frames_of_seeds_the_same_frames(both_variants, tiny_lyft_pp, tmp_path):
    from click.testing import CliRunner

    from modest_bench.cli import cli

    frames, modest, pp = both_variants
    out = tmp_path / "pp"
    r = CliRunner().invoke(cli, ["seeds", "--data", str(tiny_lyft_pp), "--out", str(out), "--variant",
                                 "modest-pp", "--frames-of", str(modest), "--workers", "1"])
    assert r.exit_code == 0, r.output
    assert sorted(p.stem for p in out.glob("*.txt")) == frames
    for fid in frames:  # the same labels as the library call with frames=
        assert (out / f"{fid}.txt").read_bytes() == (pp / f"{fid}.txt").read_bytes()
    r = CliRunner().invoke(cli, ["seeds", "--data", str(tiny_lyft_pp), "--out", str(tmp_path / "x"),
                                 "--variant", "modest-pp", "--frames-of", str(tmp_path)])
    assert r.exit_code == 2 and "manifest.json" in r.output
