"""``ipmap export-dataset`` and ``ipmap validate``."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import click

from ipmap.config import ExportConfig
from ipmap.registry import EXPORT_FORMATS

from .common import (
    RegistryChoice,
    echo_summary,
    handle_errors,
    progress,
    source_config,
    source_options,
)
from .config import config_from_file
from .options import config_options, given_values


@click.command("export-dataset", short_help="Add a recording and its map to a training set.")
@click.argument("source", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option(
    "--map",
    "map_dir",
    required=True,
    type=click.Path(path_type=Path),
    help="The map directory build-cost-map made from SOURCE.",
)
@click.option(
    "-o",
    "--output",
    required=True,
    type=click.Path(path_type=Path),
    help="Dataset directory (created, or extended by a new environment).",
)
@click.option(
    "--config",
    "config_file",
    type=click.Path(path_type=Path),
    help="YAML/JSON file of export settings (ExportConfig fields; see `ipmap config "
    "show export`); options given here override it.",
)
@config_options(
    ExportConfig,
    metavars={"goal_distance_m": "MIN,MAX", "image_size": "HxW"},
    types={"format": RegistryChoice(EXPORT_FORMATS)},
)
@source_options
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
@handle_errors
def export_dataset_cmd(source, map_dir, output, config_file, as_json, **kw):
    """Export SOURCE with its cost map (--map) as one environment of the training set given
    by -o."""
    from ipmap.dataset import export_dataset

    given = given_values(ExportConfig, kw)
    cfg = config_from_file(ExportConfig, config_file, given)
    summary = export_dataset(
        list(source) if len(source) > 1 else source[0],
        map_dir,
        output,
        source_config(kw),
        cfg,
        progress_factory=progress,
    )
    echo_summary(f"environment {summary['environment']} exported to {output}", summary, as_json)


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
