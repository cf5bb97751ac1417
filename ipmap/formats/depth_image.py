"""Reading depth images with clear errors: 16-bit greyscale PNGs by ipmap's fast reader
(:mod:`ipmap.formats.png16`), everything else (and every file it does not take) by OpenCV."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ipmap.errors import FormatError, InputError
from ipmap.formats.png16 import decode_png16, png_size


def decode_bytes(blob: bytes) -> np.ndarray | None:
    """An encoded image's pixels as stored (16-bit PNGs by ipmap's reader, the rest by
    OpenCV), or None where it does not decode; FormatError for a 16-bit PNG that is corrupt
    (see :func:`ipmap.formats.png16.decode_png16`)."""
    data = decode_png16(blob)
    if data is not None:
        return data
    try:
        return cv2.imdecode(np.frombuffer(blob, np.uint8), cv2.IMREAD_UNCHANGED)
    except cv2.error:
        return None


def read_depth_image(path: Path, size: tuple[int, int] | None = None) -> np.ndarray:
    """Read a single-channel 16-bit (or float) depth image; ``size`` is (width, height)."""
    try:
        with open(path, "rb") as f:
            blob = f.read()
    except FileNotFoundError:
        raise InputError(f"{path}: depth image not found") from None
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror or exc})") from None
    declared = png_size(blob)
    if size is not None and declared is not None and declared != tuple(size):
        # before decoding: a header claiming a huge image costs nothing to refuse
        raise InputError(
            f"{path}: image is {declared[0]}x{declared[1]}, expected {size[0]}x{size[1]}"
        )
    try:
        data = decode_bytes(blob)
    except FormatError as exc:
        raise InputError(f"{path}: {exc}") from None
    if data is None:
        raise InputError(f"{path}: not a readable image")
    if data.ndim != 2:
        raise InputError(f"{path}: depth image has {data.shape[2]} channels, expected 1")
    if data.dtype == np.uint8:
        raise InputError(f"{path}: 8-bit image; depth must be 16-bit (uint16) or float")
    if data.dtype not in (np.uint16, np.float32):
        raise InputError(f"{path}: unsupported depth pixel type {data.dtype}")
    if size is not None and (data.shape[1], data.shape[0]) != tuple(size):
        raise InputError(
            f"{path}: image is {data.shape[1]}x{data.shape[0]}, expected {size[0]}x{size[1]}"
        )
    return data


@dataclass(frozen=True)
class DepthFileReader:
    """Reads source frame ``i``'s depth image from its own file, checking its size.

    A plain picklable object (not a closure), so that worker processes can be handed the
    reader of a folder source and decode its frames themselves.
    """

    files: tuple[str, ...]
    """Depth image path of each source frame."""
    size: tuple[int, int]
    """Expected (width, height)."""
    invalid_value: int | None = None
    """A raw value that marks missing depth (7-Scenes: 65535); read as 0."""

    def __call__(self, i: int) -> np.ndarray:
        depth = read_depth_image(Path(self.files[i]), self.size)
        if self.invalid_value is not None and depth.dtype == np.uint16:
            depth[depth == self.invalid_value] = 0
        return depth


def write_depth_png(path: Path, depth: np.ndarray) -> None:
    """Write a uint16 depth image as PNG."""
    if depth.dtype != np.uint16:
        raise ValueError("write_depth_png expects uint16")
    if not cv2.imwrite(str(path), depth):
        raise InputError(f"{path}: cannot write image")
