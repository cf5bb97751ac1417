"""``ipmap build-cost-map``: SOURCE or cloud -> cost map directory."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

import click

from cli import fast_exit
from cli.common import echo_summary, handle_errors, progress, source_config, source_options
from ipmap.config import CostConfig, FusionConfig, TerrainConfig

if TYPE_CHECKING:
    from ipmap.mapping import MapConfig


def map_config_from(config_file: Path | None, kw: dict) -> tuple[MapConfig, FusionConfig | None]:
    """Defaults <- config file (sections terrain / cost / fusion / top level) <- options."""
    from ipmap.config import load_config_file
    from ipmap.errors import ConfigError
    from ipmap.pipeline import MAP_SHORTHANDS, map_configs, map_sections

    data = load_config_file(config_file) if config_file else {}
    origin = str(config_file) if config_file else "options"
    sections, rest = map_sections(data, origin)
    if rest:
        raise ConfigError(f"{origin}: unknown option {next(iter(rest))!r}")
    for opt, (section, name) in MAP_SHORTHANDS.items():
        value = kw.pop(opt)
        if value is not None:
            sections[section][name] = value
    if kw.pop("esdf_3d"):
        sections["map"]["esdf_3d"] = True
    return map_configs(sections, origin)


# The options default to None so that a config file can set them; their help shows the
# defaults of the config classes, so the two cannot drift apart.
_COST, _TER, _FUS = CostConfig(), TerrainConfig(), FusionConfig()


def _D(value) -> str:  # noqa: N802 (reads like click's own "[default: ...]" suffix)
    return f"  [default: {value}]"


@click.command("build-cost-map", short_help="A recording or cloud to a cost map directory.")
@click.argument("source", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("-o", "--output", required=True, type=click.Path(path_type=Path),
              help="Map directory (map.h5, cloud.ply, preview.png).")
@click.option("--config", "config_file", type=click.Path(path_type=Path),
              help="YAML/JSON config (sections terrain, cost, fusion; `ipmap config show map` "
                   "prints them all); options override it.")
@click.option("--resolution", type=float, help=f"Cell size, m.{_D(_COST.resolution_m)}")
@click.option("--robot-radius", type=float, help=f"Robot radius, m.{_D(_COST.robot_radius_m)}")
@click.option("--robot-height", type=float,
              help=f"Points higher above ground are not obstacles, m.{_D(_TER.robot_height_m)}")
@click.option("--obstacle-height", type=float,
              help="relative terrain: points higher above ground are obstacles, m."
                   f"{_D(_TER.obstacle_height_m)}")
@click.option("--max-step", type=float,
              help="relative terrain: highest step or drop-off driven over, m."
                   f"{_D(_TER.max_step_m)}")
@click.option("--max-slope", type=float,
              help=f"relative terrain: steepest traversable slope, rad.{_D(_TER.max_slope_rad)}")
@click.option("--clear-distance", type=float,
              help=f"Grid margin around the data, m.{_D(_COST.clear_distance_m)}")
@click.option("--terrain", type=click.Choice(["absolute", "relative"]),
              help=f"Terrain analysis.{_D(_TER.mode)}")
@click.option("--cost-model", type=click.Choice(["iplanner", "esdf"]),
              help=f"esdf: smooth in the signed distance; iplanner: iPlanner's recipe."
                   f"{_D(_COST.model)}")
@click.option("--esdf-3d", is_flag=True, help="Also store the 3-D ESDF of the voxel grid.")
@click.option("--iplanner-out", type=click.Path(path_type=Path),
              help="Also write an iPlanner TrainingData environment folder here.")
@click.option("--name", default="tsdf1", show_default=True, help="iPlanner map name.")
@click.option("--overwrite", is_flag=True,
              help="Replace an existing --iplanner-out folder (only one ipmap wrote).")
@click.option("--voxel-size", type=float,
              help="Fusion voxel, m.  [default: the resolution; 0.9 x it for iplanner]")
@click.option("--min-depth", type=float,
              help=f"Fusion: discard depth below, m.{_D(_FUS.min_depth_m)}")
@click.option("--max-depth", type=float,
              help=f"Fusion: discard depth beyond, m.{_D(_FUS.max_depth_m)}")
@source_options
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
@handle_errors
def build_cost_map_cmd(source, output, config_file, iplanner_out, name, overwrite, as_json,
                       **kw):
    """Build the cost map of SOURCE (a recording or a fused .ply) into the folder given by -o."""
    from ipmap.pipeline import build_map

    map_cfg, fus_cfg = map_config_from(config_file, kw)
    src_cfg = source_config(kw)
    summary = build_map(list(source) if len(source) > 1 else source[0], output, src_cfg, fus_cfg,
                        map_cfg, iplanner_out=iplanner_out, name=name, progress_factory=progress,
                        overwrite=overwrite)
    if as_json:
        click.echo(json.dumps(summary, indent=1, default=str))
    else:
        echo_summary(f"cost map written to {output}", summary)
    fast_exit.allow()  # everything is written and closed
