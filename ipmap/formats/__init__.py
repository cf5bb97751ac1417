"""File formats shared by several stages: depth PNGs, iPlanner's text files, PLY.

Names are imported from their modules on first use (PEP 562), so that importing
one module of the package does not import the others (and their numpy, scipy,
numba or Open3D)."""

from __future__ import annotations

import importlib
from typing import Any

#: Public name -> the module of this package that defines it.
_EXPORTS: dict[str, str] = {
    "DepthFileReader": "depth_image",
    "TrainingFolderWriter": "iplanner_text",
    "check_ply_body": "ply",
    "depth_as_millimetres": "iplanner_text",
    "format_list_line": "iplanner_text",
    "format_text_rows": "iplanner_text",
    "intrinsics_from_numbers": "iplanner_text",
    "is_millimetre_png": "iplanner_text",
    "own_ply_layout": "ply",
    "parse_number_line": "iplanner_text",
    "read_depth_image": "depth_image",
    "read_number_lines": "iplanner_text",
    "read_ply": "ply",
    "read_single_line": "iplanner_text",
    "read_text": "iplanner_text",
    "read_training_maps": "iplanner_text",
    "write_depth_png": "depth_image",
    "write_frames": "iplanner_text",
    "write_ply": "ply",
    "write_pose_files": "iplanner_text",
    "write_text_atomic": "iplanner_text",
    "write_text_map": "iplanner_text",
    "write_training_folder": "iplanner_text",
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
