"""Camera models and rigid transforms: the geometry every stage shares.

Names are imported from their modules on first use (:mod:`ipmap._lazy`)."""

from __future__ import annotations

from ipmap._lazy import lazy_exports

#: Public name -> the module of this package that defines it.
_EXPORTS: dict[str, str] = {
    "Camera": "camera",
    "column_bounds": "bounds",
    "interpolate_poses": "transforms",
    "invert": "transforms",
    "matrix_to_translation_quat": "transforms",
    "orthonormalize": "transforms",
    "pose_matrix": "transforms",
    "quat_is_unit": "transforms",
    "rotation_angle": "transforms",
    "rotation_error": "transforms",
    "transform_points": "camera",
}

__all__ = sorted(_EXPORTS)

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
