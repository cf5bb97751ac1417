"""Point clouds as PLY files: ipmap's own binary layout written and read directly with
numpy (at the speed of the disk), any other PLY through Open3D after a size check."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ipmap.atomic import replacing
from ipmap.errors import DataError, InputError

#: The header ipmap writes (as Open3D does, less its comment): x, y, z as little-endian doubles.
_PLY_HEADER = (
    "ply\nformat binary_little_endian 1.0\ncomment written by ipmap\n"
    "element vertex {n}\nproperty double x\nproperty double y\nproperty double z\n"
    "end_header\n"
)


def write_ply(path, points: np.ndarray) -> None:
    """Write points as a binary PLY (x, y, z doubles), atomically (temp name, then rename).

    Written directly from the array (no Open3D round trip): the bytes go out at the speed of
    the disk."""

    path = Path(path)
    if len(points) == 0:
        raise DataError(f"{path}: no points to write (all depth invalid or out of range?)")
    pts = np.ascontiguousarray(points, dtype="<f8").reshape(-1, 3)
    try:
        with replacing(path, keep_suffix=True) as tmp, open(tmp, "wb") as fh:
            fh.write(_PLY_HEADER.format(n=len(pts)).encode("ascii"))
            fh.write(pts.data.cast("B"))
    except OSError as exc:
        raise DataError(f"{path}: cannot write the PLY ({exc.strerror or exc})") from None


def own_ply_layout(path) -> tuple[int, int] | None:
    """(vertex count, data offset) of a PLY in exactly the layout :func:`write_ply` (or
    Open3D) writes: one vertex element of x, y, z little-endian doubles, the data complete;
    None for any other file."""

    try:
        with open(path, "rb") as fh:
            head = fh.read(512)
    except OSError:
        return None
    end = head.find(b"end_header\n")
    if end < 0:
        return None
    lines = [
        ln
        for ln in head[:end].decode("ascii", "replace").split("\n")
        if ln and not ln.startswith("comment")
    ]
    want = [
        "ply",
        "format binary_little_endian 1.0",
        None,
        "property double x",
        "property double y",
        "property double z",
    ]
    if len(lines) != len(want) or any(
        w is not None and ln != w for ln, w in zip(lines, want, strict=True)
    ):
        return None
    parts = lines[2].split()
    if len(parts) != 3 or parts[:2] != ["element", "vertex"] or not parts[2].isdigit():
        return None
    n, offset = int(parts[2]), end + len(b"end_header\n")
    if os.path.getsize(path) != offset + 24 * n:
        return None  # truncated or trailing data: let Open3D's reader judge it
    return n, offset


def _read_own_ply(path) -> np.ndarray | None:
    """The points of a PLY in :func:`own_ply_layout`, read without Open3D; else None."""
    layout = own_ply_layout(path)
    if layout is None:
        return None
    n, offset = layout
    with open(path, "rb") as fh:
        fh.seek(offset)
        pts = np.fromfile(fh, dtype="<f8", count=3 * n)
    return pts.reshape(n, 3).astype(np.float64, copy=False)


#: Byte sizes of the PLY scalar types.
_PLY_SIZES = {
    "char": 1,
    "int8": 1,
    "uchar": 1,
    "uint8": 1,
    "short": 2,
    "int16": 2,
    "ushort": 2,
    "uint16": 2,
    "int": 4,
    "int32": 4,
    "uint": 4,
    "uint32": 4,
    "float": 4,
    "float32": 4,
    "double": 8,
    "float64": 8,
}
#: A header longer than this is not a point cloud's.
_PLY_MAX_HEADER = 64 * 1024


def check_ply_body(path) -> None:
    """Parse a PLY header (ascii, binary little or big endian: elements, counts, property
    types) and check the body holds every declared vertex, before any reader sees the file:
    Open3D reads a truncated file's missing points as garbage. InputError naming the file."""

    with open(path, "rb") as fh:
        head = fh.read(_PLY_MAX_HEADER)
    end = head.find(b"end_header")
    nl = head.find(b"\n", end) if end >= 0 else -1
    if nl < 0:
        raise InputError(
            f"{path}: PLY header has no end_header line in its first {_PLY_MAX_HEADER // 1024} KB"
        )
    offset = nl + 1
    fmt = None
    elements: list[list] = []  # [name, count, row bytes or None (has a list property)]
    for raw in head[:end].decode("ascii", "replace").replace("\r", "").split("\n")[1:]:
        parts = raw.split()
        if not parts or parts[0] in ("comment", "obj_info"):
            continue
        if parts[0] == "format" and len(parts) == 3:
            fmt = parts[1]
        elif parts[0] == "element" and len(parts) == 3 and parts[2].isdigit():
            elements.append([parts[1], int(parts[2]), 0])
        elif parts[0] == "property" and elements and len(parts) in (3, 5):
            size = None if parts[1] == "list" else _PLY_SIZES.get(parts[1])
            if parts[1] != "list" and size is None:
                raise InputError(f"{path}: PLY property type {parts[1]!r} unknown")
            e = elements[-1]
            e[2] = None if size is None or e[2] is None else e[2] + size
        else:
            raise InputError(f"{path}: PLY header line {raw.strip()[:60]!r} not understood")
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise InputError(f"{path}: PLY format {fmt!r} is not ascii or binary")
    vertex = next((i for i, e in enumerate(elements) if e[0] == "vertex"), None)
    if vertex is None:
        raise InputError(f"{path}: PLY header declares no vertex element")
    n = elements[vertex][1]
    if fmt == "ascii":
        lines, last = 0, b"\n"
        with open(path, "rb") as fh:  # counted in blocks: one row per line
            fh.seek(offset)
            while block := fh.read(1 << 24):
                lines, last = lines + block.count(b"\n"), block[-1:]
        lines += last != b"\n"
        have = lines - sum(e[1] for e in elements[:vertex])
    else:
        before = elements[:vertex]
        row = elements[vertex][2]
        if row is None or any(e[2] is None for e in before):
            return  # rows of variable length before or in the vertices: cannot size them
        body = os.path.getsize(path) - offset - sum(e[1] * e[2] for e in before)
        have = body // row if row else n
    if have < n:
        raise InputError(f"{path}: truncated ({max(have, 0)} of {n} vertices)")


def read_ply(path) -> np.ndarray:
    """Points (N, 3) float64 of a PLY file; a clear error when unreadable or empty. Files
    in ipmap's own layout are read directly, any other PLY through Open3D."""

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: file not found")
    with open(path, "rb") as fh:
        if fh.read(3) != b"ply":
            raise InputError(f"{path}: not a PLY file")
    pts = _read_own_ply(path)
    if pts is None:
        from ipmap._o3d import o3d as _load_o3d

        check_ply_body(path)

        pcd = _load_o3d().io.read_point_cloud(str(path), format="ply")
        pts = np.asarray(pcd.points, dtype=np.float64)
    if len(pts) == 0:
        raise InputError(f"{path}: PLY holds no points (or could not be parsed)")
    finite = np.all(np.isfinite(pts), axis=1)
    if not finite.any():
        raise InputError(f"{path}: PLY holds no points with finite coordinates")
    if not finite.all():  # refused, not dropped: such a cloud is damaged, not just noisy
        raise InputError(
            f"{path}: {int((~finite).sum())} of {len(pts)} points have "
            f"non-finite coordinates (NaN or infinity)"
        )
    return pts


__all__ = ["check_ply_body", "own_ply_layout", "read_ply", "write_ply"]
