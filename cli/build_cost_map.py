"""``ipmap build-cost-map``: SOURCE or cloud -> cost map directory."""

from __future__ import annotations

import json
from pathlib import Path

import click

from ipmap.config import CostConfig, FusionConfig, MapConfig, TerrainConfig
from ipmap.registry import COST_MODELS

from . import fast_exit
from .common import (
    RegistryChoice,
    echo_summary,
    handle_errors,
    progress,
    source_config,
    source_options,
)
from .options import config_options, given_values


def map_config_from(config_file: Path | None, kw: dict) -> tuple[MapConfig, FusionConfig | None]:
    """Defaults <- config file (sections terrain / cost / fusion / top level) <- options."""
    from ipmap.config import load_config_file
    from ipmap.errors import ConfigError
    from ipmap.pipeline import map_configs, map_sections

    data = load_config_file(config_file) if config_file else {}
    origin = str(config_file) if config_file else "options"
    sections, rest = map_sections(data, origin)
    if rest:
        raise ConfigError(f"{origin}: unknown option {next(iter(rest))!r}")
    for section, cls in (
        ("terrain", TerrainConfig),
        ("cost", CostConfig),
        ("fusion", FusionConfig),
        ("map", MapConfig),
    ):
        sections[section].update(given_values(cls, kw))
    return map_configs(sections, origin)


#: The map settings build-cost-map has options for; the others are set in its --config file
#: (``ipmap config show map`` lists them all).
COST_OPTIONS = ("resolution_m", "robot_radius_m", "clear_distance_m", "model")
TERRAIN_OPTIONS = ("mode", "robot_height_m", "obstacle_height_m", "max_step_m", "max_slope_rad")
FUSION_OPTIONS = ("voxel_size_m", "min_depth_m", "max_depth_m")
MAP_OPTIONS = ("esdf_3d",)


@click.command("build-cost-map", short_help="A recording or cloud to a cost map directory.")
@click.argument("source", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option(
    "-o",
    "--output",
    required=True,
    type=click.Path(path_type=Path),
    help="Map directory (map.h5, cloud.ply, preview.png).",
)
@click.option(
    "--config",
    "config_file",
    type=click.Path(path_type=Path),
    help="YAML/JSON config (sections terrain, cost, fusion; `ipmap config show map` "
    "prints them all); options override it.",
)
@config_options(
    CostConfig,
    COST_OPTIONS,
    flags={"model": "--cost-model"},
    types={"model": RegistryChoice(COST_MODELS)},
)
@config_options(TerrainConfig, TERRAIN_OPTIONS, flags={"mode": "--terrain"})
@config_options(MapConfig, MAP_OPTIONS)
@click.option(
    "--iplanner-out",
    type=click.Path(path_type=Path),
    help="Also write an iPlanner TrainingData environment folder here.",
)
@click.option("--name", default="tsdf1", show_default=True, help="iPlanner map name.")
@click.option(
    "--overwrite",
    is_flag=True,
    help="Replace an existing --iplanner-out folder (only one ipmap wrote).",
)
@config_options(
    FusionConfig,
    FUSION_OPTIONS,
    shown_defaults={"voxel_size_m": "the resolution; 0.9 x it for iplanner"},
)
@source_options
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
@handle_errors
def build_cost_map_cmd(source, output, config_file, iplanner_out, name, overwrite, as_json, **kw):
    """Build the cost map of SOURCE (a recording or a fused .ply) into the folder given by -o."""
    from ipmap.pipeline import build_map

    map_cfg, fus_cfg = map_config_from(config_file, kw)
    src_cfg = source_config(kw)
    summary = build_map(
        list(source) if len(source) > 1 else source[0],
        output,
        src_cfg,
        fus_cfg,
        map_cfg,
        iplanner_out=iplanner_out,
        name=name,
        progress_factory=progress,
        overwrite=overwrite,
    )
    if as_json:
        click.echo(json.dumps(summary, indent=1, default=str))
    else:
        echo_summary(f"cost map written to {output}", summary)
    fast_exit.allow()  # everything is written and closed
