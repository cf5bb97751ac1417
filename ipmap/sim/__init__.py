"""Synthetic worlds with known geometry: the demo scene and evaluation worlds.

Names are imported from their modules on first use (PEP 562), so that importing
one module of the package does not import the others (and their numpy, scipy,
numba or Open3D)."""

from __future__ import annotations

import importlib
from typing import Any

#: Public name -> the module of this package that defines it.
_EXPORTS: dict[str, str] = {
    "Box": "synth",
    "Cylinder": "synth",
    "Episode": "world",
    "FreeSpace": "world",
    "SceneSpec": "synth",
    "ShortestPaths": "world",
    "Wedge": "synth",
    "World": "world",
    "WorldConfig": "world",
    "block_scene": "synth",
    "box_footprint": "world",
    "box_sdf": "synth",
    "build_raycasting_scene": "synth",
    "cylinder_sdf": "synth",
    "estimate_floor": "world",
    "line_blocked": "world",
    "load_boxes": "world",
    "load_mesh": "world",
    "load_scene": "world",
    "load_scene_spec": "synth",
    "load_world": "world",
    "make_scene": "synth",
    "path_length": "world",
    "ramp_platform_scene": "synth",
    "render_depth": "synth",
    "sample_episodes": "world",
    "shifted": "synth",
    "signed_distance": "world",
    "stairs_scene": "synth",
    "tour": "world",
    "write_demo_scene": "synth",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        value = getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
