"""Sources: one module per input kind, each turning a path into a :class:`Sequence`."""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path

from ipmap.config import SourceConfig
from ipmap.errors import ConfigError, InputError, setting
from ipmap.frames import Sequence
from ipmap.registry import SOURCE_KINDS, SourceKind, join_choices
from ipmap.sources import sevenscenes
from ipmap.sources.rosbag import is_bag


def __getattr__(name: str) -> tuple[str, ...]:
    if name == "KINDS":  # every registered source type, also those registered after import
        return SOURCE_KINDS.names()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def detect(path: Path) -> str:
    """The source kind of ``path``: the first registered kind whose ``looks_like`` accepts it
    (raises InputError when none does)."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file or folder")
    kinds = SOURCE_KINDS.entries()
    for kind in kinds:
        if kind.looks_like(path):
            return kind.name
    if not path.is_dir():
        raise InputError(f"{path}: not a source folder")
    raise InputError(
        f"{path}: not a known source (ipmap reads "
        f"{join_choices([k.description for k in kinds], 'and')})"
    )


def refused_options(kind: SourceKind, cfg: SourceConfig) -> dict[str, str]:
    """The fields set in ``cfg`` that other kinds own (:attr:`SourceKind.own_fields`) and
    ``kind`` does not -> the setting as messages show it (:func:`~ipmap.errors.setting`: the
    field for the API, the option for the CLI; with the value for a choice)."""
    others = set().union(*(k.own_fields for k in SOURCE_KINDS.entries() if k is not kind))
    defaults = SourceConfig()
    given = {}
    for f in dataclasses.fields(SourceConfig):
        value, default = getattr(cfg, f.name), getattr(defaults, f.name)
        if f.name in others - kind.own_fields and value != default:
            given[f.name] = setting(f.name) if default is None else setting(f.name, value)
    return given


def open_source(path: Path | str | list, cfg: SourceConfig | None = None) -> Sequence:
    """Open any supported source and apply stride / keyframe / max-frame selection."""
    cfg = cfg or SourceConfig()
    paths = [Path(p) for p in path] if isinstance(path, list | tuple) else [Path(path)]
    kind = SOURCE_KINDS.get(cfg.source_type or detect(paths[0]))
    cfg.validate()
    given = refused_options(kind, cfg)  # silently ignoring them would hide a wrong recording
    if given:
        owners = [k.description for k in SOURCE_KINDS.entries() if k.own_fields & set(given)]
        raise ConfigError(
            f"{paths[0]}: {', '.join(given.values())} only apply to "
            f"{join_choices(owners)}, and this is a {kind.name} source"
        )
    return _thin(kind.open(paths, cfg), cfg)


def input_files(path: Path | str | list, cfg: SourceConfig | None = None) -> list[Path]:
    """Every file a source reads, sorted: bag files, or all (non-hidden) files under a source
    folder, a 7-Scenes intrinsics file in the parent, and an ``extrinsic`` file. What a build
    hashes to know whether its input changed."""
    cfg = cfg or SourceConfig()
    paths = [Path(p) for p in path] if isinstance(path, list | tuple) else [Path(path)]
    files: set[Path] = set()
    for p in paths:
        if not p.exists():
            raise InputError(f"{p}: no such file or folder")
        if p.is_file():
            files.add(p)
            continue
        for root, dirs, names in os.walk(p):
            dirs[:] = sorted(d for d in dirs if not d.startswith("."))
            files.update(Path(root) / n for n in names if not n.startswith("."))
        parent_intr = p.parent / sevenscenes.INTRINSICS
        if not (p / sevenscenes.INTRINSICS).exists() and parent_intr.is_file():
            files.add(parent_intr)
    if isinstance(cfg.extrinsic, str | Path) and Path(cfg.extrinsic).is_file():
        files.add(Path(cfg.extrinsic))
    return sorted(f for f in files if f.is_file())


def _thin(seq: Sequence, cfg: SourceConfig) -> Sequence:
    return seq.thin(
        stride=cfg.stride,
        max_frames=cfg.max_frames,
        min_translation_m=cfg.min_translation_m,
        min_rotation_rad=math.radians(cfg.min_rotation_deg),
    )


__all__ = ["KINDS", "detect", "input_files", "is_bag", "open_source", "refused_options"]
