"""``ipmap inspect`` (what is in a bag) and ``ipmap extract`` (any source -> iPlanner folder)."""

from __future__ import annotations

import json
from pathlib import Path

import click

from .common import echo_summary, handle_errors, progress, source_config, source_options


@click.command("inspect", short_help="A bag's topics, TF tree and depth source.")
@click.argument("bag", nargs=-1, required=True, type=click.Path(path_type=Path))
# Only the options that choose what is read from a bag.
@source_options(
    skip=(
        "source_type",
        "iplanner_compat",
        "flat_ground",
        "stride",
        "max_frames",
        "min_translation_m",
        "min_rotation_deg",
    )
)
@click.option("--json", "as_json", is_flag=True, help="Print the report as JSON.")
@handle_errors
def inspect_cmd(bag, as_json, **kw):
    """List a bag's topics (types, counts, rates, span), its TF tree, and the depth, camera
    info and pose sources ipmap would use."""
    from ipmap.sources.rosbag import format_inspect, inspect_bag

    report = inspect_bag(list(bag), source_config(kw))
    if as_json:
        click.echo(json.dumps(report, indent=1))
    else:
        click.echo("\n".join(format_inspect(report)))


@click.command("extract", short_help="Any source to an iPlanner CollectedData folder.")
@click.argument("source", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option(
    "-o",
    "--output",
    required=True,
    type=click.Path(path_type=Path),
    help="iPlanner CollectedData folder to write.",
)
@click.option("--overwrite", is_flag=True, help="Replace OUTPUT if it exists.")
@source_options
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
@handle_errors
def extract_cmd(source, output, overwrite, as_json, **kw):
    """Write the synchronised frames of SOURCE (a bag, or any folder source) as an iPlanner
    CollectedData folder."""
    from ipmap.sources.extract import extract

    summary = extract(
        list(source) if len(source) > 1 else source[0],
        output,
        source_config(kw),
        overwrite=overwrite,
        progress_factory=progress,
    )
    echo_summary(f"extracted {summary['frames']} frames to {output}", summary, as_json)
