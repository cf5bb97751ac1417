"""iPlanner's text formats: strict parsing (never ``eval``) and writing.

Lines look like Python list or tuple literals, e.g. ``[1.0, 2.0, 0.5, 0.0, 0.0, 0.0, 1.0]``.
"""

from __future__ import annotations

import math
import os
import re
import shutil
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import numpy as np

from ipmap import _native
from ipmap.atomic import AtomicFolder, replacing
from ipmap.errors import FormatError, InputError
from ipmap.formats._decimal import MAX_VALUE_BYTES
from ipmap.formats.depth_image import DepthFileReader
from ipmap.formats.ply import own_ply_layout, write_ply
from ipmap.frames import ordered_map
from ipmap.geometry.transforms import matrix_to_translation_quat

_NUMBER = re.compile(r"^[+-]?((\d+(\.\d*)?|\.\d+)([eE][+-]?\d+)?|inf|infinity|nan)$", re.IGNORECASE)


def parse_number_line(
    text: str, path: os.PathLike | str, line_no: int, counts: tuple[int, ...]
) -> np.ndarray:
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


def format_text_rows(values: np.ndarray) -> bytes:
    """``values`` (1-D: one per line, or 2-D: one row per line) as the lines ``np.savetxt``
    would write, but with the shortest of 15-17 significant digits that reads back exactly
    (``np.loadtxt`` returns the same doubles), about 5x faster (compiled, see
    :func:`_format_rows`)."""
    return bytes(_format_text_rows(values))


def _format_rows():
    """The compiled formatting pass: C (:mod:`ipmap.formats._ckernels`) where ipmap's install
    built it, else numba's (:mod:`ipmap.formats._text_kernels`, 0.3-0.5 s to load); the same
    bytes either way (see :mod:`ipmap._native`)."""
    from ipmap.formats import _ckernels as C

    if _native.use_c(C.load, "text-map kernels"):
        return C.format_rows
    from ipmap.formats import _text_kernels as K

    return K.format_rows


def _format_text_rows(values: np.ndarray, buf: np.ndarray | None = None) -> memoryview | bytes:
    """:func:`format_text_rows` as a view of the compiled pass's buffer (no copy); ``buf``:
    a uint8 buffer to reuse, when large enough."""
    a = np.asarray(values, dtype=np.float64)
    rows = a.reshape(-1, 1) if a.ndim <= 1 else a.reshape(a.shape[0], int(np.prod(a.shape[1:])))
    a = np.ascontiguousarray(rows)
    need = a.size * MAX_VALUE_BYTES + len(a)
    if buf is None or len(buf) < need:
        buf = np.empty(need, np.uint8)
    n = _format_rows()(a, buf)
    if n >= 0:
        return buf.data[:n]
    # Values beyond 1e+-270 or subnormal: Python's repr (shortest exact) for every row.
    return "".join(" ".join(map(repr, row)) + "\n" for row in a.tolist()).encode("ascii")


def write_text_map(path: Path, values: np.ndarray, chunk_rows: int | None = None) -> None:
    """Write a map for iPlanner's ``np.loadtxt`` (see :func:`format_text_rows`) through a
    temporary file and a rename, a block of rows at a time (by default about 64 k values,
    one 1.6 MB buffer: bounded memory, and cache-resident)."""
    path = Path(path)
    a = np.asarray(values, dtype=np.float64)
    if chunk_rows is None:
        chunk_rows = max(1, 65_536 // max(1, a[0].size if a.ndim > 1 and len(a) else 1))
    buf = None
    with replacing(path) as tmp, open(tmp, "wb") as fh:
        for start in range(0, max(len(a), 1), chunk_rows):
            block = a[start : start + chunk_rows]
            if buf is None and len(a):  # one buffer for every block: no fresh pages
                buf = np.empty(block.size * MAX_VALUE_BYTES + len(block), np.uint8)
            fh.write(_format_text_rows(block, buf) if len(a) else b"")


def _text_rows(values: np.ndarray) -> tuple[memoryview | bytes, np.ndarray]:
    """:func:`format_text_rows` of (N, C) values, with the end offset of each row's line."""
    text = _format_text_rows(values)
    ends = np.flatnonzero(np.frombuffer(text, np.uint8) == ord("\n")) + 1
    return text, ends


def _write_kept_rows(path: Path, rows, keep) -> None:
    """The lines of ``rows`` (a :func:`_text_rows` result, or a future of one) that ``keep``
    (a boolean mask, or a function giving one: computed in this thread) selects, written
    through a temporary file and a rename: the same bytes as :func:`write_text_map` of the
    kept values, one write per run of kept rows."""
    text, ends = rows.result() if hasattr(rows, "result") else rows
    keep = np.asarray(keep() if callable(keep) else keep, dtype=bool)
    if len(keep) != len(ends):
        raise ValueError(f"keep: {len(keep)} rows for {len(ends)} formatted ones")
    starts = np.concatenate([[0], ends[:-1]])
    edges = np.flatnonzero(np.diff(np.concatenate([[0], keep.view(np.int8), [0]])))
    view = memoryview(text)
    with replacing(path) as tmp, open(tmp, "wb") as fh:
        for a, b in zip(edges[0::2], edges[1::2], strict=True):
            fh.write(view[starts[a] : ends[b - 1]])


def write_text_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file and a rename."""
    with replacing(path) as tmp:
        tmp.write_text(text)


def intrinsics_from_numbers(values: np.ndarray) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) from 9 (3x3 K), 12 (3x4 P) or 16 (4x4) row-major numbers."""
    n = len(values)
    cols = {9: 3, 12: 4, 16: 4}[n]
    M = values.reshape(-1, cols)
    return float(M[0, 0]), float(M[1, 1]), float(M[0, 2]), float(M[1, 2])


# -- TrainingData folders (output) -------------------------------------------------------


def depth_as_millimetres(depth: np.ndarray, camera) -> np.ndarray:
    """Raw depth as iPlanner's uint16 millimetres; invalid or beyond 65.535 m becomes 0."""
    if depth.dtype == np.uint16 and camera.depth_scale_m == 0.001:
        return depth
    mm = np.round(camera.depth_to_metres(depth) * 1000.0)
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(mm) & (mm > 0) & (mm <= 65535)
    return np.where(ok, mm, 0).astype(np.uint16)


def write_pose_files(
    folder: Path,
    T_world_base: np.ndarray,
    T_base_cam: np.ndarray,
    camera,
    intrinsic_numbers: int = 16,
) -> None:
    """The text files of an iPlanner environment folder: ``odom_ground_truth.txt`` (one base
    pose per frame), ``camera_extrinsic.txt`` and ``depth_intrinsic.txt`` (12 numbers: ROS
    CameraInfo.P; 16: 4x4, as iPlanner's TrainingData has it)."""

    folder = Path(folder)
    t_all, q_all = matrix_to_translation_quat(T_world_base)  # one call for every pose
    odom = [format_list_line([*t, *q]) for t, q in zip(t_all, q_all, strict=True)]
    write_text_atomic(folder / "odom_ground_truth.txt", "".join(odom))
    t, q = matrix_to_translation_quat(T_base_cam)
    write_text_atomic(folder / "camera_extrinsic.txt", format_list_line([*q, *t]))
    K = [camera.fx, 0.0, camera.cx, 0.0, 0.0, camera.fy, camera.cy, 0.0, 0.0, 0.0, 1.0, 0.0]
    if intrinsic_numbers == 16:
        K += [0.0, 0.0, 0.0, 1.0]
    write_text_atomic(folder / "depth_intrinsic.txt", format_list_line(K))


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def is_millimetre_png(path: str | os.PathLike, size: tuple[int, int]) -> bool:
    """Whether ``path`` is a PNG of 16-bit grey pixels of ``size`` (width, height), from its
    header alone: what iPlanner's depth folder holds, so it can be copied as bytes."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(26)
    except OSError:
        return False
    if len(head) < 26 or head[:8] != _PNG_SIGNATURE or head[12:16] != b"IHDR":
        return False
    width, height = int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
    return (width, height) == tuple(size) and head[24] == 16 and head[25] == 0


def _millimetre_png_files(seq) -> list[str] | None:
    """The source files of ``seq``'s frames when every one is already a 16-bit millimetre
    PNG that decodes to exactly what ipmap would write (no invalid-value remapping, scale
    1 mm); None otherwise."""

    reader = seq.read_depth
    if (
        not isinstance(reader, DepthFileReader)
        or reader.invalid_value is not None
        or seq.camera.depth_scale_m != 0.001
        or tuple(reader.size) != (seq.camera.width, seq.camera.height)
    ):
        return None
    files = [reader.files[int(i)] for i in seq.source_indices]
    if not all(f.lower().endswith(".png") and is_millimetre_png(f, reader.size) for f in files):
        return None
    return files


def _link_or_copy(src: str | os.PathLike, dst: Path) -> None:
    """Hard-link ``src`` as ``dst`` where the file system allows it, else copy the bytes.
    (Output folders are replaced by renaming, never rewritten in place, so the link never
    lets ipmap change the source.)"""

    try:
        os.link(src, dst)
    except OSError:
        try:
            shutil.copyfile(src, dst)
        except OSError as exc:
            raise InputError(f"{dst}: cannot copy {src} ({exc.strerror or exc})") from None


def write_frames(folder: Path, seq, progress=None, workers: int = 2) -> dict:
    """Write ``seq`` as the frame part of an iPlanner environment folder: ``depth/<i>.png``
    (mm), ``odom_ground_truth.txt``, ``camera_extrinsic.txt``, ``depth_intrinsic.txt`` (4x4).

    Base poses and extrinsic are written when the source knows them, otherwise the camera
    poses with an identity extrinsic (iPlanner composes the two, so the camera is right).
    Depth files that already are 16-bit millimetre PNGs are hard-linked (or copied), not
    decoded and encoded again."""
    import cv2

    folder = Path(folder)
    (folder / "depth").mkdir(parents=True, exist_ok=True)
    with_base = seq.T_world_base is not None and seq.T_base_cam is not None
    T_base, T_ext = (
        (seq.T_world_base, seq.T_base_cam) if with_base else (seq.T_world_cam, np.eye(4))
    )

    files = _millimetre_png_files(seq)
    if files is not None:
        for i, src in enumerate(files):
            _link_or_copy(src, folder / "depth" / f"{i}.png")
            if progress is not None:
                progress.update(1)
    else:

        def write(item: tuple[int, np.ndarray]) -> None:
            i, depth = item
            path = folder / "depth" / f"{i}.png"
            if not cv2.imwrite(str(path), depth_as_millimetres(depth, seq.camera)):
                raise InputError(f"{path}: cannot write depth image")

        for _ in ordered_map(write, enumerate(seq.iter_depth()), workers, 2 * workers):
            if progress is not None:
                progress.update(1)
    write_pose_files(folder, T_base, T_ext, seq.camera, intrinsic_numbers=16)
    return {
        "frames": len(seq),
        "base_poses": "base"
        if with_base
        else "camera poses (identity extrinsic): the source has no base frame",
    }


def write_training_folder(
    out: Path,
    seq,
    cost_map,
    cloud_points: np.ndarray,
    map_points: np.ndarray,
    name: str = "tsdf1",
    clear_distance_m: float = 1.0,
    progress=None,
    cloud_file: Path | None = None,
) -> Path:
    """Write an iPlanner TrainingData environment folder its trainer loads unchanged.

    ``seq`` gives depth images and poses (see :func:`write_frames`); ``cost_map`` gives the
    cost and ground layers. ``cloud_file``: a PLY already holding ``cloud_points`` (the
    map's ``cloud.ply``), hard-linked or copied instead of written again when it is in
    ipmap's own layout with as many points. The folder is assembled under a temporary name
    and renamed (see :class:`TrainingFolderWriter`, which lets the frames be written while
    the map is still being built).
    """
    with TrainingFolderWriter(out, seq, name, progress) as writer:
        writer.write_maps(cost_map, cloud_points, map_points, clear_distance_m, cloud_file)
    return Path(out)


class TrainingFolderWriter:
    """An iPlanner TrainingData environment folder, written in two steps under a temporary
    name: entering starts writing the frame part (:func:`write_frames`: depth images and
    poses, which do not depend on the map) in a background thread; :meth:`write_maps` adds
    the map files; leaving renames the folder into place, or removes it on an error."""

    def __init__(self, out: Path, seq, name: str = "tsdf1", progress=None) -> None:
        self.out, self.seq, self.name, self.progress = Path(out), seq, name, progress
        self._atomic = AtomicFolder(self.out)
        self._complete = False
        self._cloud_rows: Future | None = None

    def __enter__(self) -> TrainingFolderWriter:
        self.tmp = self._atomic.__enter__()
        try:
            for sub in ("data", "cloud", "params"):
                (self.tmp / "maps" / sub).mkdir(parents=True)
            # The frames (hard links, pose text), then the text maps (a compiled pass that
            # releases the GIL), are written by one thread while the caller works on: more
            # threads only queue for the GIL and slow the caller down.
            self._pool = ThreadPoolExecutor(1)
            self._frames = self._pool.submit(write_frames, self.tmp, self.seq, self.progress)
        except BaseException as exc:
            self._atomic.__exit__(type(exc), exc, exc.__traceback__)
            raise
        return self

    def write_maps(
        self,
        cost_map,
        cloud_points: np.ndarray,
        map_points: np.ndarray,
        clear_distance_m: float = 1.0,
        cloud_file: Path | None = None,
    ) -> None:
        """The map part: text maps (cloud, cost, ground), ``cloud.ply``, the parameters;
        returns once the frames are written too."""
        self.start_maps(cost_map, map_points)
        self.finish(cloud_points, clear_distance_m, cloud_file)

    def format_cloud(self, points: np.ndarray) -> None:
        """Start formatting the text rows of every point of the cloud in the background,
        before the map exists: :meth:`start_maps` then writes the rows its ``keep`` mask
        selects. The cloud's text is most of the text maps' work (0.1 s for 0.6 M points),
        and this moves it from the end, when map.h5 and the preview keep both cores busy,
        to the map build, which leaves one mostly idle."""
        self._cloud_rows = self._pool.submit(_text_rows, points)

    def start_maps(self, cost_map, map_points: np.ndarray | None = None, keep=None) -> None:
        """Start writing the text maps (cloud, cost, ground) in the background: the cloud is
        ``map_points``, or the rows ``keep`` selects of the points given to
        :meth:`format_cloud` (a boolean mask, or a function the background thread calls for
        it)."""
        tmp, name = self.tmp, self.name
        self._grid = cost_map.grid
        cloud_path = tmp / "maps" / "cloud" / f"{name}_cloud.txt"
        if keep is not None:
            if self._cloud_rows is None:
                raise ValueError("start_maps: keep needs format_cloud first")
            cloud = self._pool.submit(_write_kept_rows, cloud_path, self._cloud_rows, keep)
        elif map_points is not None:
            cloud = self._pool.submit(write_text_map, cloud_path, map_points)
        else:
            raise ValueError("start_maps: give map_points, or keep after format_cloud")
        self._maps = [cloud] + [
            self._pool.submit(write_text_map, tmp / "maps" / "data" / f"{name}_{kind}.txt", values)
            for kind, values in (
                ("map", cost_map.layer("cost")),
                ("ground", cost_map.layer("ground_height")),
            )
        ]

    def finish(
        self,
        cloud_points: np.ndarray,
        clear_distance_m: float = 1.0,
        cloud_file: Path | None = None,
    ) -> None:
        """``cloud.ply`` and the parameters, after :meth:`start_maps`; returns once every
        file is written."""

        tmp, name = self.tmp, self.name
        layout = own_ply_layout(cloud_file) if cloud_file is not None else None
        if cloud_file is not None and layout is not None and layout[0] == len(cloud_points):
            _link_or_copy(cloud_file, tmp / "cloud.ply")
        else:
            write_ply(tmp / "cloud.ply", cloud_points)
        g = self._grid
        (tmp / "maps" / "params" / f"{name}_param.txt").write_text(
            "".join(
                f"{v!r}\n"
                for v in (
                    float(g.resolution_m),
                    float(g.origin_xy[0]),
                    float(g.origin_xy[1]),
                    float(clear_distance_m),
                )
            )
        )
        self._frames.result()
        for job in self._maps:
            job.result()
        self._complete = True

    def __exit__(self, exc_type, exc, tb) -> None:
        # every thread is done (or its queued work dropped) before the folder is renamed
        # or removed
        self._pool.shutdown(wait=True, cancel_futures=True)
        if exc_type is None and not self._complete:  # a caller's mistake: never rename it
            exc = RuntimeError(f"{self.out}: left before its map files were written")
            self._atomic.__exit__(RuntimeError, exc, None)
            raise exc
        self._atomic.__exit__(exc_type, exc, tb)


def read_training_maps(folder: Path, name: str = "tsdf1") -> dict:
    """Parse an iPlanner TrainingData folder's map files back (cost, ground, cloud, params)."""
    folder = Path(folder)
    params = read_number_lines(folder / "maps" / "params" / f"{name}_param.txt", (1,)).ravel()
    if len(params) != 4:
        raise FormatError(f"{folder}/maps/params/{name}_param.txt: expected 4 lines")

    def load(p: Path) -> np.ndarray:
        try:
            return np.loadtxt(p, ndmin=2)
        except (OSError, ValueError) as exc:
            raise FormatError(f"{p}: {exc}") from None

    return {
        "cost": load(folder / "maps" / "data" / f"{name}_map.txt"),
        "ground": load(folder / "maps" / "data" / f"{name}_ground.txt"),
        "cloud": load(folder / "maps" / "cloud" / f"{name}_cloud.txt"),
        "voxel_m": params[0],
        "start_xy": params[1:3],
        "clear_m": params[3],
    }
