"""Decoding ROS depth messages (``sensor_msgs/Image``, ``sensor_msgs/CompressedImage``).

Every check names the topic, so a bad message in a long bag can be found.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

from ipmap.errors import BagError, FormatError
from ipmap.formats.depth_image import decode_bytes
from ipmap.formats.png16 import PNG_SIGNATURE

#: Raw encodings that carry depth: (numpy little-endian dtype, metres per unit).
RAW_DEPTH_ENCODINGS = {
    "16uc1": ("<u2", 0.001),
    "mono16": ("<u2", 0.001),
    "32fc1": ("<f4", 1.0),
}
PNG_MAGIC = PNG_SIGNATURE
#: compressed_depth_image_transport prefixes its PNG with a 12-byte ConfigHeader
#: (int32 format, float32 depthQuantA, float32 depthQuantB).
COMPRESSED_DEPTH_HEADER = struct.Struct("<iff")


@dataclass(frozen=True)
class DepthLayout:
    """What a depth topic's images look like (fixed for the whole recording)."""

    width: int
    height: int
    dtype: str
    """``uint16`` (raw units, ``depth_scale_m`` metres each) or ``float32`` (metres)."""
    depth_scale_m: float
    description: str
    """Encoding or compressed format as found in the message."""


def _size_error(topic: str, msg: str) -> BagError:
    return BagError(f"topic {topic}: {msg}")


def decode_image(msg, topic: str) -> np.ndarray:
    """A ``sensor_msgs/Image`` as an (H, W) uint16 or float32 array (a copy, native order)."""
    enc = str(msg.encoding).lower()
    if enc not in RAW_DEPTH_ENCODINGS:
        raise BagError(
            f"topic {topic}: unsupported depth encoding {msg.encoding!r} "
            f"(supported: 16UC1, mono16, 32FC1)"
        )
    dtype_le, _ = RAW_DEPTH_ENCODINGS[enc]
    dtype = np.dtype(dtype_le).newbyteorder(">" if msg.is_bigendian else "<")
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.asarray(msg.data, dtype=np.uint8)
    row_bytes = w * dtype.itemsize
    if h <= 0 or w <= 0:
        raise _size_error(topic, f"image has size {w}x{h}")
    if step < row_bytes:
        raise _size_error(
            topic,
            f"step {step} is smaller than width {w} x {dtype.itemsize} bytes ({msg.encoding})",
        )
    if data.size != step * h:
        raise _size_error(
            topic,
            f"image data is {data.size} bytes, but {w}x{h} {msg.encoding} "
            f"with step {step} needs {step * h}",
        )
    rows = data.reshape(h, step)[:, :row_bytes]
    img = np.ascontiguousarray(rows).view(dtype).reshape(h, w)
    return img.astype(dtype.newbyteorder("="), copy=not dtype.isnative)


def _png_payload(data: bytes, topic: str, fmt: str) -> tuple[bytes, tuple | None]:
    if data[:8] == PNG_MAGIC:
        return data, None
    n = COMPRESSED_DEPTH_HEADER.size
    if data[n : n + 8] == PNG_MAGIC:
        return data[n:], COMPRESSED_DEPTH_HEADER.unpack(data[:n])
    raise BagError(
        f"topic {topic}: compressed image (format {fmt!r}) is not a PNG "
        f"(lossy formats such as JPEG cannot carry depth)"
    )


def decode_compressed(msg, topic: str) -> np.ndarray:
    """A ``sensor_msgs/CompressedImage`` with depth: ``compressedDepth`` (12-byte header + PNG;
    16UC1 as is, 32FC1 as quantised inverse depth) or a plain 16-bit PNG."""
    fmt = str(msg.format)
    low = fmt.lower()
    if "rvl" in low:
        raise BagError(
            f"topic {topic}: compressedDepth RVL format ({fmt!r}) is not supported; "
            f"record with the png format"
        )
    payload, header = _png_payload(bytes(msg.data), topic, fmt)
    try:
        img = decode_bytes(payload)
    except FormatError as exc:
        raise BagError(f"topic {topic}: {exc} (format {fmt!r})") from None
    if img is None:
        raise BagError(f"topic {topic}: PNG data does not decode (format {fmt!r})")
    if img.ndim != 2 or img.dtype != np.uint16:
        raise BagError(
            f"topic {topic}: compressed depth must be single-channel 16-bit, got "
            f"{img.dtype} with {1 if img.ndim == 2 else img.shape[2]} channels"
        )
    if low.startswith("32fc1"):
        if header is None:
            raise BagError(f"topic {topic}: 32FC1 compressedDepth without its quantisation header")
        _, quant_a, quant_b = header
        out = np.full(img.shape, np.nan, np.float32)
        valid = img > 0
        out[valid] = quant_a / (img[valid].astype(np.float32) - quant_b)
        return out
    return img


def decode_depth(msg, msgtype: str, topic: str) -> np.ndarray:
    if msgtype.endswith("CompressedImage"):
        return decode_compressed(msg, topic)
    return decode_image(msg, topic)


def depth_layout(msg, msgtype: str, topic: str) -> DepthLayout:
    """Decode one message to learn the image size and units of a depth topic."""
    img = decode_depth(msg, msgtype, topic)
    if img.dtype == np.float32:
        scale = 1.0
    else:
        enc = str(getattr(msg, "encoding", "") or "").lower()
        scale = RAW_DEPTH_ENCODINGS.get(enc, ("", 0.001))[1]
    desc = str(msg.format) if msgtype.endswith("CompressedImage") else str(msg.encoding)
    return DepthLayout(img.shape[1], img.shape[0], str(img.dtype), scale, desc)


__all__ = ["DepthLayout", "decode_compressed", "decode_depth", "decode_image", "depth_layout"]
