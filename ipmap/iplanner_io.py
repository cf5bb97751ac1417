"""iPlanner's text formats: strict parsing (never ``eval``) and writing.

Lines look like Python list or tuple literals, e.g. ``[1.0, 2.0, 0.5, 0.0, 0.0, 0.0, 1.0]``.
"""

from __future__ import annotations

import math
import os
import re
from pathlib import Path

import numpy as np

from ipmap.errors import FormatError, InputError

_NUMBER = re.compile(r"^[+-]?((\d+(\.\d*)?|\.\d+)([eE][+-]?\d+)?|inf|infinity|nan)$", re.IGNORECASE)


def parse_number_line(text: str, path: os.PathLike | str, line_no: int,
                      counts: tuple[int, ...]) -> np.ndarray:
    """Parse ``[a, b, ...]`` / ``(a, b, ...)`` / ``a b ...`` into floats.

    Raises FormatError naming ``path:line_no`` unless there are exactly one of ``counts``
    finite numbers.
    """
    s = text.strip()
    if s[:1] in "[(" and s[-1:] in "])":
        if (s[0] == "[") != (s[-1] == "]"):
            raise FormatError(f"{path}:{line_no}: mismatched brackets in {s[:60]!r}")
        s = s[1:-1]
    parts = [p for p in re.split(r"[,\s]+", s.strip()) if p]
    want = " or ".join(str(c) for c in counts)
    if len(parts) not in counts:
        raise FormatError(f"{path}:{line_no}: expected {want} numbers, found {len(parts)}")
    values = []
    for p in parts:
        if not _NUMBER.match(p):
            raise FormatError(f"{path}:{line_no}: {p!r} is not a number")
        v = float(p)
        if not math.isfinite(v):
            raise FormatError(f"{path}:{line_no}: non-finite value {p!r}")
        values.append(v)
    return np.array(values, dtype=np.float64)


def read_text(path: Path) -> str:
    try:
        return path.read_text()
    except FileNotFoundError:
        raise InputError(f"{path}: file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read ({exc.__class__.__name__}: {exc})") from None


def read_number_lines(path: Path, counts: tuple[int, ...]) -> np.ndarray:
    """Every non-empty line of ``path`` as one row of numbers (all rows the same count)."""
    rows = []
    for no, line in enumerate(read_text(path).splitlines(), start=1):
        if line.strip() and not line.lstrip().startswith("#"):
            rows.append(parse_number_line(line, path, no, counts))
    if not rows:
        raise FormatError(f"{path}: no data lines")
    if len({len(r) for r in rows}) > 1:
        raise FormatError(f"{path}: lines have different numbers of values")
    return np.stack(rows)


def read_single_line(path: Path, counts: tuple[int, ...]) -> np.ndarray:
    rows = read_number_lines(path, counts)
    if len(rows) != 1:
        raise FormatError(f"{path}: expected one line, found {len(rows)}")
    return rows[0]


def format_list_line(values) -> str:
    """A Python list literal with full float precision (``repr``) and a newline."""
    return "[" + ", ".join(repr(float(v)) for v in values) + "]\n"


def write_text_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file and a rename."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def intrinsics_from_numbers(values: np.ndarray) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) from 9 (3x3 K), 12 (3x4 P) or 16 (4x4) row-major numbers."""
    n = len(values)
    cols = {9: 3, 12: 4, 16: 4}[n]
    M = values.reshape(-1, cols)
    return float(M[0, 0]), float(M[1, 1]), float(M[0, 2]), float(M[1, 2])
