"""The on-disk layout of an ipmap dataset (schema version 1).

    DATASET_DIR/
      manifest.json                     environments, shards, counts, SHA-256s, config
      envs/<name>/env.h5                map, camera, per-frame index, samples, split
      envs/<name>/shard-00000.h5 ...    depth (uint16 mm, one chunk per frame) + frame poses

Every file is written under a temporary name and renamed when complete; the manifest is
rewritten (atomically) after an environment's folder is complete, so a file that is not
listed in the manifest is never part of the dataset.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

from ipmap.errors import ConfigError, InputError

SCHEMA = "ipmap.dataset"
SCHEMA_VERSION = 1
MANIFEST = "manifest.json"
ENVS = "envs"
ENV_FILE = "env.h5"
DEPTH_SCALE_M = 0.001
NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,127}$")

#: Depth compressions: name -> how to build the h5py filter arguments. ``zstd`` and ``lz4``
#: are standard registered HDF5 filters (32015, 32004) from hdf5plugin; a reader outside
#: ipmap needs ``import hdf5plugin`` before h5py can decompress them.
COMPRESSIONS = ("zstd", "lz4", "lzf", "gzip", "none")


def h5py_filters():
    """h5py, with the zstd / lz4 filters registered (import before reading shards)."""
    import h5py
    import hdf5plugin  # noqa: F401  (registers the filters on import)

    return h5py


def compression_args(name: str) -> dict:
    import hdf5plugin

    if name == "zstd":
        return dict(hdf5plugin.Zstd(clevel=1))
    if name == "lz4":
        return dict(hdf5plugin.LZ4())
    if name == "lzf":
        return {"compression": "lzf", "shuffle": True}
    if name == "gzip":
        return {"compression": "gzip", "compression_opts": 4, "shuffle": True}
    if name == "none":
        return {}
    raise ConfigError(f"compression must be one of {', '.join(COMPRESSIONS)}, got {name!r}")


def shard_name(i: int) -> str:
    return f"shard-{i:05d}.h5"


def check_env_name(name: str) -> str:
    if not NAME_RE.match(name):
        raise ConfigError(f"environment name {name!r}: use letters, digits, '_', '-', '.' "
                          f"(starting with a letter or digit)")
    return name


def read_manifest(root: Path) -> dict:
    path = Path(root) / MANIFEST
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"{root}: not an ipmap dataset (no {MANIFEST})") from None
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: unreadable manifest ({exc})") from None
    if not isinstance(data, dict) or data.get("schema") != SCHEMA:
        raise InputError(f"{path}: not an ipmap dataset manifest")
    if data.get("schema_version") != SCHEMA_VERSION:
        raise InputError(f"{path}: schema version {data.get('schema_version')} is not "
                         f"{SCHEMA_VERSION} (written by ipmap {data.get('ipmap_version')})")
    if not isinstance(data.get("environments"), list):
        raise InputError(f"{path}: manifest has no environment list")
    return data


__all__ = ["COMPRESSIONS", "DEPTH_SCALE_M", "ENVS", "ENV_FILE", "MANIFEST", "SCHEMA",
           "SCHEMA_VERSION", "check_env_name", "compression_args", "h5py_filters",
           "read_manifest", "shard_name"]
