"""``ipmap train`` and ``ipmap predict`` (the optional torch part, imported only here)."""

from __future__ import annotations

from pathlib import Path

import click

from cli.common import echo_summary, handle_errors, png_output, progress
from cli.dataset import parse_size


@click.command("train", short_help="Train a planner on a dataset (needs torch).")
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("-o", "--output", required=True, type=click.Path(path_type=Path),
              help="Run directory (checkpoints, config, metrics.jsonl, previews/).")
@click.option("--epochs", type=int, default=10, show_default=True,
              help="Passes over the training split.")
@click.option("--batch-size", type=int, default=16, show_default=True,
              help="Samples per optimisation step.")
@click.option("--lr", type=float, default=1e-4, show_default=True, help="AdamW learning rate.")
@click.option("--lr-schedule", type=click.Choice(["constant", "cosine"]), default="constant",
              show_default=True, help="cosine: decay to --lr-min-ratio x lr over the run.")
@click.option("--lr-min-ratio", type=float, default=0.05, show_default=True,
              help="cosine: final learning rate / --lr.")
@click.option("--warmup-steps", type=int, default=0, show_default=True,
              help="Linear learning-rate warm-up steps.")
@click.option("--hard-weight", type=float, default=1.0, show_default=True,
              help="Draw samples whose straight line to the goal crosses cost this many times "
                   "as often.")
@click.option("--goal-channel/--no-goal-channel", default=False, show_default=True,
              help="Second input channel: each pixel's horizontal angle to the goal.")
@click.option("--mirror/--no-mirror", default=False, show_default=True,
              help="Augment with left-right mirrored samples (image and goal).")
@click.option("--input", "input", type=click.Choice(["depth", "bev"]), default="depth",
              show_default=True,
              help="Network input: the depth image (iPlanner), or its points as a bird's-eye "
                   "grid in the planning frame with the goal line (bev).")
@click.option("--bev-cell", "bev_cell_m", type=float, default=0.2, show_default=True,
              help="bev: cell size, metres.")
@click.option("--bev-forward", "bev_forward_m", type=float, default=9.6, show_default=True,
              help="bev: grid length ahead of the start, metres.")
@click.option("--bev-lateral", "bev_lateral_m", type=float, default=9.6, show_default=True,
              help="bev: grid width, metres.")
@click.option("--image-size", default="360x640", show_default=True, metavar="HxW",
              help="Network input size.")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto",
              show_default=True, help="auto: CUDA when available, else the CPU.")
@click.option("--workers", type=int, default=2, show_default=True, help="Loader processes.")
@click.option("--max-steps", type=int, help="Stop after N optimisation steps.")
@click.option("--max-seconds", type=float, help="Stop after this much training time.")
@click.option("--seed", type=int, default=0, show_default=True,
              help="Seed of the weights' initialisation, the sample order and augmentation.")
@click.option("--resume", is_flag=True, help="Continue from OUTPUT/last.pt.")
@click.option("--overwrite", is_flag=True,
              help="Replace the run already in OUTPUT (its checkpoints, metrics, previews).")
@click.option("--keypoints", type=int, default=5, show_default=True, help="Path key points.")
@click.option("--encoder-width", type=int, default=64, show_default=True,
              help="First-stage channels of the encoder (ResNet-18, or the bev CNN).")
@click.option("--alpha", type=float, default=0.5, show_default=True, help="Obstacle weight.")
@click.option("--delta", type=float, default=5.0, show_default=True, help="Goal weight.")
@click.option("--gamma", type=float, default=2.0, show_default=True, help="Motion weight.")
@click.option("--epsilon", type=float, default=1.0, show_default=True, help="Fear weight.")
@click.option("--collision-cost", type=float,
              help="Collision threshold on the cost (default: 1 for esdf maps, 0.5 iplanner).")
@click.option("--descent-slope", type=float, default=0.0, show_default=True,
              help="Per metre: train on collision cost + this x the depth into the collision "
                   "region (unobserved space included) instead of the map's flat cost there, "
                   "so that paths through obstacles are pushed out (0: the map's cost).")
@handle_errors
def train_cmd(dataset, output, image_size, overwrite, **kw):
    """Train an iPlanner-style planner on DATASET by imperative learning (no labels)."""
    from ipmap.train import require_torch

    require_torch()
    from ipmap.train.loop import train

    if overwrite and kw.get("resume"):
        from ipmap.errors import ConfigError

        raise ConfigError("--resume and --overwrite: choose one")
    cfg = _train_config(output, image_size, kw)
    summary = train(dataset, output, cfg, progress_factory=progress, log=click.echo,
                    overwrite=overwrite)
    echo_summary(f"trained: {output}", summary)


def _train_config(output: Path, image_size: str, kw: dict):
    """The options as a TrainConfig; with --resume, the run's recorded settings with only
    the options given on the command line applied (those that change the network must
    agree with the run's)."""
    from click.core import ParameterSource

    from ipmap.train.config import TrainConfig
    from ipmap.train.loop import resume_config

    values = {**kw, "image_size": parse_size(image_size)}
    if not kw.get("resume"):
        return TrainConfig(**values)
    ctx = click.get_current_context()
    given = {k: v for k, v in values.items() if k != "resume"
             and ctx.get_parameter_source(k) not in (ParameterSource.DEFAULT, None)}
    return resume_config(output, given)


@click.command("predict", short_help="Draw a trained planner's path on a sample.")
@click.argument("run", type=click.Path(path_type=Path))
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--sample", "index", type=int, default=0, show_default=True,
              help="Sample index in the split.")
@click.option("--split", type=click.Choice(["val", "train", "all"]), default="val",
              show_default=True, help="The split --sample counts in (all: both).")
@click.option("--checkpoint", type=click.Choice(["best", "last"]), default="best",
              show_default=True, help="best: lowest validation loss; last: the latest epoch.")
@click.option("-o", "--output", required=True, type=click.Path(path_type=Path), help="PNG.")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto",
              show_default=True, help="auto: CUDA when available, else the CPU.")
@handle_errors
def predict_cmd(run, dataset, index, split, checkpoint, output, device):
    """Draw the planner of RUN on one sample of DATASET (map and depth views)."""
    from ipmap.train import require_torch

    require_torch()
    from ipmap.errors import ConfigError
    from ipmap.render import write_png
    from ipmap.train.loop import load_planner
    from ipmap.train.preview import draw_prediction

    png_output(output)
    planner, ds, _ = load_planner(run, dataset, checkpoint, device,
                                  None if split == "all" else split)
    if not 0 <= index < len(ds):
        raise ConfigError(f"--sample {index}: the {split} split has {len(ds)} samples")
    img = draw_prediction(planner, ds, index)
    write_png(output, img)
    click.echo(f"wrote {output} ({img.shape[1]}x{img.shape[0]})")
