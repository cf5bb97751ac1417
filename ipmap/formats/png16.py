"""A fast reader for the one PNG kind depth cameras write: 16-bit greyscale, not interlaced.

Decoding depth PNGs is the largest single cost of fusing frames. OpenCV (libpng with zlib)
takes about 1.7 ms for a 640x360 frame; this reader takes about 0.65 ms for the same pixels:
it inflates with libdeflate (the ``deflate`` package, about twice as fast as zlib, releasing
the GIL) and unfilters the rows in C (``_cpng.c``), which also swaps the big-endian samples
to native order. It is strict, and gives back None for any file it does not take, which then
goes to OpenCV as before:

- another colour type, bit depth or interlacing, more than a million pixels a side or 2^30
  in all (OpenCV's limits), a ``tRNS``, ``sBIT`` or unknown chunk;
- an ancillary chunk's CRC that does not match, an IDAT stream libdeflate cannot inflate to
  the image's size (libdeflate checks the zlib stream's Adler-32).

A file of its kind that libpng refuses too (a critical chunk's CRC, data that ends early,
IDAT chunks split by another chunk, an unknown filter type) is a FormatError saying what is
wrong: through OpenCV it would only be libpng's messages on stderr and no image. Where it
answers, the image is the one OpenCV reads, pixel for pixel (tests/formats/test_png16.py: all
five filters, every OpenCV compression level and strategy, many IDAT chunks, the ancillary
chunks below, corrupt and truncated files, and the real depth images of the test data).
``IPMAP_KERNELS=numba`` (no C) leaves all decoding to OpenCV.
"""

from __future__ import annotations

import struct
import threading
import zlib
from typing import Any

import numpy as np

from ipmap._native import I64, P, load_library, use_c
from ipmap.errors import FormatError

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
#: Chunks that change nothing in OpenCV's reading of a 16-bit greyscale image (it sets no
#: gamma, colour or background transforms); any other chunk sends the file to OpenCV.
HARMLESS_CHUNKS = frozenset(
    {b"tEXt", b"zTXt", b"iTXt", b"tIME", b"pHYs", b"gAMA", b"cHRM", b"sRGB", b"iCCP"}
)
#: libpng's default limit on either side, and OpenCV's on the pixel count: larger images go
#: to OpenCV, which refuses them
MAX_SIDE = 1_000_000
MAX_PIXELS = 1 << 30
#: deflate cannot expand data more than about 1032 times: a larger claimed image is corrupt,
#: and refusing it here keeps a forged header from allocating gigabytes
MAX_INFLATE_RATIO = 1032

_SIGNATURES = {"unfilter16": (I64, [P, I64, I64])}
MODULE = "ipmap.formats._cpng"
_lib: Any = None
_inflate: Any = None
_inflate_error: Any = None
_load_lock = threading.Lock()


def load() -> bool:
    """Load the C library and libdeflate; False when either is missing. (The library is set
    last, under a lock: decoding threads call this first, and one seeing the library must
    see libdeflate too.)"""
    global _lib, _inflate, _inflate_error
    if _lib is None:
        with _load_lock:
            if _lib is None:
                lib = load_library(MODULE, _SIGNATURES)
                try:
                    import deflate

                    _inflate, _inflate_error = deflate.zlib_decompress, deflate.DeflateError
                except ImportError:
                    lib = False
                _lib = lib if lib is not None else False
    return bool(_lib)


def png_size(data: bytes | memoryview) -> tuple[int, int] | None:
    """(width, height) from a PNG's header, or None where ``data`` does not start with one:
    a reader that knows the size it expects can refuse a frame before decoding it."""
    if len(data) < 24 or data[:8] != PNG_SIGNATURE or data[12:16] != b"IHDR":
        return None
    return struct.unpack_from(">II", data, 16)


def decode_png16(data: bytes | memoryview) -> np.ndarray | None:
    """The uint16 image (rows x columns) of a 16-bit greyscale PNG's bytes, or None where this
    reader does not take the file (see the module's notes) or C kernels are not chosen.

    A file of this kind that is corrupt in a way libpng refuses too (a critical chunk's CRC,
    a file that ends early, image data that ends early, IDAT chunks split by another chunk, an
    unknown filter type) raises FormatError saying what is wrong: OpenCV would only print
    libpng's messages on stderr and return nothing.
    """
    if not use_c(load, "PNG kernels") or data[:8] != PNG_SIGNATURE:
        return None
    view = memoryview(data)
    pos, end = 8, len(view)
    idat: list[memoryview] = []
    header = None
    idat_done = False
    while pos + 12 <= end:
        length, kind = struct.unpack_from(">I4s", view, pos)
        body_end = pos + 8 + length
        if length > 0x7FFFFFFF or body_end + 4 > end:
            return _corrupt(header, "the data ends inside a chunk (truncated?)")
        (crc,) = struct.unpack_from(">I", view, body_end)
        if zlib.crc32(view[pos + 4 : body_end]) != crc:
            if kind in (b"IHDR", b"IDAT") and (header is not None or kind == b"IHDR"):
                return _corrupt(header or _OURS, f"{kind.decode()} chunk CRC mismatch")
            return None
        body = view[pos + 8 : body_end]
        pos = body_end + 4
        if header is None:
            if kind != b"IHDR" or length != 13:
                return None
            header = struct.unpack_from(">IIBBBBB", body)
            if not _ours(header):
                return None
            continue
        if kind == b"IDAT":
            if idat_done:
                return _corrupt(header, "its IDAT chunks are split by another chunk")
            idat.append(body)
            continue
        if idat:
            idat_done = True
        if kind == b"IEND":
            return _pixels(header, idat)
        if kind not in HARMLESS_CHUNKS:
            return None
    return _corrupt(header, "the data ends before its IEND chunk (truncated?)")


#: a header of the kind this reader takes (for a corrupt IHDR, whose fields mean nothing)
_OURS = (1, 1, 16, 0, 0, 0, 0)


def _ours(header: tuple) -> bool:
    width, height, bit_depth, colour, method, filter_method, interlace = header
    return (
        (bit_depth, colour, method, filter_method, interlace) == (16, 0, 0, 0, 0)
        and 0 < width <= MAX_SIDE
        and 0 < height <= MAX_SIDE
        and width * height <= MAX_PIXELS
    )


def _corrupt(header: tuple | None, what: str) -> np.ndarray | None:
    """Raise for a file of this reader's kind (libpng refuses it too); None for another."""
    if header is not None and _ours(header):
        raise FormatError(f"corrupt PNG: {what}")
    return None


def _pixels(header: tuple, idat: list[memoryview]) -> np.ndarray | None:
    width, height = header[0], header[1]
    if not idat:
        return _corrupt(header, "no image data (IDAT chunk)")
    size = height * (2 * width + 1)
    stream = idat[0] if len(idat) == 1 else b"".join(idat)
    if size > MAX_INFLATE_RATIO * len(stream) + 64:
        return _corrupt(header, "too little image data for its size (truncated?)")
    try:
        raw = _inflate(stream, size)
    except _inflate_error:  # a bad stream, or one that inflates to more than the image
        return None
    if len(raw) != size:
        return _corrupt(header, f"the image data ends early ({len(raw)} of {size} bytes)")
    buf = np.frombuffer(raw, np.uint8)  # libdeflate's bytearray: writable, ours alone
    bad_row = _lib.unfilter16(buf.ctypes.data, height, width)
    if bad_row:
        t = raw[(bad_row - 1) * (2 * width + 1)]
        return _corrupt(header, f"row {bad_row - 1} has an unknown filter type ({t})")
    return buf[: 2 * width * height].view(np.uint16).reshape(height, width)
