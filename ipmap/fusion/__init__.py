"""Stage 2: depth frames -> a world voxel cloud (and optionally a TSDF), streaming.

Names are imported from their modules on first use (:mod:`ipmap._lazy`)."""

from __future__ import annotations

from ipmap._lazy import lazy_exports

#: Public name -> the module of this package that defines it.
_EXPORTS: dict[str, str] = {
    "FrameIntegrator": "voxels",
    "FusionResult": "voxels",
    "Progress": "voxels",
    "VoxelTable": "voxels",
    "cloud_record": "cloud",
    "cloud_stamp": "cloud",
    "fuse_source": "cloud",
    "fuse": "voxels",
    "fuse_tsdf": "voxels",
    "pack_keys": "voxels",
    "remove_outliers": "voxels",
    "unpack_keys": "voxels",
    "voxel_down_sample": "voxels",
    "write_cloud": "cloud",
}

__all__ = sorted(_EXPORTS)

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
