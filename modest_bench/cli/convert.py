"""``modest-bench convert lyft|nuscenes``: raw logs -> geographically split KITTI format."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import click

from .options import executor_options


class CutoffType(click.ParamType):
    name = "METRES|auto"

    def convert(self, value, param, ctx):
        if isinstance(value, float) or value == "auto":
            return value
        try:
            v = float(value)
        except ValueError:
            self.fail(f"{value!r} is neither a number nor 'auto'", param, ctx)
        if v != v or v in (float("inf"), float("-inf")):
            self.fail(f"{value!r} is not finite", param, ctx)
        return v


def _common(default_axis, default_cutoff, default_window, default_rule, default_test):
    def deco(f):
        opts = [
            click.option("--raw", type=click.Path(exists=True, file_okay=False, path_type=Path),
                         required=True, help="The raw dataset root."),
            click.option("--out", type=click.Path(path_type=Path), required=True,
                         help="The converted dataset folder to write (DATA)."),
            click.option("--axis", type=click.Choice(["x", "y"]), default=default_axis, show_default=True,
                         help="World axis of the geographic split."),
            click.option("--cutoff", type=CutoffType(), default=default_cutoff, show_default=True,
                         help="Split line in metres on AXIS (below: train, at or above: test), or 'auto'."),
            click.option("--test-share", type=click.FloatRange(0, 1, min_open=True, max_open=True),
                         default=None, help="With --cutoff auto: the share of frames to put in test."),
            click.option("--window", type=(float, float), default=default_window, show_default=True,
                         metavar="LO HI", help="Aggregation window along the road, metres."),
            click.option("--step", type=click.FloatRange(0, min_open=True), default=2.0, show_default=True,
                         help="One traversal scan every STEP metres of the window."),
            click.option("--match-radius", type=click.FloatRange(0, min_open=True), default=3.0,
                         show_default=True, help="Max BEV distance of another traversal's nearest pose, metres."),
            click.option("--min-traversals", type=click.IntRange(min=1), default=2, show_default=True,
                         help="Index a train frame only with at least this many other traversals."),
            click.option("--label-2-rule", type=click.Choice(["corners-all", "corners-front", "centre"]),
                         default=default_rule, show_default=True,
                         help="Which GT boxes label_2 keeps: the authors' 2D-box overlap test on the 8 "
                              "projected corners (corners-all: Lyft's, corners-front: nuScenes'), or "
                              "'centre' (the box centre projects into the image)."),
            click.option("--test-frames", type=click.Choice(["all", "traversals"]), default=default_test,
                         show_default=True, help="'traversals': the test set keeps only keyframes with "
                         "at least MIN_TRAVERSALS traversals (the authors' nuScenes test set)."),
            click.option("--train-frames", type=click.Choice(["traversals", "all"]), default="traversals",
                         show_default=True, help="'traversals': the train set keeps only keyframes with "
                         "at least MIN_TRAVERSALS traversals (the authors' train sets); 'all': every "
                         "train keyframe."),
            click.option("--planes/--no-planes", default=False, show_default=True,
                         help="Also write RANSAC ground planes (planes/ID.txt)."),
            click.option("--overwrite", is_flag=True, help="Rebuild OUT from scratch (needed when it holds a conversion with other "
                         "parameters; without it a rerun resumes)."),
            click.option("--quiet", is_flag=True, help="No progress bar."),
        ]
        for o in reversed(opts):
            f = o(f)
        return executor_options(f)
    return deco


def _check_split(cutoff, test_share):
    if cutoff == "auto" and test_share is None:
        raise click.UsageError("--cutoff auto needs --test-share (e.g. 0.3)")
    if cutoff != "auto" and test_share is not None:
        raise click.UsageError("--test-share only applies with --cutoff auto")


def _run(fn, raw, out, quiet, **kw):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        data = fn(raw, out, progress=not quiet, **kw)
    for w in caught:
        click.echo(f"Warning: {w.message}", err=True)
    meta = json.loads((data / "meta.json").read_text())
    c = meta["counts"]
    click.echo(f"{data}: {c['frames']['train']} train / {c['frames']['test']} test frames "
               f"({c['sequences']['train']} / {c['sequences']['test']} sequences, "
               f"{c['sequences']['dropped']} straddling dropped), cutoff {meta['split']['axis']} = "
               f"{meta['split']['cutoff']:g} m, {c['traversal_frames']} train frames with traversals"
               + "".join(f", {c['frames'][f'{s}_without_traversals']} {s} keyframes without traversals "
                         f"left out of ImageSets/{s}.txt" for s in ("train", "test")
                         if c["frames"].get(f"{s}_without_traversals"))
               + (f", {c['frames']['sweeps']} sweeps" if c["frames"]["sweeps"] else ""))


@click.group()
def convert():
    """Re-split a raw dataset geographically, export KITTI format, index traversals
    (or import a KITTI object folder as it is)."""


@convert.command("lyft")
@_common("y", 1700.0, (0.0, 70.0), "corners-all", "all")
@click.option("--json-path", type=click.Path(path_type=Path), default=None,
              help="Folder of the 13 JSON tables (default: the one folder of RAW holding them).")
@click.option("--sample-tokens", type=click.Path(exists=True, dir_okay=False, path_type=Path), default=None,
              help="Convert only the samples listed in this file, one token a line (the paper's set: "
                   "the authors' lyft_2019_train_sample_tokens.txt).")
def lyft(raw, out, json_path, sample_tokens, axis, cutoff, test_share, window, step, match_radius,
         min_traversals, label_2_rule, test_frames, train_frames, planes, overwrite, quiet, workers, executor,
         ray_address):
    """Lyft Level 5 (LIDAR_TOP keyframes, CAM_FRONT)."""
    from ..converters.lyft import convert_lyft

    _check_split(cutoff, test_share)
    _run(convert_lyft, raw, out, quiet, json_path=json_path, sample_tokens=sample_tokens, axis=axis,
         cutoff=cutoff, test_share=test_share, window=window, step=step, match_radius=match_radius,
         min_traversals=min_traversals, label_2_rule=label_2_rule, test_frames=test_frames,
         train_frames=train_frames, planes=planes,
         workers=workers, executor=executor, ray_address=ray_address, overwrite=overwrite)


@convert.command("nuscenes")
@_common("x", 1500.0, (0.0, 30.0), "corners-front", "traversals")
@click.option("--version", "version", default=None, metavar="V",
              help="Table folder, e.g. v1.0-trainval (default: the one v1.0-* folder of RAW).")
@click.option("--location", default="boston-seaport", show_default=True,
              help="Keep the scenes of this log location ('all': every location).")
@click.option("--sweeps/--no-sweeps", default=True, show_default=True,
              help="Also export the non-key sweeps for traversal aggregation.")
def nuscenes(raw, out, version, location, sweeps, axis, cutoff, test_share, window, step,
             match_radius, min_traversals, label_2_rule, test_frames, train_frames, planes, overwrite, quiet,
             workers, executor, ray_address):
    """nuScenes (LIDAR_TOP keyframes and sweeps, CAM_FRONT)."""
    from ..converters.nuscenes import convert_nuscenes

    _check_split(cutoff, test_share)
    _run(convert_nuscenes, raw, out, quiet, version=version,
         location=None if location == "all" else location, sweeps=sweeps, axis=axis,
         cutoff=cutoff, test_share=test_share, window=window, step=step,
         match_radius=match_radius, min_traversals=min_traversals, label_2_rule=label_2_rule,
         test_frames=test_frames, train_frames=train_frames, planes=planes, workers=workers,
         executor=executor, ray_address=ray_address,
         overwrite=overwrite)


@convert.command("kitti")
@click.option("--raw", type=click.Path(exists=True, file_okay=False, path_type=Path), required=True,
              help="The KITTI object root (training/velodyne, calib, label_2, image_2; optional ImageSets/).")
@click.option("--out", type=click.Path(path_type=Path), required=True, help="The dataset folder to write (DATA).")
@click.option("--train-list", type=click.Path(exists=True, dir_okay=False, path_type=Path), default=None,
              help="Frame ids of the train split (default RAW/ImageSets/train.txt when val.txt exists).")
@click.option("--test-list", type=click.Path(exists=True, dir_okay=False, path_type=Path), default=None,
              help="Frame ids of the test split (default RAW/ImageSets/val.txt; without lists every "
                   "labelled frame is test).")
@click.option("--overwrite", is_flag=True, help="Rebuild OUT from scratch.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
@executor_options
def kitti(raw, out, train_list, test_list, overwrite, quiet, workers, executor, ray_address):
    """KITTI object detection, as it is (Table 3: test a Lyft/nuScenes detector on KITTI,
    or train on KITTI's labels)."""
    from ..converters.kitti_object import convert_kitti

    data = convert_kitti(raw, out, train_list=train_list, test_list=test_list, workers=workers,
                         executor=executor, ray_address=ray_address, overwrite=overwrite,
                         progress=not quiet)
    c = json.loads((data / "meta.json").read_text())["counts"]
    click.echo(f"{data}: {c['frames']['train']} train / {c['frames']['test']} test KITTI frames, "
               f"{sum(c['gt']['label_2'].values())} GT boxes")
