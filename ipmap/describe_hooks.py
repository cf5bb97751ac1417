"""Describers of ipmap's own outputs (maps, datasets); None when the path is not one."""

from __future__ import annotations

from pathlib import Path


def describe(path: Path) -> dict | None:
    return None
