"""``ipmap export-dataset`` and ``ipmap validate``."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import click

from cli.common import (
    RegistryChoice,
    echo_summary,
    handle_errors,
    parse_floats,
    progress,
    source_config,
    source_options,
)
from cli.config import config_from_file, explicit_options
from ipmap.registry import EXPORT_FORMATS


def parse_size(text: str | None) -> tuple[int, int] | None:
    if text is None:
        return None
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise click.BadParameter(f"{text!r}: expected HEIGHTxWIDTH, e.g. 360x640",
                                 param_hint="--image-size") from None
    return h, w


@click.command("export-dataset", short_help="Add a recording and its map to a training set.")
@click.argument("source", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--map", "map_dir", required=True, type=click.Path(path_type=Path),
              help="The map directory build-cost-map made from SOURCE.")
@click.option("-o", "--output", required=True, type=click.Path(path_type=Path),
              help="Dataset directory (created, or extended by a new environment).")
@click.option("--config", "config_file", type=click.Path(path_type=Path),
              help="YAML/JSON file of export settings (ExportConfig fields; see `ipmap config "
                   "show export`); options given here override it.")
@click.option("--env-name", help="Environment name (default: the source's name).")
@click.option("--shard-frames", type=int, default=1024, show_default=True,
              help="Frames per shard file.")
@click.option("--compression", type=click.Choice(["zstd", "lz4", "lzf", "gzip", "none"]),
              default="zstd", show_default=True,
              help="Depth compression (zstd/lz4 need hdf5plugin in other readers).")
@click.option("--goals", type=click.Choice(["iplanner", "costmap"]), default="iplanner",
              show_default=True, help="Trajectory look-ahead goals, or goals sampled on the map.")
@click.option("--goals-per-frame", type=int, default=5, show_default=True,
              help="costmap goals: goals drawn per start frame.")
@click.option("--goal-distance", metavar="MIN,MAX", default="1,10", show_default=True,
              help="costmap goals: start-to-goal distance range, metres.")
@click.option("--goal-max-bearing", type=float, default=45.0, show_default=True,
              help="costmap goals: largest angle between the heading and the goal, degrees.")
@click.option("--val-fraction", type=float, default=0.1, show_default=True,
              help="Share of segments for validation.")
@click.option("--split-by", type=click.Choice(["segment", "frame"]), default="segment",
              show_default=True, help="Split whole trajectory segments (leak-free) or frames.")
@click.option("--segment-frames", type=int, default=50, show_default=True,
              help="Frames per split segment.")
@click.option("--seed", type=int, default=0, show_default=True, help="Split / goal seed.")
@click.option("--image-size", metavar="HxW", help="Resize stored depth (nearest).")
@click.option("--format", "fmt", type=RegistryChoice(EXPORT_FORMATS), default="hdf5",
              show_default=True, help="HDF5 shards, or iPlanner TrainingData folders.")
@click.option("--overwrite", is_flag=True,
              help="Replace this environment if it exists (only files ipmap wrote).")
@source_options
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
@handle_errors
def export_dataset_cmd(source, map_dir, output, config_file, env_name, shard_frames, compression,
                       goals, goals_per_frame, goal_distance, goal_max_bearing, val_fraction,
                       split_by, segment_frames, seed, image_size, fmt, overwrite, as_json, **kw):
    """Export SOURCE with its cost map (--map) as one environment of the training set given
    by -o."""
    from ipmap.config import ExportConfig
    from ipmap.dataset import export_dataset

    given = explicit_options(
        {"env_name": env_name, "shard_frames": shard_frames, "compression": compression,
         "goals": goals, "goals_per_frame": goals_per_frame,
         "goal_distance_m": parse_floats(goal_distance, (2,), "--goal-distance"),
         "goal_max_bearing_deg": goal_max_bearing, "val_fraction": val_fraction,
         "split_by": split_by, "segment_frames": segment_frames, "seed": seed,
         "image_size": parse_size(image_size), "format": fmt, "overwrite": overwrite},
        {"goal_distance_m": "goal_distance", "goal_max_bearing_deg": "goal_max_bearing",
         "format": "fmt"})
    cfg = config_from_file(ExportConfig, config_file, given)
    summary = export_dataset(list(source) if len(source) > 1 else source[0], map_dir, output,
                             source_config(kw), cfg, progress_factory=progress)
    echo_summary(f"environment {summary['environment']} exported to {output}", summary,
                 as_json)


@click.command("validate", short_help="Check a dataset, a map or an iPlanner folder.")
@click.argument("path", type=click.Path(path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Print the result as JSON.")
@handle_errors
def validate_cmd(path, as_json):
    """Check a dataset (manifest, checksums, schema, shapes, indices, maps), a map, or an
    iPlanner TrainingData folder (what its trainer reads); exit status 1 when anything is
    wrong."""
    from ipmap.dataset import validate
    from ipmap.dataset.validate_iplanner import looks_like_iplanner, validate_iplanner

    if looks_like_iplanner(path) and not (path / "manifest.json").is_file():
        problems, summary = validate_iplanner(path)
    else:
        problems, summary = validate(path)
    if as_json:
        click.echo(json.dumps({"ok": not problems, "problems": problems, **summary}, indent=1))
    elif problems:
        for p in problems:
            click.echo(f"problem: {p}")
        click.echo(f"{path}: {len(problems)} problem(s)")
    else:
        click.echo(f"{path}: ok ({summary.get('kind')})")
    if problems:
        sys.exit(1)
