"""`modest-bench plot`: BEV pictures and the paper's figures for any dataset / label folders."""

from __future__ import annotations

import json
from pathlib import Path

import click

from .options import data_option, split_option


@click.group()
def plot():
    """Draw BEV scenes, the PP-score histogram, or AP vs round."""


def _label_dir(ctx, param, values):
    out = {}
    for v in values:
        name, sep, path = v.partition("=")
        if not sep or not name or not Path(path).is_dir():
            raise click.BadParameter(f"expected NAME=DIR with an existing DIR, got {v!r}")
        out[name] = path
    return out


@plot.command("bev")
@data_option()
@click.option("--frame", required=True, help="Frame id, e.g. 000123.")
@click.option("--labels", multiple=True, callback=_label_dir, metavar="NAME=DIR",
              help="A label folder to draw (repeatable), e.g. seeds=LABELS.")
@click.option("--gt", type=click.Choice(["label_2", "label_full", "none"]), default="label_2", show_default=True)
@click.option("--no-pp", is_flag=True, help="Do not colour points by PP score.")
@click.option("--out", type=click.Path(dir_okay=False), required=True)
def bev(data, frame, labels, gt, no_pp, out):
    """Points (coloured by PP score when computed) with GT and label boxes."""
    from ..plots import plot_bev

    drawn = plot_bev(data, frame, out, label_dirs=labels, gt=None if gt == "none" else gt, pp=not no_pp)
    click.echo(f"{out}: " + ", ".join(f"{k} {v} boxes" for k, v in drawn.items()))


@plot.command("pp-hist")
@data_option()
@split_option("train")
@click.option("--gt", type=click.Choice(["label_2", "label_full"]), default="label_full", show_default=True)
@click.option("--out", type=click.Path(dir_okay=False), required=True)
def pp_hist(data, split, gt, out):
    """PP-score histogram of mobile-object points vs background (paper Fig. 4)."""
    from ..dataset import Dataset
    from ..plots import plot_pp_histogram

    stats = plot_pp_histogram(Dataset(data), Dataset(data).split(split), out, gt=gt)
    click.echo(json.dumps(stats))


@plot.command("rounds")
@click.option("--work", "works", multiple=True, required=True, type=click.Path(exists=True, file_okay=False),
              help="A selftrain workspace (repeatable).")
@click.option("--out", type=click.Path(dir_okay=False), required=True)
def rounds(works, out):
    """AP_BEV @ 0.25 (0-80 m) against round for one or more selftrain workspaces (Fig. 6)."""
    from ..plots import plot_ap_vs_round
    from ..report import round_curve

    curves = {Path(w).name: round_curve(Path(w)) for w in works}
    plot_ap_vs_round(curves, out)
    click.echo(json.dumps(curves))
