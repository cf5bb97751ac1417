"""``ipmap build-cost-map``: SOURCE or cloud -> cost map directory."""

from __future__ import annotations

import json
from pathlib import Path

import click

from cli.common import echo_summary, handle_errors, progress, source_config, source_options
from ipmap.config import FusionConfig, load_config_file
from ipmap.errors import ConfigError
from ipmap.mapping import MapConfig
from ipmap.pipeline import MAP_SHORTHANDS, build_map, map_configs, map_sections


def map_config_from(config_file: Path | None, kw: dict) -> tuple[MapConfig, FusionConfig | None]:
    """Defaults <- config file (sections terrain / cost / fusion / top level) <- options."""
    data = load_config_file(config_file) if config_file else {}
    origin = str(config_file)
    sections, rest = map_sections(data, origin)
    if rest:
        raise ConfigError(f"{origin}: unknown option {next(iter(rest))!r}")
    for opt, (section, name) in MAP_SHORTHANDS.items():
        value = kw.pop(opt)
        if value is not None:
            sections[section][name] = value
    for opt, name in (("max_step", "max_step_m"), ("max_slope", "max_slope_rad")):
        value = kw.pop(opt)
        if value is not None:
            sections["terrain"][name] = value
    if kw.pop("esdf_3d"):
        sections["map"]["esdf_3d"] = True
    return map_configs(sections, origin)


@click.command("build-cost-map")
@click.argument("source", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("-o", "--output", required=True, type=click.Path(path_type=Path),
              help="Map directory (map.h5, cloud.ply, preview.png).")
@click.option("--config", "config_file", type=click.Path(path_type=Path),
              help="YAML/JSON config (sections terrain, cost, fusion); options override it.")
@click.option("--resolution", type=float, help="Cell size, m (default 0.05).")
@click.option("--robot-radius", type=float, help="Robot radius, m (default 0.3).")
@click.option("--robot-height", type=float, help="Robot height, m (default 0.7).")
@click.option("--obstacle-height", type=float, help="relative terrain: obstacle threshold, m.")
@click.option("--max-step", type=float,
              help="relative terrain: highest step or drop-off driven over, m (default 0.2).")
@click.option("--max-slope", type=float,
              help="relative terrain: steepest traversable slope, rad (default 0.35).")
@click.option("--clear-distance", type=float, help="Grid margin around the data, m (default 1).")
@click.option("--terrain", type=click.Choice(["absolute", "relative"]),
              help="Terrain analysis (default relative).")
@click.option("--cost-model", type=click.Choice(["iplanner", "esdf"]), help="Default esdf.")
@click.option("--esdf-3d", is_flag=True, help="Also store the 3-D ESDF of the voxel grid.")
@click.option("--iplanner-out", type=click.Path(path_type=Path),
              help="Also write an iPlanner TrainingData environment folder here.")
@click.option("--name", default="tsdf1", show_default=True, help="iPlanner map name.")
@click.option("--voxel-size", type=float,
              help="Fusion voxel, m (default: resolution; 0.9 x resolution for iplanner).")
@click.option("--min-depth", type=float, help="Fusion: discard depth below, m (default 0.2).")
@click.option("--max-depth", type=float, help="Fusion: discard depth beyond, m (default 10).")
@source_options
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
@handle_errors
def build_cost_map_cmd(source, output, config_file, iplanner_out, name, as_json, **kw):
    """Build the cost map of SOURCE (a recording or a fused .ply) into OUTPUT."""
    map_cfg, fus_cfg = map_config_from(config_file, kw)
    src_cfg = source_config(kw)
    summary = build_map(list(source) if len(source) > 1 else source[0], output, src_cfg, fus_cfg,
                        map_cfg, iplanner_out=iplanner_out, name=name, progress_factory=progress)
    if as_json:
        click.echo(json.dumps(summary, indent=1, default=str))
    else:
        echo_summary(f"cost map written to {output}", summary)
