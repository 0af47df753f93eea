"""`modest-bench convert` as a user runs it: resume after a kill, bad input, real-data quirks."""

from __future__ import annotations

import json
import os
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from modest_bench.converters.lyft import convert_lyft
from modest_bench.errors import ModestBenchError
from modest_bench.kitti import read_velodyne


def _invoke(runner, args):
    # main() turns ModestBenchError into "Error: ..." + exit 2, as the console script does
    import click

    @click.command(context_settings={"ignore_unknown_options": True, "allow_extra_args": True})
    def entry():
        from modest_bench.cli import main

        main(list(args))

    return runner.invoke(entry, [])


def snapshot(root: Path) -> dict:
    return {str(p.relative_to(root)): p.stat().st_mtime_ns for p in root.rglob("*") if p.is_file()}


def test_resume_after_kill_redoes_only_missing_frames(tiny_lyft_raw, tiny_lyft_data, tmp_path):
    data = tmp_path / "data"
    shutil.copytree(tiny_lyft_data, data, copy_function=shutil.copy2)
    for name in ("meta.json", "traversals.jsonl"):  # a killed run never got to these
        (data / name).unlink()
    ids = sorted(p.stem for p in (data / "training" / "velodyne").glob("*.bin"))
    gone = [ids[3], ids[40], ids[-1]]
    (data / "training" / "velodyne" / f"{gone[0]}.bin").unlink()
    (data / "training" / "label_2" / f"{gone[1]}.txt").unlink()
    (data / "training" / "image_2" / f"{gone[2]}.png").unlink()
    stray = data / "training" / "velodyne" / f".{ids[5]}.bin.abc123.tmp"
    stray.write_bytes(b"\0" * 100)  # a half-written scan of a killed worker
    before = snapshot(data)
    meta_before = (tiny_lyft_data / "meta.json").read_bytes()
    convert_lyft(tiny_lyft_raw, data, workers=1, progress=False)
    after = snapshot(data)
    assert not stray.exists()
    redone = {k for k in after if k in before and after[k] != before[k]}
    per_frame = {k for k in redone if k.startswith("training/")}
    assert {Path(k).stem for k in per_frame} <= set(gone), sorted(per_frame)[:5]
    last_run = json.loads((data / ".convert_last_run.json").read_text())
    assert last_run["resumed_frames"] == len(ids) - len(gone)
    # downstream caches hash meta.json: a resumed conversion must write the same bytes
    assert (data / "meta.json").read_bytes() == meta_before
    for kind, fid, ext in (("velodyne", gone[0], ".bin"), ("label_2", gone[1], ".txt"),
                           ("image_2", gone[2], ".png")):
        assert (data / "training" / kind / f"{fid}{ext}").read_bytes() == \
            (tiny_lyft_data / "training" / kind / f"{fid}{ext}").read_bytes()
    for name in ("traversals.jsonl", "frames.jsonl", "ImageSets/train.txt"):
        assert (data / name).read_text() == (tiny_lyft_data / name).read_text()


def test_cli_auto_cutoff_and_refusal_to_mix_conversions(tiny_lyft_raw, tiny_lyft_data, tmp_path):
    out = tmp_path / "auto"
    r = _invoke(CliRunner(), ["convert", "lyft", "--raw", str(tiny_lyft_raw), "--out", str(out),
                              "--cutoff", "auto", "--test-share", "0.5", "--workers", "1", "--quiet"])
    assert r.exit_code == 0, r.output
    assert "train" in r.output and "test frames" in r.output
    meta = json.loads((out / "meta.json").read_text())
    assert meta["split"]["cutoff_mode"] == "auto" and meta["split"]["test_share"] == 0.5
    # deterministic: the same frames and labels as the fixture's fixed-cutoff conversion
    for kind in ("label_2", "label_full", "calib", "pose"):
        for p in sorted((tiny_lyft_data / "training" / kind).glob("*.txt"))[::37]:
            assert (out / "training" / kind / p.name).read_bytes() == p.read_bytes(), p
    # the same folder with other parameters: refused, nothing touched
    before = snapshot(out)
    r = _invoke(CliRunner(), ["convert", "lyft", "--raw", str(tiny_lyft_raw), "--out", str(out),
                              "--step", "3", "--quiet"])
    assert r.exit_code == 2 and "--overwrite" in r.output and len(r.output.strip().splitlines()) == 1
    assert snapshot(out) == before


def test_nuscenes_overwrite_without_sweeps(tiny_nuscenes_raw, tmp_path):
    out = tmp_path / "nu"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    args = ["convert", "nuscenes", "--raw", str(tiny_nuscenes_raw), "--out", str(out), "--no-sweeps",
            "--workers", "1", "--quiet"]
    r = _invoke(CliRunner(), args)
    assert r.exit_code == 2 and "not a converted dataset" in r.output
    assert (out / "notes.txt").read_text() == "mine"
    out2 = tmp_path / "nu2"
    assert _invoke(CliRunner(), args[:5] + [str(out2)] + args[6:]).exit_code == 0
    meta = json.loads((out2 / "meta.json").read_text())
    assert meta["counts"]["frames"]["sweeps"] == 0 and meta["sweeps"] is False
    r = _invoke(CliRunner(), args[:5] + [str(out2)] + args[6:] + ["--window", "0", "20", "--overwrite",
                                                                    "--planes"])
    assert r.exit_code == 0, r.output
    meta = json.loads((out2 / "meta.json").read_text())
    assert meta["window"] == [0.0, 20.0] and meta["counts"]["planes"] == meta["counts"]["frames"]["total"]
    # the planes are the road of each scan, in OpenPCDet's camera convention (normal up = -y)
    from modest_bench.dataset import Dataset

    data = Dataset(out2)
    for fid in data.split("train")[::16]:
        plane = data.plane(fid)
        assert plane[1] < -0.99
        rect = data.calib(fid).lidar_to_rect(data.points(fid)[:, :3])
        near = np.abs(rect @ plane[:3] + plane[3]) < 0.1
        assert near.mean() > 0.2, (fid, near.mean())


def test_missing_lidar_file_of_the_real_lyft_sample(realdata, tmp_path):
    out = tmp_path / "out"
    r = _invoke(CliRunner(), ["convert", "lyft", "--raw", str(realdata / "lyft_v1.01_sample"),
                              "--out", str(out), "--workers", "1"])
    assert r.exit_code == 2
    line = r.output.strip()
    assert len(line.splitlines()) == 1 and "lidar file is missing" in line
    assert "host-a101_lidar1_1240710385903083166.bin" in line
    assert not out.exists()


def test_missing_table(realdata, tmp_path):
    raw = tmp_path / "raw"
    shutil.copytree(realdata / "lyft_v1.01_sample", raw)
    os.chmod(raw / "tables", 0o755)
    for p in raw.rglob("*"):
        os.chmod(p, 0o755 if p.is_dir() else 0o644)
    (raw / "tables" / "sample_annotation.json").unlink()
    r = _invoke(CliRunner(), ["convert", "lyft", "--raw", str(raw), "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "sample_annotation.json" in r.output and "missing" in r.output
    assert not (tmp_path / "o").exists()


def linked_raw(src: Path, dst: Path, victim_index: int) -> tuple[Path, Path]:
    """A raw Lyft folder of symlinks to ``src`` whose lidar file ``victim_index`` is a
    private copy (to damage)."""
    dst.mkdir()
    for p in src.iterdir():
        if p.name != "lidar":
            (dst / p.name).symlink_to(p)
    (dst / "lidar").mkdir()
    files = sorted((src / "lidar").iterdir())
    for p in files:
        (dst / "lidar" / p.name).symlink_to(p)
    victim = dst / "lidar" / files[victim_index].name
    victim.unlink()
    return victim, files[victim_index]


def test_truncated_lyft_file_is_cut_with_a_warning(tiny_lyft_raw, tiny_lyft_data, tmp_path):
    raw = tmp_path / "raw"
    victim, original = linked_raw(tiny_lyft_raw, raw, 10)
    victim.write_bytes(original.read_bytes()[:-7])  # 13 bytes of a 20-byte point remain
    size = victim.stat().st_size
    with pytest.warns(UserWarning, match="not a multiple of 5 float32"):
        out = convert_lyft(raw, tmp_path / "out", workers=1, progress=False)
    assert victim.stat().st_size == size  # the input is never modified
    meta = json.loads((out / "meta.json").read_text())
    (t,) = meta["truncated_lidar"]
    assert t["dropped_bytes"] == 13
    pts = read_velodyne(out / "training" / "velodyne" / f"{t['frame']}.bin")
    ref = read_velodyne(tiny_lyft_data / "training" / "velodyne" / f"{t['frame']}.bin")
    assert len(pts) == len(ref) - 1
    np.testing.assert_array_equal(pts, ref[:-1])


def test_nuscenes_version_must_be_unambiguous(tiny_nuscenes_raw, tmp_path):
    raw = tmp_path / "raw"
    raw.mkdir()
    for p in tiny_nuscenes_raw.iterdir():
        (raw / p.name).symlink_to(p)
    version = next(p.name for p in tiny_nuscenes_raw.iterdir() if p.name.startswith("v1.0-"))
    (raw / "v1.0-mini").symlink_to(tiny_nuscenes_raw / version)
    r = _invoke(CliRunner(), ["convert", "nuscenes", "--raw", str(raw), "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "pass --version" in r.output
    r = _invoke(CliRunner(), ["convert", "nuscenes", "--raw", str(raw), "--out", str(tmp_path / "o"),
                              "--version", "v1.0-test"])
    assert r.exit_code == 2 and "v1.0-test" in r.output
    r = _invoke(CliRunner(), ["convert", "nuscenes", "--raw", str(raw), "--out", str(tmp_path / "o"),
                              "--version", version, "--location", "singapore-onenorth"])
    assert r.exit_code == 2 and "singapore-onenorth" in r.output
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("extra,needle", [
    (["--cutoff", "north"], "neither a number nor 'auto'"),
    (["--cutoff", "auto"], "needs --test-share"),
    (["--test-share", "0.3"], "only applies with --cutoff auto"),
    (["--test-share", "1.5"], "--test-share"),
    (["--window", "0"], "--window"),
    (["--step", "0"], "--step"),
    (["--axis", "z"], "--axis"),
])
def test_bad_options_exit_2(tmp_path, extra, needle):
    raw = tmp_path / "raw"
    raw.mkdir()
    r = _invoke(CliRunner(), ["convert", "lyft", "--raw", str(raw), "--out", str(tmp_path / "o"), *extra])
    assert r.exit_code == 2 and needle in r.output, r.output
    assert not (tmp_path / "o").exists()


def test_library_errors_are_modest_bench_errors(tmp_path):
    with pytest.raises(ModestBenchError, match="cannot tell which folder holds the Lyft tables"):
        convert_lyft(tmp_path, tmp_path / "o")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(ModestBenchError, match="no such folder"):
            convert_lyft(tmp_path / "nope", tmp_path / "o")


def test_nan_point_names_the_frame_and_leaves_no_dataset(tiny_lyft_raw, tmp_path):
    raw = tmp_path / "raw"
    victim, original = linked_raw(tiny_lyft_raw, raw, 0)
    scan = np.fromfile(original, np.float32).reshape(-1, 5)
    scan[17, 1] = np.nan
    scan.tofile(victim)
    out = tmp_path / "out"
    r = _invoke(CliRunner(), ["convert", "lyft", "--raw", str(raw), "--out", str(out), "--workers", "1",
                              "--quiet"])
    assert r.exit_code == 2 and "point 17 has non-finite coordinates" in r.output
    assert victim.name in r.output and len(r.output.strip().splitlines()) == 1
    assert not (out / "meta.json").exists() and not list(out.rglob("*.tmp"))
