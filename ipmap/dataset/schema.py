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
from pathlib import Path, PurePosixPath

from ipmap.atomic import is_temp_name
from ipmap.errors import ConfigError, InputError

SCHEMA = "ipmap.dataset"
SCHEMA_VERSION = 1
MANIFEST = "manifest.json"
ENVS = "envs"
ENV_FILE = "env.h5"
DEPTH_SCALE_M = 0.001
#: The one grammar of environment names (CLI, project files, manifests): they become folder
#: names, so no separators, no leading dot, no control characters, at most 64 characters.
NAME_PATTERN = r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}"
NAME_RE = re.compile(NAME_PATTERN)
#: A manifest larger than this is not one ipmap wrote (a million environments is ~2 GB).
MAX_MANIFEST_BYTES = 256 * 1024**2
#: Counts above this are not real (frames, bytes): refuse rather than allocate.
MAX_COUNT = 2**48
_SHA256 = re.compile(r"[0-9a-f]{64}")
#: How an export samples goals (``ExportConfig.goals``); recorded in the manifest and env.h5.
GOAL_KINDS = ("iplanner", "costmap")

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


def check_env_name(name: object, origin: str | None = None) -> str:
    """``name`` when it follows :data:`NAME_PATTERN`, else a ConfigError (naming ``origin``)."""
    if not isinstance(name, str) or not NAME_RE.fullmatch(name):
        where = f"{origin}: " if origin else ""
        raise ConfigError(
            f"{where}environment name {short_repr(name)}: use 1 to 64 letters, "
            f"digits, '_', '-', '.' (starting with a letter or digit)"
        )
    return name


def short_repr(value: object, limit: int = 80) -> str:
    """``repr`` for error messages, bounded in size and in the work it takes (a hostile file's
    value may be huge or deeply nested)."""
    import reprlib

    r = reprlib.Repr()
    r.maxlevel, r.maxstring, r.maxother, r.maxlist, r.maxdict = 3, limit, limit, 6, 6
    r.maxtuple = r.maxset = 6
    try:
        text = r.repr(value)
    except Exception:  # a repr that fails is still worth a message
        text = f"<{type(value).__name__}>"
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _int(v: object) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and 0 <= v <= MAX_COUNT


def check_member(root: Path, rel: object, folder: str, where: str) -> Path:
    """The path of a file a manifest lists, which must lie in the dataset folder ``root``
    under ``folder`` (``envs/<name>``): a relative POSIX path without ``..``, that no symlink
    leads out of. Raises InputError naming ``where``."""
    if not isinstance(rel, str) or not rel:
        raise InputError(f"{where}: expected a file path, got {short_repr(rel)}")
    pure = PurePosixPath(rel)
    if (
        pure.is_absolute()
        or "\\" in rel
        or ".." in pure.parts
        or "" in rel.split("/")
        or any(ord(c) < 32 for c in rel)
        or pure.parent != PurePosixPath(folder)
    ):
        raise InputError(
            f"{where}: path {short_repr(rel)} is not a file of {folder}/ in the dataset"
        )
    path = Path(root) / pure
    base = Path(root).resolve()
    try:
        inside = path.resolve().is_relative_to(base)
    except (OSError, RuntimeError):  # a symlink loop
        inside = False
    if not inside:
        raise InputError(
            f"{path}: leads outside the dataset folder {root} (through a "
            f"symlink); refusing to read it"
        )
    return path


def _check_entry(root: Path, e: object, where: str) -> list[str]:
    """Problems with one environment entry of a manifest (types, ranges, paths)."""
    if not isinstance(e, dict):
        return [f"{where}: expected a mapping, got {short_repr(e)}"]
    out: list[str] = []
    try:
        name = check_env_name(e.get("name"), where)
    except ConfigError as exc:
        return [str(exc)]
    where = f"{where} ({name})"
    folder = f"{ENVS}/{name}"
    for key in ("frames", "env_bytes", "bytes"):
        if (key in e or key == "frames") and not _int(e.get(key)):
            out.append(f"{where}: {key} must be a count, got {short_repr(e.get(key))}")
    if not isinstance(e.get("env_sha256"), str) or not _SHA256.fullmatch(e["env_sha256"]):
        out.append(
            f"{where}: env_sha256 must be 64 hex digits, got {short_repr(e.get('env_sha256'))}"
        )
    try:
        check_member(root, e.get("env_file"), folder, f"{where}: env_file")
    except InputError as exc:
        out.append(str(exc))
    samples = e.get("samples")
    if not isinstance(samples, dict) or not all(_int(samples.get(k)) for k in ("train", "val")):
        out.append(
            f"{where}: samples must be {{train: count, val: count}}, got {short_repr(samples)}"
        )
    size = e.get("image_size")
    if not (isinstance(size, list) and len(size) == 2 and all(_int(v) and v > 0 for v in size)):
        out.append(f"{where}: image_size must be [height, width], got {short_repr(size)}")
    if e.get("goals") not in GOAL_KINDS:
        out.append(
            f"{where}: goals must be one of {', '.join(GOAL_KINDS)}, got "
            f"{short_repr(e.get('goals'))}"
        )
    if "base_kind" in e and not isinstance(e.get("base_kind"), str):
        out.append(f"{where}: base_kind must be a string, got {short_repr(e.get('base_kind'))}")
    shards = e.get("shards")
    if not isinstance(shards, list):
        return [*out, f"{where}: shards must be a list, got {short_repr(shards)}"]
    for i, sh in enumerate(shards):
        w = f"{where}: shards[{i}]"
        if not isinstance(sh, dict):
            out.append(f"{w}: expected a mapping, got {short_repr(sh)}")
            continue
        for key in ("first_frame", "frames", "bytes"):
            if not _int(sh.get(key)):
                out.append(f"{w}: {key} must be a count, got {short_repr(sh.get(key))}")
        if not isinstance(sh.get("sha256"), str) or not _SHA256.fullmatch(sh["sha256"]):
            out.append(f"{w}: sha256 must be 64 hex digits, got {short_repr(sh.get('sha256'))}")
        try:
            check_member(root, sh.get("file"), folder, f"{w}: file")
        except InputError as exc:
            out.append(str(exc))
    if not out and sum(sh["frames"] for sh in shards) != e["frames"]:
        out.append(
            f"{where}: shards hold {sum(sh['frames'] for sh in shards)} frames, "
            f"frames says {e['frames']}"
        )
    return out


def manifest_problems(root: Path, data: object, path: Path, totals: bool = True) -> list[str]:
    """Everything wrong with a parsed manifest's structure (the schema, once): types,
    ranges, names and that every listed file lies inside the dataset folder (``totals``:
    and the totals' types)."""
    if not isinstance(data, dict) or data.get("schema") != SCHEMA:
        return [f"{path}: not an ipmap dataset manifest"]
    if data.get("schema_version") != SCHEMA_VERSION:
        return [
            f"{path}: schema version {short_repr(data.get('schema_version'))} is not "
            f"{SCHEMA_VERSION} (written by ipmap {short_repr(data.get('ipmap_version'))})"
        ]
    envs = data.get("environments")
    if not isinstance(envs, list):
        return [f"{path}: manifest has no environment list"]
    out: list[str] = []
    seen: set[str] = set()
    for i, e in enumerate(envs):
        out += _check_entry(root, e, f"{path}: environments[{i}]")
        name = e.get("name") if isinstance(e, dict) else None
        if isinstance(name, str):
            if name in seen:
                out.append(f"{path}: environment {name!r} is listed twice")
            seen.add(name)
    sums = data.get("totals", {})
    if totals and (not isinstance(sums, dict) or not all(_int(v) for v in sums.values())):
        out.append(f"{path}: totals must be a mapping of counts, got {short_repr(sums)}")
    return out


def _no_constant(name: str):
    raise ValueError(f"{name} is not a number JSON allows")


def parse_manifest(root: Path) -> tuple[object, Path]:
    """The manifest's JSON, parsed with bounds (size, nesting, no NaN / Infinity)."""
    path = Path(root) / MANIFEST
    if path.is_symlink():
        try:
            inside = path.resolve().is_relative_to(Path(root).resolve())
        except (OSError, RuntimeError):  # a symlink loop
            inside = False
        if not inside:
            raise InputError(
                f"{path}: leads outside the dataset folder {root} (through a "
                f"symlink); refusing to read it"
            )
    try:
        with open(path, "rb") as f:
            raw = f.read(MAX_MANIFEST_BYTES + 1)
    except FileNotFoundError:
        raise InputError(f"{root}: not an ipmap dataset (no {MANIFEST})") from None
    except OSError as exc:
        raise InputError(f"{path}: unreadable manifest ({exc.strerror or exc})") from None
    if len(raw) > MAX_MANIFEST_BYTES:
        raise InputError(
            f"{path}: over {MAX_MANIFEST_BYTES // 1024**2} MB, not a manifest ipmap wrote"
        )
    try:
        data = json.loads(raw.decode("utf-8"), parse_constant=_no_constant)
    except RecursionError:
        raise InputError(f"{path}: unreadable manifest (nested too deeply)") from None
    except (ValueError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: unreadable manifest ({short_repr(str(exc), 120)})") from None
    return data, path


def read_manifest(root: Path) -> dict:
    """The manifest of the dataset ``root``, checked against the schema: every reader (validate,
    info, render, :class:`~ipmap.dataset.reader.DatasetReader`, train) goes through here."""
    data, path = parse_manifest(root)
    problems = manifest_problems(Path(root), data, path)
    if problems:
        more = f" (and {len(problems) - 1} more problems)" if len(problems) > 1 else ""
        raise InputError(problems[0] + more)
    return data  # type: ignore[return-value]


def stale_manifest_temps(root: Path) -> list[Path]:
    """Temporary manifests (``.manifest.json.tmp<pid>``) an interrupted write left behind."""

    root = Path(root)
    if not root.is_dir():
        return []
    return sorted(
        p for p in root.iterdir() if is_temp_name(p.name) and p.name.startswith(f".{MANIFEST}")
    )


__all__ = [
    "COMPRESSIONS",
    "DEPTH_SCALE_M",
    "ENVS",
    "ENV_FILE",
    "GOAL_KINDS",
    "MANIFEST",
    "NAME_PATTERN",
    "SCHEMA",
    "SCHEMA_VERSION",
    "check_env_name",
    "check_member",
    "compression_args",
    "h5py_filters",
    "manifest_problems",
    "parse_manifest",
    "read_manifest",
    "shard_name",
    "short_repr",
    "stale_manifest_temps",
]
