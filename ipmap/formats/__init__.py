"""File formats shared by several stages: depth PNGs, iPlanner's text files, PLY.

Names are imported from their modules on first use (:mod:`ipmap._lazy`)."""

from __future__ import annotations

from ipmap._lazy import lazy_exports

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

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
