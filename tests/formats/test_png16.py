"""ipmap's 16-bit greyscale PNG reader against OpenCV, pixel for pixel, and what it leaves to
OpenCV. The PNGs here are written by hand (tests/formats/test_png16.py's own encoder, with
each row's filter chosen) so that all five PNG filters appear, which OpenCV's writer never
mixes."""

from __future__ import annotations

import re
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from ipmap.errors import FormatError, InputError
from ipmap.formats import png16
from ipmap.formats.depth_image import read_depth_image
from ipmap.formats.png16 import decode_png16
from tests.support import shared

pytestmark = pytest.mark.skipif(not png16.load(), reason="ipmap's PNG kernels were not built")


def chunk(kind: bytes, body: bytes, crc: int | None = None) -> bytes:
    crc = zlib.crc32(kind + body) if crc is None else crc
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", crc)


def paeth(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    p = a + b - c
    pa, pb, pc = np.abs(p - a), np.abs(p - b), np.abs(p - c)
    return np.where((pa <= pb) & (pa <= pc), a, np.where(pb <= pc, b, c))


def filtered_rows(img: np.ndarray, filters: list[int], bit_depth: int = 16) -> bytes:
    """The scanlines of ``img`` (uint16, or uint8 for bit depth 8) with filter filters[y] on
    row y, as the PNG specification defines them (section 9.2)."""
    data = img.astype(">u2" if bit_depth == 16 else np.uint8).view(np.uint8)
    rows = data.reshape(img.shape[0], -1).astype(np.int64)
    bpp = 2 if bit_depth == 16 else 1
    out = []
    for y, f in enumerate(filters):
        x = rows[y]
        b = rows[y - 1] if y else np.zeros_like(x)
        a = np.concatenate([np.zeros(bpp, np.int64), x[:-bpp]])
        c = np.concatenate([np.zeros(bpp, np.int64), b[:-bpp]])
        pred = [0 * x, a, b, (a + b) // 2, paeth(a, b, c)][f]
        out.append(bytes([f]) + ((x - pred) % 256).astype(np.uint8).tobytes())
    return b"".join(out)


def encode(
    img: np.ndarray,
    filters: list[int] | None = None,
    extra: list[bytes] = (),
    idat_parts: int = 1,
    colour: int = 0,
    bit_depth: int = 16,
    raw: bytes | None = None,
) -> bytes:
    """A PNG of img: the given filters (default: all five in turn), ``extra`` chunks before
    the image data, the compressed stream split over ``idat_parts`` IDAT chunks."""
    h, w = img.shape
    filters = filters if filters is not None else [y % 5 for y in range(h)]
    stream = zlib.compress(raw if raw is not None else filtered_rows(img, filters, bit_depth), 6)
    cuts = np.linspace(0, len(stream), idat_parts + 1).astype(int)
    ihdr = struct.pack(">IIBBBBB", w, h, bit_depth, colour, 0, 0, 0)
    return (
        png16.PNG_SIGNATURE
        + chunk(b"IHDR", ihdr)
        + b"".join(extra)
        + b"".join(chunk(b"IDAT", stream[a:b]) for a, b in zip(cuts[:-1], cuts[1:], strict=True))
        + chunk(b"IEND", b"")
    )


def opencv(blob: bytes) -> np.ndarray | None:
    try:
        return cv2.imdecode(np.frombuffer(blob, np.uint8), cv2.IMREAD_UNCHANGED)
    except cv2.error:  # its image-size limit
        return None


def depth_like(h: int, w: int, seed: int = 0) -> np.ndarray:
    """Smooth depth with holes, steps and the extremes, as depth cameras give."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w]
    img = (2000 + 900 * np.sin(xx / 7.0) + 13 * yy + rng.integers(0, 40, (h, w))).astype(np.int64)
    img[rng.random((h, w)) < 0.1] = 0
    img[:, w // 2 :] += 20000
    img[0, 0], img[-1, -1] = 65535, 0
    return np.clip(img, 0, 65535).astype(np.uint16)


@pytest.mark.parametrize("shape", [(1, 1), (1, 9), (9, 1), (37, 53), (120, 160)])
@pytest.mark.parametrize("pattern", ["cycle", "random", "none", "sub", "up", "average", "paeth"])
def test_every_filter_reads_as_opencv_reads_it(shape, pattern):
    img = depth_like(*shape, seed=shape[0] * 7 + shape[1])
    rng = np.random.default_rng(1)
    h = shape[0]
    filters = {
        "cycle": [y % 5 for y in range(h)],
        "random": list(rng.integers(0, 5, h)),
        **{k: [i] * h for i, k in enumerate(["none", "sub", "up", "average", "paeth"])},
    }[pattern]
    blob = encode(img, filters)
    ours, theirs = decode_png16(blob), opencv(blob)
    assert theirs is not None and np.array_equal(theirs, img)
    assert ours is not None and ours.dtype == np.uint16 and ours.flags.c_contiguous
    assert np.array_equal(ours, theirs)


@pytest.mark.parametrize("level", range(10))
@pytest.mark.parametrize("strategy", range(5))
def test_opencv_written_pngs_read_the_same(level, strategy):
    img = depth_like(61, 83, seed=level)
    ok, enc = cv2.imencode(
        ".png", img, [cv2.IMWRITE_PNG_COMPRESSION, level, cv2.IMWRITE_PNG_STRATEGY, strategy]
    )
    assert ok
    ours = decode_png16(enc.tobytes())
    assert ours is not None and np.array_equal(ours, img)


def test_many_idat_chunks_and_harmless_chunks():
    img = depth_like(50, 70)
    extra = [
        chunk(b"tEXt", b"Software\x00test"),
        chunk(b"pHYs", struct.pack(">IIB", 2835, 2835, 1)),
        chunk(b"gAMA", struct.pack(">I", 45455)),
        chunk(b"tIME", struct.pack(">HBBBBB", 2026, 12, 15, 12, 0, 0)),
    ]
    for parts in (1, 2, 7, 50):
        blob = encode(img, extra=extra, idat_parts=parts)
        assert np.array_equal(decode_png16(blob), opencv(blob))
        assert np.array_equal(decode_png16(blob), img)


def test_what_it_does_not_take_goes_to_opencv(tmp_path):
    """Other kinds, chunks that could change OpenCV's reading, and anything irregular give
    None here; read_depth_image then reads the file with OpenCV as before."""
    img = depth_like(20, 30)
    cases = {
        "8-bit": encode(img.astype(np.uint8), bit_depth=8),
        "tRNS": encode(img, extra=[chunk(b"tRNS", struct.pack(">H", 0))]),
        "sBIT": encode(img, extra=[chunk(b"sBIT", b"\x0c")]),
        "unknown ancillary": encode(img, extra=[chunk(b"zzZz", b"?")]),
        # OpenCV refuses a bKGD of the wrong length (found by a probe)
        "bKGD of 3 bytes": encode(img, extra=[chunk(b"bKGD", b"\x00\x01\x02")]),
        "colour": encode(
            np.zeros((20, 30), np.uint16), colour=2, raw=b"\x00" * (20 * (6 * 30 + 1))
        ),
    }
    for name, blob in cases.items():
        assert decode_png16(blob) is None, name
    path = tmp_path / "tRNS.png"
    path.write_bytes(cases["tRNS"])
    assert np.array_equal(read_depth_image(path), opencv(cases["tRNS"]))
    path.write_bytes(cases["8-bit"])
    with pytest.raises(InputError, match="8-bit image"):
        read_depth_image(path)


def corrupt_cases(img: np.ndarray) -> dict[str, bytes]:
    good = encode(img)
    h, w = img.shape
    raw = filtered_rows(img, [1] * h)
    bad_filter = bytearray(raw)
    bad_filter[(2 * w + 1) * 3] = 5
    ihdr_at = 8
    idat_at = good.index(b"IDAT") - 4
    stream = zlib.compress(filtered_rows(img, [y % 5 for y in range(h)]), 6)
    return {
        "truncated": good[: len(good) // 2],
        "no IEND": good[: good.index(b"IEND") - 4],
        "bad IDAT CRC": good[: idat_at + 8] + bytes([good[idat_at + 8] ^ 1]) + good[idat_at + 9 :],
        "bad IHDR CRC": good[: ihdr_at + 20]
        + bytes([good[ihdr_at + 20] ^ 1])
        + good[ihdr_at + 21 :],
        "filter type 5": encode(img, raw=bytes(bad_filter)),
        "short stream": encode(img, raw=raw[:-1]),
        "long stream": encode(img, raw=raw + b"\x00\x00"),
        "IDAT split by a chunk": png16.PNG_SIGNATURE
        + chunk(b"IHDR", good[16:29])
        + chunk(b"IDAT", stream[:10])
        + chunk(b"tEXt", b"a\x00b")
        + chunk(b"IDAT", stream[10:])
        + chunk(b"IEND", b""),
        "huge claimed size": png16.PNG_SIGNATURE
        + chunk(b"IHDR", struct.pack(">IIBBBBB", 900_000, 900_000, 16, 0, 0, 0, 0))
        + chunk(b"IDAT", zlib.compress(b"\x00" * 100))
        + chunk(b"IEND", b""),
        "not a PNG": b"GIF89a" + good[6:],
    }


#: corrupt cases libpng refuses too, which ipmap's reader reports itself (what it says)
REPORTED = {
    "truncated": "the data ends inside a chunk",
    "no IEND": "the data ends before its IEND chunk",
    "bad IDAT CRC": "IDAT chunk CRC mismatch",
    "bad IHDR CRC": "IHDR chunk CRC mismatch",
    "filter type 5": "row 3 has an unknown filter type (5)",
    "short stream": "the image data ends early",
    "IDAT split by a chunk": "its IDAT chunks are split by another chunk",
}


def test_corrupt_files_are_refused_and_named(tmp_path):
    """Where libpng refuses a 16-bit greyscale PNG, ipmap's reader says why in one line
    (OpenCV would print libpng's messages on stderr and return nothing); anything it is not
    sure of goes to OpenCV, which then reads it or refuses it as before."""
    img = depth_like(24, 40)
    for name, blob in corrupt_cases(img).items():
        path = tmp_path / "0.png"
        path.write_bytes(blob)
        theirs = opencv(blob)
        if name in REPORTED:
            assert theirs is None, name  # OpenCV refuses it too
            with pytest.raises(FormatError, match=re.escape(REPORTED[name])):
                decode_png16(blob)
            with pytest.raises(
                InputError, match=f"0.png: corrupt PNG: {re.escape(REPORTED[name])}"
            ):
                read_depth_image(path)
            continue
        assert decode_png16(blob) is None, name
        if theirs is None:  # OpenCV refuses it: the one-line error names the file
            with pytest.raises(InputError, match="0.png: not a readable image"):
                read_depth_image(path)
        else:  # OpenCV reads what it can (libpng warns); so does ipmap, through it
            assert np.array_equal(read_depth_image(path), theirs), name


def test_truncated_and_flipped_files_never_disagree_with_opencv():
    """A file cut at every offset and 600 single-bit flips: where ipmap's reader reports a
    fault OpenCV refuses the file too, and where it decodes one, OpenCV decodes the same."""
    import random

    rng = random.Random(1)
    good = encode(depth_like(13, 17), extra=[chunk(b"tEXt", b"k\x00v")], idat_parts=3)
    cases = [good[:k] for k in range(len(good))]
    for _ in range(600):
        b = bytearray(good)
        b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
        cases.append(bytes(b))
    reported = 0
    for blob in cases:
        theirs = opencv(blob)
        try:
            ours = decode_png16(blob)
        except FormatError:
            reported += 1
            assert theirs is None
            continue
        if ours is not None:
            assert theirs is not None and np.array_equal(ours, theirs)
    assert reported > 100  # the test reaches the reported faults


def test_a_corrupt_frame_is_one_line_on_the_command_line(demo_scene, tmp_path):
    """Through ``ipmap fuse``: exactly one line on stderr, naming the file and the fault, and
    no libpng lines."""
    import shutil
    import subprocess
    import sys

    d = tmp_path / "env"
    shutil.copytree(demo_scene, d)
    blob = (d / "depth" / "5.png").read_bytes()
    (d / "depth" / "5.png").write_bytes(blob[: len(blob) // 2])
    out = subprocess.run(
        [sys.executable, "-m", "cli.main", "fuse", str(d), "-o", str(tmp_path / "c.ply")],
        capture_output=True,
        text=True,
        cwd=Path(__file__).resolve().parents[2],
    )
    assert out.returncode != 0
    lines = [ln for ln in out.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, out.stderr
    assert "5.png: corrupt PNG: the data ends inside a chunk" in lines[0]
    assert not (tmp_path / "c.ply").exists()


def test_huge_images_are_left_to_opencv_and_wrong_sizes_refused_unread(tmp_path, monkeypatch):
    """Found by a probe: a 2 MB file declaring 40000 x 27000 pixels (more than OpenCV's 2^30)
    was inflated into 4 GB. It goes to OpenCV now, which refuses it, and a reader expecting
    another size refuses it from the header, before any decoding."""
    inflated = []
    real = png16._inflate
    monkeypatch.setattr(png16, "_inflate", lambda *a: inflated.append(1) or real(*a))
    stream = np.random.default_rng(0).integers(0, 256, 2_200_000, dtype=np.uint8).tobytes()
    ihdr = struct.pack(">IIBBBBB", 40000, 27000, 16, 0, 0, 0, 0)
    blob = png16.PNG_SIGNATURE + chunk(b"IHDR", ihdr) + chunk(b"IDAT", stream) + chunk(b"IEND", b"")
    assert png16.png_size(blob) == (40000, 27000)
    assert decode_png16(blob) is None and not inflated
    path = tmp_path / "0.png"
    path.write_bytes(blob)
    with pytest.raises(InputError, match="0.png: image is 40000x27000, expected 640x360"):
        read_depth_image(path, (640, 360))
    with pytest.raises(InputError, match="0.png: not a readable image"):
        read_depth_image(path)
    assert not inflated


def test_no_c_kernels_means_opencv_decodes(monkeypatch):
    blob = encode(depth_like(10, 10))
    monkeypatch.setenv("IPMAP_KERNELS", "numba")
    assert decode_png16(blob) is None
    monkeypatch.setenv("IPMAP_KERNELS", "auto")
    assert decode_png16(blob) is not None


def test_real_depth_images_read_as_opencv_reads_them():
    files = sorted(shared("3dmatch").rglob("*.png"))
    assert files
    for f in files:
        blob = f.read_bytes()
        ours = decode_png16(blob)
        assert ours is not None, f
        assert np.array_equal(ours, opencv(blob)), f


def test_missing_and_unreadable_files_are_named(tmp_path):
    with pytest.raises(InputError, match="missing.png: depth image not found"):
        read_depth_image(tmp_path / "missing.png")
    folder = tmp_path / "folder.png"
    folder.mkdir()
    with pytest.raises(InputError, match="folder.png: cannot read"):
        read_depth_image(folder)
    assert Path(folder).is_dir()
