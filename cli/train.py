"""``ipmap train`` and ``ipmap predict`` (the optional torch part, imported only here)."""

from __future__ import annotations

from pathlib import Path

import click

from ipmap.config import TrainConfig

from .common import echo_summary, handle_errors, png_output, progress
from .options import config_options, given_values


@click.command("train", short_help="Train a planner on a dataset (needs torch).")
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option(
    "-o",
    "--output",
    required=True,
    type=click.Path(path_type=Path),
    help="Run directory (checkpoints, config, metrics.jsonl, previews/).",
)
@config_options(TrainConfig, metavars={"image_size": "HxW"})
@click.option(
    "--overwrite",
    is_flag=True,
    help="Replace the run already in OUTPUT (its checkpoints, metrics, previews).",
)
@handle_errors
def train_cmd(dataset, output, overwrite, **kw):
    """Train an iPlanner-style planner on DATASET by imperative learning (no labels)."""
    from ipmap.train import require_torch

    require_torch()
    from ipmap.train.loop import train

    if overwrite and kw.get("resume"):
        from ipmap.errors import ConfigError

        raise ConfigError("--resume and --overwrite: choose one")
    cfg = _train_config(output, kw)
    summary = train(
        dataset, output, cfg, progress_factory=progress, log=click.echo, overwrite=overwrite
    )
    echo_summary(f"trained: {output}", summary)


def _train_config(output: Path, kw: dict) -> TrainConfig:
    """The options as a TrainConfig; with --resume, the run's recorded settings with only
    the options given on the command line applied (those that change the network must
    agree with the run's)."""
    from ipmap.train.loop import resume_config

    given = given_values(TrainConfig, kw)
    if not given.pop("resume", False):
        return TrainConfig(**given)
    return resume_config(output, given)


@click.command("predict", short_help="Draw a trained planner's path on a sample.")
@click.argument("run", type=click.Path(path_type=Path))
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option(
    "--sample", "index", type=int, default=0, show_default=True, help="Sample index in the split."
)
@click.option(
    "--split",
    type=click.Choice(["val", "train", "all"]),
    default="val",
    show_default=True,
    help="The split --sample counts in (all: both).",
)
@click.option(
    "--checkpoint",
    type=click.Choice(["best", "last"]),
    default="best",
    show_default=True,
    help="best: lowest validation loss; last: the latest epoch.",
)
@click.option("-o", "--output", required=True, type=click.Path(path_type=Path), help="PNG.")
@click.option(
    "--device",
    type=click.Choice(["auto", "cpu", "cuda"]),
    default="auto",
    show_default=True,
    help="auto: CUDA when available, else the CPU.",
)
@handle_errors
def predict_cmd(run, dataset, index, split, checkpoint, output, device):
    """Draw the planner of RUN on one sample of DATASET (map and depth views)."""
    from ipmap.train import require_torch

    require_torch()
    from ipmap.errors import ConfigError
    from ipmap.inspect.render import write_png
    from ipmap.train.loop import load_planner
    from ipmap.train.preview import draw_prediction

    png_output(output)
    planner, ds, _ = load_planner(
        run, dataset, checkpoint, device, None if split == "all" else split
    )
    if not 0 <= index < len(ds):
        raise ConfigError(f"--sample {index}: the {split} split has {len(ds)} samples")
    img = draw_prediction(planner, ds, index)
    write_png(output, img)
    click.echo(f"wrote {output} ({img.shape[1]}x{img.shape[0]})")
