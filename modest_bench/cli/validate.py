"""``modest-bench validate``: check prediction files against the contract."""

from __future__ import annotations

import click

from .eval import check_gt_choice, gt_options


@click.command("validate")
@click.argument("preds", nargs=-1, required=True, type=click.Path(exists=True))
@gt_options
@click.option("--strict", is_flag=True, help="Also reject scores outside [0, 1].")
@click.pass_context
def validate(ctx, preds, data, split, gt_dir, frames, strict):
    """Check prediction folders (one ID.txt a frame) or OpenPCDet result.pkl files:
    every frame of the split present, no unknown or duplicate frame, every line well
    formed with finite numbers and positive sizes. Exit code 2 on the first problem."""
    from ..evaluation.loading import gt_source, load_predictions, summarize_predictions

    check_gt_choice(data, gt_dir, frames, ctx.get_parameter_source("split").name != "DEFAULT")
    _, ids = gt_source(data=data, split=split, gt_dir=gt_dir, frames=frames, need_labels=False)
    for p in preds:
        s = summarize_predictions(load_predictions(p, ids, strict=strict))
        scores = (f"scores {s['score_min']:.4g}..{s['score_max']:.4g}" if s["has_score"]
                  else "no scores (a label set)")
        click.echo(f"{p}: OK, {s['frames']} frames ({s['empty_frames']} empty), {s['boxes']} boxes, {scores}")
