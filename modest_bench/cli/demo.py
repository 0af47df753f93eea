"""`modest-bench demo`: the main job on the embedded synthetic world."""

from __future__ import annotations

import time

import click

from .options import executor_options


@click.command()
@click.option("--preset", type=click.Choice(["tiny", "demo", "bench"]), default="demo", show_default=True,
              help="Size of the synthetic world.")
@click.option("--format", "fmt", type=click.Choice(["lyft", "nuscenes"]), default="lyft", show_default=True,
              help="Raw format the world is written in (and converted from).")
@click.option("--rounds", type=click.IntRange(min=0), default=3, show_default=True,
              help="Self-training rounds after R0 (the paper uses 10).")
@click.option("--out", type=click.Path(file_okay=False), default="modest-demo", show_default=True,
              help="Working folder; rerunning continues where a killed run stopped.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--epochs", type=click.IntRange(min=1), default=None,
              help="Override the bev detector's epochs per training run.")
@executor_options
def demo(preset, fmt, rounds, out, seed, epochs, workers, executor, ray_address):
    """Synth -> convert -> pp-score -> seeds -> self-train (MODEST, MODEST-PP) ->
    supervised -> eval -> OUT/report.md with the paper's tables and figures."""
    from ..demo import DemoConfig, run_demo

    cfg = DemoConfig(preset=preset, fmt=fmt, rounds=rounds, seed=seed, workers=workers, executor=executor,
                     ray_address=ray_address, detector_options={"epochs": epochs} if epochs else {})
    t0 = time.perf_counter()
    report = run_demo(out, cfg, log=lambda s: click.echo(f"[{time.perf_counter() - t0:6.0f}s] {s}", err=True))
    click.echo(report.read_text())
    click.echo(f"Report written to {report} ({time.perf_counter() - t0:.0f} s).", err=True)
