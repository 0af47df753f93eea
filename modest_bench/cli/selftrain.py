"""``modest-bench selftrain``: R0 on seeds (or GT), then K rounds of pseudo-label
self-training; resumable per round."""

from __future__ import annotations

import click

from ..converters.fov import VIEW_RULES

from .options import data_option, executor_options, seed_option
from .train import detector_options


@click.command("selftrain")
@data_option()
@click.option("--seeds", type=click.Path(exists=True, file_okay=False), default=None,
              help="R0 labels (modest-bench seeds). Required unless --supervised.")
@detector_options
@click.option("--rounds", type=click.IntRange(min=0), default=10, show_default=True,
              help="Self-training rounds after R0.")
@click.option("--work", type=click.Path(file_okay=False), required=True,
              help="Workspace (round_XX/...); finished rounds are reused on rerun.")
@click.option("--supervised", is_flag=True, help="Train R0 on the ground truth (upper bound).")
@click.option("--no-pp-filter", "no_pp", is_flag=True, help="Pseudo-labels without the PP filter (ablation).")
@click.option("--warm-start", is_flag=True, help="Fine-tune each round from the previous checkpoint.")
@click.option("--protocol", type=click.Choice(["modest-lyft", "modest-nuscenes", "kitti"]), default=None,
              help="Evaluation protocol (default: by the dataset's source).")
@click.option("--min-score", type=click.FloatRange(0, 1), default=None,
              help="Predictions below this score do not become pseudo-labels (default: the detector's "
                   "pseudo_label_min_score; bev 0.4).")
@click.option("--min-score-small", type=click.FloatRange(0, 1), default=None,
              help="The same for footprints under 1.5 m^2, people and bicycles (default: the detector's "
                   "pseudo_label_min_score_small; bev 0.3; else --min-score).")
@click.option("--min-height-small", type=click.FloatRange(min=0), default=None,
              help="Pseudo-labels with a footprint under 1.5 m^2 lower than this (m) are dropped: a "
                   "height prior the paper does not use, against the bins, cones and parked bicycles "
                   "that the PP score keeps (default: the detector's pseudo_label_min_height_small; "
                   "bev 1.2; else none; 0 turns it off).")
@click.option("--length-prior/--no-length-prior", default=None,
              help="Far (>= 30 m) car-wide pseudo-labels shorter than the near ones' median length get "
                   "it, their nearer end kept: a prior the paper does not use (default: the detector's "
                   "pseudo_label_length_prior; bev off; absent: off).")
@click.option("--length-prior-rounds", type=click.IntRange(min=1), default=None,
              help="The length prior for rounds 1 to this one only, the later rounds' labels as "
                   "without it (implies --length-prior; default: every round).")
@click.option("--quota-round", type=click.IntRange(min=0), default=None,
              help="From the round after it, each camera-depth band (0-30, 30-50, 50-80, 80+ m) and "
                   "footprint group keeps at least as many pseudo-labels as that round's labels had "
                   "there (0: the seeds), its score floor falling as far as --quota-min-score "
                   "(default: the detector's pseudo_label_quota_round; bev 1).")
@click.option("--no-quota", is_flag=True, help="The score floors alone pick the pseudo-labels.")
@click.option("--quota-min-score", type=click.FloatRange(0, 1), default=None,
              help="The lowest floor a quota may bring a cell to (default 0.1).")
@click.option("--no-fov-filter", "no_fov", is_flag=True,
              help="Pseudo-labels keep boxes outside the camera view too (the authors keep only those "
                   "whose centre projects into the image).")
@click.option("--fov-rule", type=click.Choice(VIEW_RULES), default=None,
              help="Which boxes the pseudo-labels' camera-view filter keeps: the box centre projects "
                   "into the image (centre, the authors'), or the rule the data's label_2 kept its "
                   "objects by (label_2), which keeps the objects at the image's edge the test set "
                   "holds (default: the detector's pseudo_label_fov_rule; bev centre).")
@click.option("--train-scenes", type=click.FloatRange(0, 1, min_open=True), default=None,
              help="Self-train over this fraction of DATA's train scenes (every frame of them; 1 = all), "
                   "whatever frames the seeds cover (paper Table 8). Default: the seeded frames.")
@seed_option
@executor_options
def selftrain(data, seeds, detector, options, rounds, work, supervised, no_pp, warm_start, protocol, min_score,
              min_score_small, min_height_small, length_prior, length_prior_rounds, quota_round, no_quota,
              quota_min_score, no_fov, fov_rule, train_scenes, seed, workers, executor, ray_address):
    """Self-train a detector; prints the R0..RK table (also in WORK/summary.md)."""
    from ..selftrain import selftrain as run

    if supervised and seeds:
        raise click.UsageError("give either --seeds or --supervised, not both")
    if not supervised and not seeds:
        raise click.UsageError("--seeds is required (or --supervised to train on ground truth)")
    if no_quota and quota_round is not None:
        raise click.UsageError("give either --quota-round or --no-quota, not both")
    if length_prior_rounds is not None:
        if length_prior is False:
            raise click.UsageError("give either --length-prior-rounds or --no-length-prior, not both")
        length_prior = True
    res = run(data, work, seeds=seeds, detector=detector, rounds=rounds, supervised=supervised,
              pp_filter=not no_pp, warm_start=warm_start, seed=seed,
              detector_options=options, workers=workers, executor=executor,
              ray_address=ray_address, protocol=protocol,
              filter_options={**({} if min_score is None else {"min_score": min_score}),
                              **({} if min_score_small is None else {"min_score_small": min_score_small}),
                              **({} if min_height_small is None else {"min_height_small": min_height_small}),
                              **({} if length_prior is None else {"length_prior": length_prior}),
                              **({} if length_prior_rounds is None else {"length_prior_rounds": length_prior_rounds}),
                              **({} if quota_round is None else {"quota_round": quota_round}),
                              **({"quota_round": None} if no_quota else {}),
                              **({} if quota_min_score is None else {"quota_min_score": quota_min_score}),
                              **({"fov": False} if no_fov else {}),
                              **({} if fov_rule is None else {"fov_rule": fov_rule})} or None,
              train_scenes=train_scenes)
    done = [r["round"] for r in res["rounds"] if r["skipped"]]
    if done:
        click.echo(f"reused finished rounds: {', '.join(f'R{r}' for r in done)}", err=True)
    click.echo(res["summary"].read_text())
