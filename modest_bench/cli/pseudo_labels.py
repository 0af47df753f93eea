"""``modest-bench pseudo-labels``: filter a prediction folder into self-training labels."""

from __future__ import annotations

import click

from ..converters.fov import VIEW_RULES

from .options import data_option, executor_options, split_option


@click.command("pseudo-labels")
@data_option()
@click.option("--pred", "pred_dir", type=click.Path(exists=True, file_okay=False), required=True,
              help="Prediction folder: one ID.txt (KITTI, camera frame) a frame of SPLIT.")
@click.option("--out", "out_dir", type=click.Path(file_okay=False), required=True,
              help="Folder to write the pseudo-labels to (must not exist unless --overwrite).")
@split_option("train")
@click.option("--no-pp-filter", "no_pp", is_flag=True,
              help="Skip the PP-percentile filter (MODEST-PP); empty boxes and NMS still apply.")
@click.option("--percentile", type=click.FloatRange(0, 100), default=20.0, show_default=True,
              help="Percentile (alpha) of the PP scores of a box's points.")
@click.option("--gamma", type=float, default=0.7, show_default=True,
              help="Drop a box whose percentile PP score is above this.")
@click.option("--nms-iou", type=click.FloatRange(0, 1), default=0.1, show_default=True,
              help="BEV NMS IoU threshold.")
@click.option("--min-score", type=float, default=0.0, show_default=True,
              help="Drop predictions scoring below this first.")
@click.option("--min-score-small", type=float, default=None,
              help="The floor for footprints under 1.5 m^2 (people, bicycles) instead of --min-score.")
@click.option("--min-height-small", type=click.FloatRange(min=0), default=None,
              help="Drop boxes with a footprint under 1.5 m^2 lower than this (m): a height prior the "
                   "paper does not use, against the bins, cones and parked bicycles the PP score keeps.")
@click.option("--length-prior", is_flag=True,
              help="Give the far (>= 30 m) car-wide (>= 1.5 m) boxes shorter than the near ones' median "
                   "length that length, their nearer end kept: a prior the paper does not use, against "
                   "the short boxes of far cars, which show the LiDAR their near face only.")
@click.option("--quota-from", "quota_from", type=click.Path(exists=True, file_okay=False), default=None,
              help="A label folder (e.g. the seeds): each camera-depth band (0-30, 30-50, 50-80, 80+ m) "
                   "and footprint group keeps at least as many boxes as it holds there, the score floor "
                   "falling as far as --quota-min-score.")
@click.option("--quota-min-score", type=float, default=0.1, show_default=True,
              help="The lowest floor --quota-from may bring a cell to.")
@click.option("--no-fov-filter", "no_fov", is_flag=True,
              help="Keep boxes outside the camera view too (the authors keep only those whose "
                   "centre projects into the image).")
@click.option("--fov-rule", type=click.Choice(VIEW_RULES),
              default="centre", show_default=True,
              help="Which boxes are in the camera view: the box centre projects into the image (the "
                   "authors'), or the rule the data's label_2 kept its objects by (label_2, from "
                   "meta.json), which keeps the objects at the image's edge the test set holds.")
@executor_options
@click.option("--overwrite", is_flag=True, help="Replace OUT if it exists.")
def pseudo_labels(data, pred_dir, out_dir, split, no_pp, percentile, gamma, nms_iou, min_score, min_score_small,
                  min_height_small, length_prior, quota_from, quota_min_score, no_fov, fov_rule, workers, executor, ray_address, overwrite):
    """Drop predicted boxes that hold no point or (MODEST) whose points are mostly
    persistent (PP percentile > gamma), then BEV NMS, then boxes outside the camera view; write Dynamic labels, one file a
    frame of SPLIT."""
    from ..reference.pseudo_labels import label_quota, quota_band_names, run_pseudo_label_filter

    quota = None if quota_from is None else label_quota(quota_from)
    rep = run_pseudo_label_filter(data, pred_dir, out_dir, split=split, use_pp=not no_pp,
                                  percentile=percentile, gamma=gamma, nms_iou=nms_iou,
                                  min_score=min_score, min_score_small=min_score_small, workers=workers,
                                  executor=executor,
                                  ray_address=ray_address, overwrite=overwrite, fov=not no_fov,
                                  quota=quota, quota_min_score=quota_min_score, min_height_small=min_height_small,
                                  length_prior=length_prior, fov_rule=fov_rule)
    t = rep["totals"]
    pp_part = "empty" if no_pp else "empty or persistent"
    click.echo(f"pseudo-labels: {rep['frames']} frames, {t['boxes']} boxes -> {t['kept']} kept "
               f"({t['low_score']} below min score, "
               + (f"{t['short_small']} small and low, " if min_height_small is not None else "")
               + f"{t['empty_or_pp']} {pp_part}, {t['nms']} by NMS, {t['fov']} outside the camera view) "
               f"-> {rep['out']}")
    if rep["cell_floors"] is not None:
        click.echo("quota floors (large / small footprint): " + ", ".join(
            f"{band} m {rep['cell_floors'][2 * i]:.3f} / {rep['cell_floors'][2 * i + 1]:.3f}"
            for i, band in enumerate(quota_band_names())))
    if rep["length_prior"] is not None:
        lp = rep["length_prior"]
        click.echo("length prior: " + (f"{lp['lengthened']} far boxes lengthened to {lp['length']:.2f} m"
                                       if lp["length"] is not None else "no near car-wide box, nothing lengthened"))
    if rep["without_pp"]:
        click.echo(f"note: {len(rep['without_pp'])} frames had no PP score (no traversals); "
                   f"PP filter not applied there", err=True)
