"""Content hashes: of files (streamed SHA-256) and of settings (canonical JSON).

The one mechanism behind every checksum and cache ipmap keeps: the dataset manifest's shard
and environment checksums, a fused cloud's sidecar (which ties it to its source and config),
and a project build's stamps (inputs and settings of each environment).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any


def file_sha256(path: Path | str, block: int = 1 << 20) -> str:
    """SHA-256 of a file's bytes, read in blocks (bounded memory for any file size)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(block):
            h.update(chunk)
    return h.hexdigest()


def content_key(obj: Any) -> str:
    """SHA-256 of ``obj`` as canonical JSON (sorted keys; other types by ``str``): equal
    settings give equal keys in any process and on any machine."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


__all__ = ["content_key", "file_sha256"]
