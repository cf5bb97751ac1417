"""``ipmap inspect``: what is in a bag."""

from __future__ import annotations

import json
from pathlib import Path

import click

from .common import handle_errors, source_config, source_options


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
