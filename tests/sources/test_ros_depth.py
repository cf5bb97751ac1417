"""Decoding depth messages: layouts, byte order, row padding, compressedDepth, bad input."""

from __future__ import annotations

import struct
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from ipmap.errors import BagError
from ipmap.sources.ros_depth import decode_compressed, decode_image, depth_layout

rng = np.random.default_rng(0)
DEPTH = rng.integers(0, 9000, size=(7, 11), dtype=np.uint16)


def image(arr: np.ndarray, encoding: str, big: bool = False, pad: int = 0, **over):
    data = arr.astype(arr.dtype.newbyteorder(">" if big else "<")).view(np.uint8)
    data = data.reshape(arr.shape[0], -1)
    if pad:
        data = np.hstack([data, np.full((arr.shape[0], pad), 7, np.uint8)])
    fields = dict(
        height=arr.shape[0],
        width=arr.shape[1],
        encoding=encoding,
        is_bigendian=int(big),
        step=data.shape[1],
        data=data.reshape(-1),
    )
    fields.update(over)
    return SimpleNamespace(**fields)


@pytest.mark.parametrize("big", [False, True])
@pytest.mark.parametrize("pad", [0, 3])
def test_raw_images_decode_exactly(big, pad):
    out = decode_image(image(DEPTH, "16UC1", big, pad), "/d")
    assert out.dtype == np.uint16 and out.dtype.isnative and np.array_equal(out, DEPTH)
    f = DEPTH.astype(np.float32) / 1000
    f[0, 0] = np.nan
    out = decode_image(image(f, "32FC1", big, pad), "/d")
    assert out.dtype == np.float32 and np.array_equal(out, f, equal_nan=True)
    assert np.array_equal(decode_image(image(DEPTH, "mono16", big, pad), "/d"), DEPTH)


def test_raw_image_checks_name_the_topic():
    with pytest.raises(BagError, match=r"topic /d: unsupported depth encoding 'rgb8'"):
        decode_image(image(DEPTH, "rgb8"), "/d")
    with pytest.raises(BagError, match=r"topic /d: step 10 is smaller"):
        decode_image(image(DEPTH, "16UC1", step=10), "/d")
    msg = image(DEPTH, "16UC1")
    msg.data = msg.data[:-2]
    with pytest.raises(BagError, match=r"topic /d: image data is 152 bytes.*needs 154"):
        decode_image(msg, "/d")
    with pytest.raises(BagError, match="size 11x0"):
        decode_image(image(DEPTH, "16UC1", height=0), "/d")


def compressed(payload: bytes, fmt: str):
    return SimpleNamespace(format=fmt, data=np.frombuffer(payload, np.uint8))


def test_compressed_depth_with_and_without_header():
    png = cv2.imencode(".png", DEPTH)[1].tobytes()
    head = struct.pack("<iff", 0, 0.0, 0.0)
    assert np.array_equal(
        decode_compressed(compressed(head + png, "16UC1; compressedDepth png"), "/c"), DEPTH
    )
    assert np.array_equal(decode_compressed(compressed(png, "png"), "/c"), DEPTH)
    lay = depth_layout(
        compressed(head + png, "16UC1; compressedDepth"), "sensor_msgs/msg/CompressedImage", "/c"
    )
    assert (lay.width, lay.height, lay.dtype, lay.depth_scale_m) == (11, 7, "uint16", 0.001)


def test_compressed_32fc1_is_inverse_depth():
    v = np.array([[0, 100, 200]], np.uint16)
    png = cv2.imencode(".png", v)[1].tobytes()
    msg = compressed(struct.pack("<iff", 0, 50.0, 0.0) + png, "32FC1; compressedDepth png")
    out = decode_compressed(msg, "/c")
    assert np.isnan(out[0, 0]) and np.allclose(out[0, 1:], [0.5, 0.25])


def test_compressed_rejections():
    jpg = cv2.imencode(".jpg", (DEPTH // 40).astype(np.uint8))[1].tobytes()
    with pytest.raises(BagError, match="topic /c: .*not a PNG"):
        decode_compressed(compressed(jpg, "jpeg"), "/c")
    with pytest.raises(BagError, match="RVL"):
        decode_compressed(compressed(b"\0" * 20, "16UC1; compressedDepth rvl"), "/c")
    png8 = cv2.imencode(".png", (DEPTH // 40).astype(np.uint8))[1].tobytes()
    with pytest.raises(BagError, match="single-channel 16-bit"):
        decode_compressed(compressed(png8, "png"), "/c")
    broken = cv2.imencode(".png", DEPTH)[1].tobytes()[:40]
    with pytest.raises(BagError, match="topic /c: corrupt PNG: the data ends .*truncated"):
        decode_compressed(compressed(broken, "png"), "/c")
    png8_broken = png8[:40]  # not ipmap's reader's kind: OpenCV's verdict
    with pytest.raises(BagError, match="does not decode"):
        decode_compressed(compressed(png8_broken, "png"), "/c")
