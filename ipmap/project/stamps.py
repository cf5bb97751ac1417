"""Content hashes of an environment's inputs and settings, and the stamp a build leaves.

A map folder's ``build.json`` records the SHA-256 of every input file together with its size
and modification time. The next build re-hashes only files whose size or time changed (as
git's index does), so an unchanged project is checked with ``stat`` calls alone, and a file
that was touched but not changed still counts as unchanged.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Literal, overload

from ipmap import __version__
from ipmap.cache import content_key, file_sha256

STAMP = "build.json"
STAMP_FORMAT = "ipmap.build"


@overload
def file_table(
    files: list[Path], previous: dict | None = None, hash_changed: Literal[True] = True
) -> dict[str, list]: ...
@overload
def file_table(
    files: list[Path], previous: dict | None = None, hash_changed: bool = True
) -> dict[str, list] | None: ...
def file_table(
    files: list[Path], previous: dict | None = None, hash_changed: bool = True
) -> dict[str, list] | None:
    """``{path: [size, mtime_ns, sha256]}`` of ``files``; hashes are taken over from
    ``previous`` where size and time are the same, and files whose time changed are hashed.
    With ``hash_changed=False`` (the quick "is anything different?" check) returns None as
    soon as a file is new, gone, resized or has other content; a file that was only touched
    still counts as the same, as it does for the build itself."""
    previous = previous or {}
    table: dict[str, list] = {}
    for f in files:
        st = os.stat(f)
        key = str(Path(f).resolve())
        old = previous.get(key)
        if old is not None and old[0] == st.st_size and old[1] == st.st_mtime_ns:
            table[key] = list(old)
        elif not hash_changed and (old is None or old[0] != st.st_size):
            return None  # new or resized: different without reading it
        else:
            digest = file_sha256(Path(f))
            if not hash_changed and old is not None and digest != old[2]:
                return None
            table[key] = [st.st_size, st.st_mtime_ns, digest]
    if not hash_changed and set(table) != set(previous):
        return None
    return table


def inputs_digest(table: dict[str, list], roots: list[Path]) -> str:
    """One hash of the inputs' contents and their names relative to the input paths, so a
    project folder moved elsewhere does not count as changed."""
    bases = [Path(r).resolve() for r in roots]

    def rel(p: str) -> str:
        path = Path(p)
        for i, b in enumerate(bases):
            base = b if b.is_dir() else b.parent
            if path == b or base in path.parents:
                return f"{i}:{path.relative_to(base)}"
        return f"-:{path.name}"

    return content_key(sorted((rel(p), v[2]) for p, v in table.items()))


def map_key(digest: str, map_settings: dict) -> str:
    """What a map depends on: the inputs' contents, the settings and the ipmap version."""
    return content_key({"inputs": digest, "settings": map_settings, "ipmap_version": __version__})


def export_key(map_key_: str, export_settings: dict) -> str:
    return content_key({"map": map_key_, "export": export_settings, "ipmap_version": __version__})


def read_stamp(map_dir: Path) -> dict | None:
    """The stamp of the last successful build in ``map_dir`` (None when absent or unreadable:
    then the map is simply rebuilt)."""
    try:
        stamp = json.loads((Path(map_dir) / STAMP).read_text())
    except (OSError, ValueError, RecursionError):
        return None
    if not isinstance(stamp, dict) or stamp.get("format") != STAMP_FORMAT:
        return None
    return stamp


__all__ = ["STAMP", "export_key", "file_table", "inputs_digest", "map_key", "read_stamp"]
