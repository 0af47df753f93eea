"""Options shared by several verbs, defined once."""

from __future__ import annotations


import click

from ..executors import EXECUTORS


def workers_option(f):
    return click.option("--workers", type=click.IntRange(min=1), default=None,
                        help="Local worker processes (default: all cores).")(f)


def executor_options(f):
    """--workers, --executor, --ray-address; the command receives them as `workers`,
    `executor`, `ray_address` (pass them to executors.map_frames)."""
    f = click.option("--ray-address", default=None, metavar="ADDR",
                     help="Connect to this Ray cluster instead of starting a local one.")(f)
    f = click.option("--executor", type=click.Choice(EXECUTORS), default="local", show_default=True,
                     help="Where per-frame work runs.")(f)
    return workers_option(f)


def data_option(required=True):
    return click.option("--data", "data", type=click.Path(exists=True, file_okay=False), required=required,
                        help="A converted dataset folder (modest-bench convert).")


def split_option(default="train"):
    return click.option("--split", type=click.Choice(["train", "test", "val"]), default=default,
                        show_default=True, help="Which split of DATA.")


def seed_option(f):
    return click.option("--seed", type=int, default=0, show_default=True, help="Random seed.")(f)

