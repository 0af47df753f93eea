"""``modest-bench eval``: the benchmark."""

from __future__ import annotations

from pathlib import Path

import click

from .options import data_option


def gt_options(f):
    """--data/--split or --gt/--frames, shared by ``eval`` and ``validate``."""
    f = click.option("--frames", "frames", type=click.Path(exists=True, dir_okay=False), default=None,
                     help="File of frame ids (one a line) to evaluate; default: the split, or "
                          "every ID.txt of --gt.")(f)
    f = click.option("--gt", "gt_dir", type=click.Path(exists=True, file_okay=False), default=None,
                     help="A folder of KITTI GT label files (instead of --data).")(f)
    f = click.option("--split", type=click.Choice(["train", "test", "val"]), default="test",
                     show_default=True, help="Split of DATA.")(f)
    return data_option(required=False)(f)


def check_gt_choice(data, gt_dir, frames, split_given: bool):
    if (data is None) == (gt_dir is None):
        raise click.UsageError("give exactly one of --data DATA and --gt GT_DIR")
    if gt_dir is not None and split_given:
        raise click.UsageError("--split applies to --data, not to --gt")


@click.command("eval")
@click.argument("preds", nargs=-1, required=True, type=click.Path(exists=True))
@gt_options
@click.option("--gt-labels", type=click.Choice(["label_2", "label_full"]), default="label_2",
              show_default=True, help="Which GT of DATA: front-camera objects or every object.")
@click.option("--json", "json_out", type=click.Path(dir_okay=False), default=None,
              help="Write the full result (summary, curves, protocol) here.")
@click.option("--name", "names", multiple=True,
              help="Method name of each PRED, in order (default: the folder/file name).")
@click.option("--protocol", "preset", type=click.Choice(["modest-lyft", "modest-nuscenes", "kitti"]),
              default=None, help="Protocol preset (default: the one DATA/meta.json records, "
                                 "else modest-lyft).")
@click.option("--iou", "ious", type=float, multiple=True,
              help="IoU threshold (repeat for several); default the preset's 0.25 and 0.5.")
@click.option("--range-mode", type=click.Choice(["hard", "soft"]), default=None,
              help="hard: drop boxes outside a range (the paper); soft: ignore them.")
@click.option("--latex", is_flag=True, help="Also print the tables as LaTeX.")
@click.option("--plots", "plots_dir", type=click.Path(file_okay=False), default=None,
              help="Write PR-curve PNGs to this folder.")
@click.option("--strict", is_flag=True, help="Reject scores outside [0, 1].")
@click.pass_context
def eval_cmd(ctx, preds, data, split, gt_dir, frames, gt_labels, json_out, names, preset, ious,
             range_mode, latex, plots_dir, strict):
    """Score prediction folders (one ID.txt a frame) or OpenPCDet result.pkl files
    against ground truth; print the paper-style table. Predictions are validated first."""
    from ..dataset import Dataset
    from ..evaluation import evaluate, get_protocol, latex_table, markdown_table
    from ..io_utils import write_json

    check_gt_choice(data, gt_dir, frames, ctx.get_parameter_source("split").name != "DEFAULT")
    if names and len(names) != len(preds):
        raise click.BadParameter(f"got {len(names)} names for {len(preds)} predictions", param_hint="--name")
    labels = list(names) if names else [_default_name(p) for p in preds]
    if len(set(labels)) != len(labels):
        raise click.BadParameter(f"method names must be distinct, got {labels}; use --name",
                                 param_hint="--name")
    if preset is None:
        preset = Dataset(data).protocol if data is not None else "modest-lyft"
    proto = get_protocol(preset, iou=tuple(ious) or None, range_mode=range_mode)
    if data is not None and frames is None:
        split, frames = _manifest_frames(preds, split, ctx.get_parameter_source("split").name != "DEFAULT", data)
    result = evaluate(dict(zip(labels, preds)), data=data, split=split, gt_dir=gt_dir, frames=frames,
                      protocol=proto, gt_labels=gt_labels, strict=strict)
    c = result["counts"]
    click.echo(f"{c['frames']} frames, {c['gt']} GT boxes, {c['pred']} predictions "
               f"(protocol {proto.name}, {proto.range_mode} ranges)\n")
    kinds = ("ap", "label_quality", "max_recall", "class_recall")
    click.echo(markdown_table(result, interp="r40", kinds=kinds))
    if latex:
        click.echo(latex_table(result, interp="r40", kinds=kinds))
    if json_out:
        write_json(json_out, result)
        click.echo(f"wrote {json_out}")
    if plots_dir:
        from ..evaluation.plots import plot_pr_curves

        for p in plot_pr_curves(result, plots_dir):
            click.echo(f"wrote {p}")


def _manifest_frames(preds, split, split_given, data):
    """Label sets with a manifest.json (seeds, pseudo-labels) are scored on the frames
    they list (every set's, when several), in the manifest's split unless --split says
    otherwise. Returns (split, frames or None)."""
    from ..dataset import Dataset
    from ..evaluation.loading import manifest_frames

    listed = [(p, m) for p in preds if (m := manifest_frames(p)) is not None]
    if not listed:
        return split, None
    splits = {m[1] for _, m in listed if m[1]}
    if not split_given and len(splits) == 1:
        split = splits.pop()
    keep = set.intersection(*(set(m[0]) for _, m in listed))
    in_split = Dataset(data).split(split)
    outside = sorted(keep - set(in_split))
    if outside:
        where = next(p for p, m in listed if outside[0] in m[0])
        raise click.UsageError(f"{Path(where) / 'manifest.json'} lists frame {outside[0]}, which is not "
                               f"in split '{split}' of {data} (pass --split or --frames)")
    frames = [f for f in in_split if f in keep]
    names = ", ".join(str(Path(p) / "manifest.json") for p, _ in listed)
    click.echo(f"scoring the {len(frames)} frames of split '{split}' listed in {names}", err=True)
    return split, frames


def _default_name(p) -> str:
    path = Path(p).resolve()
    # an OpenPCDet result.pkl is named after its folder (e.g. .../eval/epoch_80/result.pkl)
    return path.parent.name if path.is_file() and path.name == "result.pkl" else path.stem if path.is_file() else path.name
