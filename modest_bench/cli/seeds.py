"""``modest-bench seeds``: seed labels of a split (MODEST or the MODEST-PP baseline)."""

from __future__ import annotations

import click

from ..converters.fov import VIEW_RULES

from .options import data_option, executor_options, seed_option, split_option


@click.command("seeds")
@data_option()
@click.option("--out", "out", required=True, type=click.Path(file_okay=False),
              help="Label folder to write: OUT/ID.txt (KITTI, type Dynamic) and OUT/manifest.json.")
@click.option("--variant", type=click.Choice(["modest", "modest-pp"]), default="modest", show_default=True,
              help="modest: PP-weighted graph + PP filter (needs pp-score); modest-pp: Euclidean graph, no PP.")
@split_option("train")
@executor_options
@seed_option
@click.option("--overwrite", is_flag=True, help="Redo every frame even when OUT's manifest matches.")
@click.option("--frames-of", "frames_of", type=click.Path(exists=True, file_okay=False), default=None,
              help="Seed only the frames another seed folder holds (its manifest's frames): e.g. the "
                   "MODEST-PP baseline on exactly the frames MODEST could seed.")
@click.option("--scenes", "scenes", type=click.FloatRange(0, 1, min_open=True), default=None,
              help="Seed only this fraction of the split's scenes (paper Table 8 / Fig. 6; nested: "
                   "the 5% scenes are among the 20% ones). Default: all.")
@click.option("--legacy", is_flag=True,
              help="modest-bench's rules before the authors' code became the reference: 30 m ground disc, "
                   "ground removed everywhere, no cluster range, bottoms at min(plane, lowest point).")
@click.option("--fov-rule", type=click.Choice(VIEW_RULES),
              default="centre", show_default=True,
              help="Which seeds are in the camera view: the box centre projects into the image (the "
                   "authors'), or the rule the data's label_2 kept its objects by (label_2, from "
                   "meta.json), which keeps the objects at the image's edge the test set holds.")
def seeds(data, out, variant, split, workers, executor, ray_address, seed, overwrite, frames_of, scenes, legacy,
          fov_rule):
    """Seed boxes for every frame of a split of DATA (resumable: a rerun with the same
    parameters skips finished frames)."""
    from ..reference.seeds import LEGACY, generate_seeds, read_seeds_manifest

    frames = None
    if frames_of:
        other = read_seeds_manifest(frames_of)
        if other is None:
            raise click.BadParameter(f"{frames_of} has no manifest.json (not a seeds folder)",
                                     param_hint="--frames-of")
        frames = sorted(other["frames"])
    if scenes is not None:
        from ..dataset import Dataset
        from ..subsets import scene_subset

        ds = Dataset(data)
        frames = scene_subset(ds, ds.split(split) if frames is None else frames, scenes)
    params = dict(LEGACY) if legacy else {}
    if fov_rule != "centre":
        params["fov_rule"] = fov_rule
    path = generate_seeds(data, out, variant=variant, split=split, workers=workers, executor=executor,
                          ray_address=ray_address, overwrite=overwrite, seed=seed, frames=frames, **params)
    manifest = read_seeds_manifest(path)
    n_frames, n_seeds = len(manifest["frames"]), sum(manifest["frames"].values())
    click.echo(f"{n_seeds} {variant} seeds in {n_frames} frames -> {path}")
    skipped = manifest["skipped"]
    if skipped:
        first = next(iter(skipped.items()))
        click.echo(f"{len(skipped)} frames skipped (listed in {path / 'manifest.json'}), "
                   f"e.g. {first[0]}: {first[1]}")
