"""Stage 2: depth frames -> a world voxel cloud (and optionally a TSDF), streaming.

Names are imported from their modules on first use (PEP 562), so that importing
one module of the package does not import the others (and their numpy, scipy,
numba or Open3D)."""

from __future__ import annotations

import importlib
from typing import Any

#: Public name -> the module of this package that defines it.
_EXPORTS: dict[str, str] = {
    "FrameIntegrator": "voxels",
    "FusionResult": "voxels",
    "Progress": "voxels",
    "VoxelTable": "voxels",
    "fuse": "voxels",
    "fuse_tsdf": "voxels",
    "pack_keys": "voxels",
    "remove_outliers": "voxels",
    "unpack_keys": "voxels",
    "voxel_down_sample": "voxels",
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
