"""The project file: many environments, shared defaults, one dataset.

A YAML (or JSON) mapping::

    output: build                  # maps/, dataset/ and build-report.json go here
    defaults:                      # settings every environment starts from
      resolution: 0.1
      export: {goals: costmap, image_size: [180, 320]}
    environments:
      - name: garage
        input: scenes/garage       # a folder, a bag, or a list of ROS 1 bag files
      - name: office
        input: bags/office.mcap
        pose_topic: tf
        extrinsic: [0.1, 0, 0.3, -0.5, 0.5, -0.5, 0.5]
        terrain: absolute

Settings, in ``defaults`` and per environment (an environment's value wins):

* ``source:`` / ``fusion:`` / ``terrain:`` / ``cost:`` / ``map:`` / ``export:`` mappings of
  the fields of :class:`~ipmap.config.SourceConfig`, :class:`~ipmap.config.FusionConfig`,
  :class:`~ipmap.maps.terrain.TerrainConfig`, :class:`~ipmap.maps.cost_models.CostConfig`,
  :class:`~ipmap.maps.build.MapConfig` and :class:`~ipmap.config.ExportConfig`;
* the same fields of SourceConfig and MapConfig directly (``stride: 2``, ``esdf_3d: true``);
* the command-line short names of :data:`ipmap.pipeline.MAP_SHORTHANDS` (``resolution``,
  ``robot_radius``, ``robot_height``, ``obstacle_height``, ``clear_distance``,
  ``terrain: absolute|relative``, ``cost_model``, ``voxel_size``, ``min_depth``,
  ``max_depth``).

Relative paths (``input``, ``output``, ``maps``, ``dataset``, an ``extrinsic`` file) are
relative to the project file.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from pathlib import Path

from ipmap.cache import content_key
from ipmap.config import (
    ExportConfig,
    FusionConfig,
    SourceConfig,
    apply_overrides,
    load_config_file,
    to_dict,
)
from ipmap.dataset.schema import check_env_name
from ipmap.errors import ConfigError
from ipmap.maps.build import MapConfig
from ipmap.pipeline import default_fusion_config, map_configs, map_sections

PROJECT_KEYS = ("output", "maps", "dataset", "defaults", "environments")
ENV_KEYS = ("name", "input")
SOURCE_FIELDS = frozenset(f.name for f in dataclasses.fields(SourceConfig))
#: Export settings a project decides itself.
EXPORT_FIXED = ("env_name", "format", "overwrite")


@dataclass
class EnvSpec:
    """One environment of a project, with every setting resolved."""

    name: str
    inputs: list[Path]
    """The recording: one folder or bag, or several ROS 1 bag files."""
    source: SourceConfig
    fusion: FusionConfig
    map: MapConfig
    export: ExportConfig

    @property
    def source_arg(self) -> Path | list[Path]:
        """What :func:`ipmap.sources.open_source` takes."""
        return self.inputs[0] if len(self.inputs) == 1 else list(self.inputs)

    def map_config_dict(self) -> dict:
        """The settings that shape the map (what a rebuild depends on, inputs aside)."""
        return {
            "source": to_dict(self.source),
            "fusion": to_dict(self.fusion),
            "map": to_dict(self.map),
        }


@dataclass
class Project:
    path: Path
    maps_dir: Path
    """One map folder per environment: ``maps_dir/<name>/``."""
    dataset_dir: Path | None
    """The dataset all environments are exported into (None: maps only)."""
    report_path: Path
    environments: list[EnvSpec] = field(default_factory=list)
    sha256: str = ""
    """Of the project file's text (recorded in the outputs)."""

    def env(self, name: str) -> EnvSpec:
        for e in self.environments:
            if e.name == name:
                return e
        raise ConfigError(
            f"{self.path}: no environment named {name!r} (there are: "
            f"{', '.join(e.name for e in self.environments)})"
        )


def _sections(data: dict, origin: str) -> dict[str, dict]:
    """A defaults or environment mapping -> its settings sorted into sections."""
    data = dict(data)
    source = data.pop("source", None) or {}
    export = data.pop("export", None) or {}
    for key, value in (("source", source), ("export", export)):
        if not isinstance(value, dict):
            raise ConfigError(f"{origin}: {key!r} must be a mapping of settings")
    sections, rest = map_sections(data, origin)
    source = dict(source)
    for key, value in rest.items():
        if key in SOURCE_FIELDS:
            source[key] = value
        else:
            raise ConfigError(f"{origin}: unknown setting {key!r}")
    for key in EXPORT_FIXED:
        if key in export:
            raise ConfigError(f"{origin}: export setting {key!r} is decided by the project")
    return {**sections, "source": source, "export": dict(export)}


def _merge(base: dict[str, dict], over: dict[str, dict]) -> dict[str, dict]:
    return {k: {**base.get(k, {}), **over.get(k, {})} for k in {*base, *over}}


def _path(root: Path, value, origin: str) -> Path:
    if not isinstance(value, str) or not value:
        raise ConfigError(f"{origin}: expected a path, got {value!r}")
    p = Path(value).expanduser()
    return Path(os.path.normpath(p if p.is_absolute() else root / p))


def _resolve_env(raw, defaults: dict[str, dict], root: Path, origin: str) -> EnvSpec:
    if not isinstance(raw, dict):
        raise ConfigError(f"{origin}: an environment must be a mapping with name and input")
    raw = dict(raw)
    name = raw.pop("name", None)
    if name is None:
        raise ConfigError(f"{origin}: environment needs a 'name'")
    check_env_name(name, origin)  # before the name goes into any message
    origin = f"{origin} ({name})"
    inputs = raw.pop("input", None)
    if inputs is None:
        raise ConfigError(f"{origin}: environment needs an 'input' (a folder or bag)")
    inputs = inputs if isinstance(inputs, list) else [inputs]
    if not inputs:
        raise ConfigError(f"{origin}: 'input' is an empty list")
    paths = [_path(root, p, f"{origin}: input") for p in inputs]
    sections = _merge(defaults, _sections(raw, origin))
    src = sections["source"]
    if isinstance(src.get("extrinsic"), str):
        src["extrinsic"] = str(_path(root, src["extrinsic"], f"{origin}: extrinsic"))
    source = apply_overrides(SourceConfig(), src, f"{origin}: source")
    map_cfg, fusion = map_configs(sections, origin)
    fusion = fusion or default_fusion_config(map_cfg)
    export = apply_overrides(ExportConfig(env_name=name), sections["export"], f"{origin}: export")
    export.validate(f"{origin}: export")
    return EnvSpec(name, paths, source, fusion, map_cfg, export)


def load_project(path: Path | str) -> Project:
    """Read and check a project file; every environment's settings are resolved here, so a
    typo fails before any work starts."""
    path = Path(path)
    data = load_config_file(path)
    origin = str(path)
    unknown = sorted(set(data) - set(PROJECT_KEYS))
    if unknown:
        raise ConfigError(
            f"{origin}: unknown key {unknown[0]!r} (expected {', '.join(PROJECT_KEYS)})"
        )
    root = path.resolve().parent
    out = _path(root, data.get("output", "build"), f"{origin}: output")
    maps_dir = _path(root, data["maps"], f"{origin}: maps") if "maps" in data else out / "maps"
    ds = data.get("dataset", str(out / "dataset"))
    dataset_dir = None if ds in (False, None) else _path(root, ds, f"{origin}: dataset")
    defaults_raw = data.get("defaults") or {}
    if not isinstance(defaults_raw, dict):
        raise ConfigError(f"{origin}: 'defaults' must be a mapping of settings")
    for key in ENV_KEYS:
        if key in defaults_raw:
            raise ConfigError(f"{origin}: defaults: {key!r} belongs to each environment")
    defaults = _sections(defaults_raw, f"{origin}: defaults")
    envs_raw = data.get("environments")
    if not isinstance(envs_raw, list) or not envs_raw:
        raise ConfigError(f"{origin}: 'environments' must be a non-empty list")
    envs = [
        _resolve_env(e, defaults, root, f"{origin}: environments[{i}]")
        for i, e in enumerate(envs_raw)
    ]
    seen: set[str] = set()
    for e in envs:
        if e.name in seen:
            raise ConfigError(f"{origin}: environment name {e.name!r} appears twice")
        seen.add(e.name)
    return Project(
        path=path.resolve(),
        maps_dir=maps_dir,
        dataset_dir=dataset_dir,
        report_path=out / "build-report.json",
        environments=envs,
        sha256=content_key(data),
    )


__all__ = ["EnvSpec", "Project", "load_project"]
