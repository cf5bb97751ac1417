"""``ipmap config show``: every setting with its default and meaning, as a config file; and the
``--config FILE`` merge (defaults <- file <- options given on the command line)."""

from __future__ import annotations

import dataclasses
import textwrap
from pathlib import Path
from typing import Any

import click

from ipmap.config import ExportConfig, FusionConfig, apply_overrides, load_config_file

from .options import field_docs, plain

WIDTH = 96


def _value_line(name: str, value: Any) -> str:
    import yaml

    if isinstance(value, tuple):
        value = list(value)
    text = yaml.safe_dump(value, default_flow_style=True, width=10_000).strip()
    if text.endswith("\n..."):  # how PyYAML ends a document holding one scalar
        text = text[:-4].strip()
    return f"{name}: {text}"


def _fields_yaml(
    cfg: Any, indent: str = "", skip: tuple[str, ...] = (), commented: dict[str, str] | None = None
) -> list[str]:
    """One ``name: value`` line per field of ``cfg``, each after its docstring as comments.
    ``commented``: fields written as a comment (left to the program), with the reason."""
    docs = field_docs(type(cfg))
    lines = []
    for f in dataclasses.fields(cfg):
        if f.name in skip:
            continue
        doc = plain(docs.get(f.name, ""))
        if commented and f.name in commented:
            doc = f"{doc} {commented[f.name]}".strip()
        lines += textwrap.wrap(
            doc,
            WIDTH - len(indent) - 2,
            initial_indent=f"{indent}# ",
            subsequent_indent=f"{indent}# ",
        )
        line = _value_line(f.name, getattr(cfg, f.name))
        lines.append(
            f"{indent}# {line}" if commented and f.name in commented else f"{indent}{line}"
        )
    return lines


def map_yaml() -> str:
    from ipmap.maps.build import MapConfig

    cfg = MapConfig()
    lines = [
        "# ipmap build-cost-map SOURCE -o MAP --config FILE: every map setting, with its",
        "# default. Options given on the command line override the file; keep only what",
        "# you change. The same sections go in a project file's defaults or environments.",
        "",
    ]
    for name in ("terrain", "cost"):
        sub = getattr(cfg, name)
        lines += [f"{name}:", *_fields_yaml(sub, "  "), ""]
    lines.append("fusion:")
    lines += _fields_yaml(
        FusionConfig(),
        "  ",
        commented={
            "voxel_size_m": "Left out, it follows the map: the cost resolution (0.9 x the "
            "resolution for the iplanner cost model)."
        },
    )
    lines += ["", "# The map itself:"]
    lines += _fields_yaml(cfg, "", skip=("terrain", "cost"))
    return "\n".join(lines) + "\n"


def export_yaml() -> str:
    lines = [
        "# ipmap export-dataset SOURCE --map MAP -o DATASET --config FILE: every export",
        "# setting, with its default. Options given on the command line override the file;",
        "# keep only what you change. A project file takes the same fields under export:.",
        "",
    ]
    return "\n".join(lines + _fields_yaml(ExportConfig())) + "\n"


def train_yaml() -> str:
    from ipmap.config import TrainConfig

    lines = [
        "# ipmap train: every training setting (the options of ipmap train, and what a run",
        "# directory's config.json records), with its default.",
        "",
    ]
    return "\n".join(lines + _fields_yaml(TrainConfig())) + "\n"


SHOW = {"map": map_yaml, "export": export_yaml, "train": train_yaml}


@click.group("config", short_help="Every setting with its default, as a config file.")
def config_cmd() -> None:
    """Settings files: 'ipmap config show [map|export|train]' prints every setting with its
    default and meaning (map and export in the form their --config FILE reads; train for
    reference, as its options)."""


@config_cmd.command("show", short_help="Print the default settings as commented YAML.")
@click.argument("which", required=False, type=click.Choice(sorted(SHOW)))
def show_cmd(which: str | None) -> None:
    """Print every setting of WHICH (map: build-cost-map --config; export: export-dataset
    --config; train) with its default, as YAML with each field's meaning as a comment. Without
    WHICH, all three, as separate YAML documents.

    \b
    ipmap config show map > map.yaml       # edit, then: ipmap build-cost-map ... --config map.yaml
    """
    names = [which] if which else ["map", "export", "train"]
    click.echo("---\n".join(SHOW[n]() for n in names), nl=False)


def config_from_file(cls: type, config_file: Path | None, given: dict[str, Any]) -> Any:
    """``cls()`` <- the file's fields <- ``given`` (the options given on the command line)."""
    cfg = cls()
    if config_file is not None:
        cfg = apply_overrides(cfg, load_config_file(config_file), str(config_file))
    return dataclasses.replace(cfg, **given)


__all__ = ["config_cmd", "config_from_file", "export_yaml", "field_docs", "map_yaml", "train_yaml"]
