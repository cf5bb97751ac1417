"""Later pipeline stages the demo runs, as each becomes available."""

from __future__ import annotations

from pathlib import Path


def run_later_stages(output: Path, scene_dir: Path) -> None:
    return None
