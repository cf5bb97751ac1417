"""The C text-map formatting against its numba twin: the same bytes, read back exactly."""

from __future__ import annotations

import io
import os

import numpy as np
import pytest

from ipmap import _native
from ipmap.formats import _ckernels as C
from ipmap.formats import _text_kernels as N
from ipmap.formats import iplanner_text
from ipmap.formats._decimal import MAX_VALUE_BYTES

if not C.load():
    if os.environ.get("CI"):
        pytest.fail("the C text-map kernels were not built (is there a C compiler?)")
    pytest.skip("the C text-map kernels were not built (no C compiler)", allow_module_level=True)


def _format(k, a: np.ndarray) -> tuple[int, bytes]:
    buf = np.zeros(a.size * MAX_VALUE_BYTES + len(a), np.uint8)
    n = k.format_rows(np.ascontiguousarray(a), buf)
    return n, bytes(buf[: max(n, 0)])


def _random_doubles(n: int, seed: int) -> np.ndarray:
    """Doubles from random bit patterns with exponents over the fast path's range (1e+-270),
    so every magnitude, mantissa and sign is drawn."""
    rng = np.random.default_rng(seed)
    mant = rng.integers(0, 1 << 52, n, dtype=np.uint64)
    exp = rng.integers(1023 - 896, 1023 + 896, n, dtype=np.uint64)
    sign = rng.integers(0, 2, n, dtype=np.uint64)
    return ((sign << np.uint64(63)) | (exp << np.uint64(52)) | mant).view(np.float64)


def _hard_values() -> np.ndarray:
    """Values where digits are decided at a rounding tie or a power of two or ten."""
    tens = 10.0 ** np.arange(-269, 270)
    twos = 2.0 ** np.arange(-890, 890)
    near = np.concatenate([np.nextafter(tens, 0), np.nextafter(tens, np.inf), tens])
    misc = [
        0.1 + 0.2,
        1 / 3,
        2 / 3,
        5e-324 * 2**60,
        1e16,
        1e17,
        99999999999999999.0,
        1278675322477191.75,
        9007199254740993.0,
        0.0,
        -0.0,
        np.nan,
        np.inf,
        -np.inf,
    ]
    return np.concatenate([near, twos, -twos, misc])


@pytest.mark.parametrize("seed", [0, 1])
def test_the_same_bytes_as_numba_and_read_back_exactly(seed):
    a = np.concatenate([_random_doubles(60_000, seed), _hard_values()])
    a = a[: len(a) // 40 * 40].reshape(-1, 40)
    (nc, bc), (nn, bn) = _format(C, a), _format(N, a)
    assert nc == nn > 0
    assert bc == bn
    back = np.loadtxt(io.BytesIO(bc))
    assert np.array_equal(back.view(np.int64), a.view(np.int64))


def test_the_fallback_row_is_the_same():
    a = np.ones((5, 3))
    a[3, 1] = 1e-300
    assert _format(C, a)[0] == _format(N, a)[0] == -4
    a[3, 1] = 5e-324  # subnormal
    assert _format(C, a)[0] == -4


def test_written_maps_match_either_way(tmp_path, monkeypatch):
    a = np.random.default_rng(2).normal(size=(300, 301)) * 10.0 ** np.arange(-150, 150)[:, None]
    a[0, :5] = (np.nan, np.inf, -0.0, 1e-300, 1e300)  # the first block falls back to repr
    files = {}
    for choice in ("c", "numba"):
        monkeypatch.setenv(_native.KERNELS_ENV, choice)
        files[choice] = tmp_path / f"{choice}.txt"
        iplanner_text.write_text_map(files[choice], a, chunk_rows=7)
    assert files["c"].read_bytes() == files["numba"].read_bytes()
    back = np.loadtxt(files["c"])
    assert np.array_equal(back.view(np.int64), a.view(np.int64))


def test_bad_arguments_never_reach_c():
    with pytest.raises(TypeError, match="C-contiguous float64"):
        C.format_rows(np.ones((2, 2), np.float32), np.empty(200, np.uint8))
    with pytest.raises(TypeError, match="C-contiguous"):
        C.format_rows(np.ones((2, 4))[:, ::2], np.empty(200, np.uint8))
    with pytest.raises(ValueError, match="too small"):
        C.format_rows(np.ones((2, 2)), np.empty(20, np.uint8))
    frozen = np.empty(200, np.uint8)
    frozen.flags.writeable = False
    with pytest.raises(ValueError, match="read-only"):
        C.format_rows(np.ones((2, 2)), frozen)


def test_empty_maps_and_non_arrays():
    """Found by probing: an empty 2-D map failed in a reshape; a list reached a shape read."""
    assert iplanner_text.format_text_rows(np.zeros((0, 5))) == b""
    with pytest.raises(TypeError, match="values: a numpy array"):
        C.format_rows([[1.0]], np.empty(100, np.uint8))
