"""``ipmap extract``: any source -> an iPlanner CollectedData folder."""

from __future__ import annotations

from pathlib import Path

import click

from .common import echo_summary, handle_errors, progress, source_config, source_options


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
