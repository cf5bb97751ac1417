"""``ipmap info``: what a source, cloud, map or dataset holds."""

from __future__ import annotations

import json
from pathlib import Path

import click

from .common import echo_summary, handle_errors, source_config, source_options


@click.command("info", short_help="What a recording, cloud, map or dataset holds.")
@click.argument("path", type=click.Path(path_type=Path))
# Frame selection is left out: info describes the whole recording.
@source_options(skip=("stride", "max_frames", "min_translation_m", "min_rotation_deg"))
@click.option("--json", "as_json", is_flag=True, help="Print JSON.")
@handle_errors
def info_cmd(path, as_json, **kw):
    """Describe PATH: a recording (a source folder or a bag), a PLY cloud, a map directory or
    a dataset (environments, frames, samples per split, image sizes, shards).

    The source options apply when PATH is a recording."""
    from ipmap.inspect.info import describe

    cfg = source_config(kw)
    out = describe(path, cfg)
    if as_json:
        click.echo(json.dumps(out, indent=1))
    else:
        echo_summary(
            f"{out.get('kind', 'path')}: {path}",
            {k: v for k, v in out.items() if k not in ("kind",)},
        )
