"""``ipmap info``: what a source, cloud, map or dataset holds."""

from __future__ import annotations

import json
from pathlib import Path

import click

from cli.common import echo_summary, handle_errors, source_config, source_options


@click.command("info")
@click.argument("path", type=click.Path(path_type=Path))
@source_options
@click.option("--json", "as_json", is_flag=True, help="Print JSON.")
@handle_errors
def info_cmd(path, as_json, **kw):
    """Describe PATH: a source folder, a PLY cloud or a map directory."""
    from ipmap.info import describe

    cfg = source_config(kw)
    out = describe(path, cfg)
    if as_json:
        click.echo(json.dumps(out, indent=1))
    else:
        echo_summary(f"{out.get('kind', 'path')}: {path}", {k: v for k, v in out.items()
                                                             if k not in ("kind",)})
