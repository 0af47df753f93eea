"""``modest-bench pp-score``: the PP score of every frame of a split, cached in DATA/pp_score."""

from __future__ import annotations

import click

from .options import data_option, executor_options, split_option


@click.command("pp-score")
@data_option()
@split_option("train")
@click.option("--radius", type=click.FloatRange(min=0, min_open=True), default=0.3, show_default=True,
              help="Neighbourhood radius r in metres.")
@executor_options
@click.option("--overwrite", is_flag=True, help="Recompute every frame even when the cache matches.")
@click.option("--reference", is_flag=True, help="Use the cKDTree reference instead of the fast path.")
@click.option("--max-traversals", type=click.IntRange(min=2), default=None,
              help="Use only the first N traversals of each frame (paper Fig. 6; default: all).")
@click.option("--keep-ego", is_flag=True,
              help="nuScenes: keep the ego vehicle's own points in the traversal scans (the authors "
                   "drop x in [-1.15, 1.75), |y| < 0.65).")
def pp_score(data, split, radius, workers, executor, ray_address, overwrite, reference, max_traversals, keep_ego):
    """Compute the persistence-prior score of every point of every frame of SPLIT from
    its repeated traversals (traversals.jsonl); write DATA/pp_score/ID.npy and a
    manifest. Reruns skip finished frames; a changed parameter recomputes all."""
    from ..reference.pp_score import compute_pp_scores, read_last_run

    out = compute_pp_scores(data, split=split, radius=radius, workers=workers, executor=executor,
                            ray_address=ray_address, overwrite=overwrite, fast=not reference,
                            max_traversals=max_traversals, ego_box=None if keep_ego else "auto")
    run = read_last_run(data)
    click.echo(f"pp-score: {run['computed']} frames computed, {run['reused']} reused, "
               f"{run['skipped']} skipped (see {out / 'manifest.json'}) -> {out}")
