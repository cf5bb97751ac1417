"""Reading depth images with clear errors (OpenCV does the decoding)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ipmap.errors import InputError


def read_depth_image(path: Path, size: tuple[int, int] | None = None) -> np.ndarray:
    """Read a single-channel 16-bit (or float) depth image; ``size`` is (width, height)."""
    data = None
    try:
        data = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    except cv2.error:
        data = None
    if data is None:
        if not Path(path).exists():
            raise InputError(f"{path}: depth image not found")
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


def write_depth_png(path: Path, depth: np.ndarray) -> None:
    """Write a uint16 depth image as PNG."""
    if depth.dtype != np.uint16:
        raise ValueError("write_depth_png expects uint16")
    if not cv2.imwrite(str(path), depth):
        raise InputError(f"{path}: cannot write image")
