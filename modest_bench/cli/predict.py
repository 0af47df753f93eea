"""``modest-bench predict``: write a detector's predictions for one split."""

from __future__ import annotations

import click

from .options import data_option, split_option
from .train import detector_options


@click.command("predict")
@data_option()
@click.option("--checkpoint", type=click.Path(exists=True), required=True,
              help="What `modest-bench train` printed.")
@detector_options
@split_option("test")
@click.option("--out", type=click.Path(file_okay=False), required=True,
              help="Prediction folder (one ID.txt a frame, 16 fields); replaced atomically.")
def predict(data, checkpoint, detector, options, split, out):
    """Predict on a split and validate the written folder against the contract."""
    from ..dataset import Dataset
    from ..detectors.base import get_detector, validate_prediction_dir

    det = get_detector(detector, **options)
    frames = Dataset(data).split(split)
    det.predict(data, split, checkpoint, out)
    n = validate_prediction_dir(out, frames)
    click.echo(f"{out}: {len(frames)} frames, {n} boxes")
