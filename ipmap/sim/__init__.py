"""Synthetic worlds with known geometry: the demo scene and evaluation worlds.

Names are imported from their modules on first use (:mod:`ipmap._lazy`)."""

from __future__ import annotations

from ipmap._lazy import lazy_exports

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

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
