"""Temporary sibling names: every output is written under one and renamed into place."""

from __future__ import annotations

import os
from pathlib import Path

TEMP_TAG = ".tmp"


def temp_path(path: Path | str, keep_suffix: bool = False) -> Path:
    """A hidden sibling of ``path`` to write before renaming it into place; the process id
    keeps concurrent writers apart. ``keep_suffix`` for writers that choose the format by the
    file extension (OpenCV, Open3D)."""
    path = Path(path)
    if keep_suffix:
        return path.with_name(f".{path.stem}{TEMP_TAG}{os.getpid()}{path.suffix}")
    return path.with_name(f".{path.name}{TEMP_TAG}{os.getpid()}")


def is_temp_name(name: str) -> bool:
    """True for a name :func:`temp_path` makes (a leftover when its writer was killed)."""
    return name.startswith(".") and TEMP_TAG in name


__all__ = ["is_temp_name", "temp_path"]
