"""``ipmap fuse``: frames -> world point cloud (PLY)."""

from __future__ import annotations

import json
from pathlib import Path

import click

from . import fast_exit
from .common import (
    echo_summary,
    fusion_config,
    fusion_options,
    handle_errors,
    progress,
    source_config,
    source_options,
)


@click.command("fuse", short_help="Depth frames to a fused world point cloud.")
@click.argument("source", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option(
    "-o", "--output", required=True, type=click.Path(path_type=Path), help="Output PLY file."
)
@click.option("--overwrite", is_flag=True, help="Replace an existing output file.")
@source_options
@fusion_options
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
@handle_errors
def fuse_cmd(source, output, overwrite, as_json, **kw):
    """Fuse depth frames of SOURCE into a world point cloud (one point per voxel)."""
    from ipmap.errors import ConfigError
    from ipmap.fusion.cloud import fuse_source  # not ipmap.pipeline: no mapping modules

    # Checked before any work: a cloud that a map was built from is not silently replaced.
    if output.is_dir():
        raise ConfigError(f"{output}: is a folder; give the PLY file to write")
    if (output.exists() or output.is_symlink()) and not overwrite:
        raise ConfigError(f"{output}: already exists (use --overwrite to replace it)")

    src_cfg = source_config(kw)
    fus_cfg = fusion_config(kw)
    result, seq = fuse_source(
        list(source) if len(source) > 1 else source[0],
        output,
        src_cfg,
        fus_cfg,
        progress_factory=progress,
    )
    summary = {"output": str(output), **result.summary(), "source_notes": seq.notes}
    if as_json:
        click.echo(json.dumps(summary, indent=1))
    else:
        echo_summary(f"fused {seq.kind} source {seq.path}", summary)
    fast_exit.allow()  # everything is written and closed
