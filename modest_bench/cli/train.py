"""``modest-bench train``: fit one detector (built-in or plug-in) on a label folder."""

from __future__ import annotations

import functools
import json

import click

from .options import data_option, seed_option, split_option


def parse_detector_options(pairs) -> dict:
    """``KEY=VALUE`` strings -> dict; VALUE is JSON when it parses (numbers, true/false,
    lists), else the plain string."""
    out = {}
    for raw in pairs:
        key, sep, value = raw.partition("=")
        key = key.strip().replace("-", "_")
        if not sep or not key.isidentifier():
            raise click.BadParameter(f"expected KEY=VALUE, got {raw!r}", param_hint="--detector-option")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def detector_options(f):
    """--detector NAME, repeatable -o/--detector-option KEY=VALUE and --openpcdet-root; the
    command receives ``detector`` and ``options`` (a dict of detector keyword options)."""

    @functools.wraps(f)
    def wrapper(*args, detector="bev", options=(), openpcdet_root=None, **kw):
        opts = parse_detector_options(options)
        if openpcdet_root is not None:
            if detector != "openpcdet":
                raise click.BadParameter("only applies to --detector openpcdet", param_hint="--openpcdet-root")
            opts["openpcdet_root"] = openpcdet_root
        return f(*args, detector=detector, options=opts, **kw)

    wrapper = click.option("--openpcdet-root", type=click.Path(exists=True, file_okay=False), default=None,
                           help="OpenPCDet checkout for --detector openpcdet (or $OPENPCDET_ROOT).")(wrapper)
    wrapper = click.option("-o", "--detector-option", "options", multiple=True, metavar="KEY=VALUE",
                           help="A detector option (repeatable), e.g. -o epochs=10 -o lr=0.002; "
                                "values are JSON when they parse (quote a string: -o 'x=\"true\"').")(wrapper)
    return click.option("--detector", default="bev", show_default=True,
                        help="Detector name: bev, openpcdet, command, or a plug-in of the entry-point "
                             "group modest_bench.detectors.")(wrapper)


@click.command("train")
@data_option()
@click.option("--labels", "labels", type=click.Path(exists=True, file_okay=False), required=True,
              help="Training labels: one KITTI ID.txt per frame of the split (seeds, pseudo-labels, GT).")
@detector_options
@click.option("--work", "work", type=click.Path(file_okay=False), required=True,
              help="Folder for the checkpoint and training log.")
@split_option("train")
@seed_option
def train(data, labels, detector, options, work, split, seed):
    """Train a detector; prints the checkpoint path."""
    from ..detectors.base import get_detector

    det = get_detector(detector, **options)
    ckpt = det.train(data, split, labels, work, seed)
    click.echo(str(ckpt))
