"""Camera models and rigid transforms: the geometry every stage shares.

Names are imported from their modules on first use (PEP 562), so that importing
one module of the package does not import the others (and their numpy, scipy,
numba or Open3D)."""

from __future__ import annotations

import importlib
from typing import Any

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


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        value = getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
