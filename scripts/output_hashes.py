"""SHA-256 of every file under a folder, for comparing two runs' outputs byte for byte.

    python scripts/output_hashes.py DIR > hashes.txt     # then: diff before.txt after.txt

JSON files are hashed without the keys that differ between any two runs of the same code:
``seconds`` (timings) and ``fingerprint`` (a cloud sidecar's key, which includes the source
folder's modification time). Every other file is hashed as it is.
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

RUN_DEPENDENT = {"seconds", "fingerprint"}


def _strip(obj: object) -> object:
    if isinstance(obj, dict):
        return {k: _strip(v) for k, v in obj.items() if k not in RUN_DEPENDENT}
    if isinstance(obj, list):
        return [_strip(v) for v in obj]
    return obj


def file_hash(path: Path) -> str:
    data = path.read_bytes()
    if path.suffix == ".json":
        try:
            data = json.dumps(_strip(json.loads(data)), sort_keys=True).encode()
        except ValueError:
            pass
    return hashlib.sha256(data).hexdigest()


def main() -> None:
    root = Path(sys.argv[1])
    for p in sorted(q for q in root.rglob("*") if q.is_file()):
        print(f"{file_hash(p)}  {p.relative_to(root)}")


if __name__ == "__main__":
    main()
