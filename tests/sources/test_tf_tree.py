"""The offline TF buffer: chains, interpolation, tolerance, no extrapolation, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ipmap.errors import BagError
from ipmap.geometry.transforms import invert, pose_matrix
from ipmap.sources.tf_tree import TransformTree


def yaw_q(a: float) -> tuple:
    return (0.0, 0.0, math.sin(a / 2), math.cos(a / 2))


def tree() -> TransformTree:
    t = TransformTree()
    t.add("/world", "a", 0.0, (1, 0, 0), yaw_q(0), static=True, source="/tf_static")
    t.add("a", "b", 0.0, (0, 0, 0), yaw_q(0), static=False, source="/tf")
    t.add("a", "b", 1.0, (0, 2, 0), yaw_q(math.pi / 2), static=False, source="/tf")
    t.add("world", "c", 0.0, (0, 0, 3), yaw_q(math.pi), static=True, source="/tf_static")
    return t


def test_lookup_across_branches_interpolates_exactly():
    t = tree()
    T, ok, dropped = t.lookup("c", "b", np.array([0.5, 0.0, 1.0]), 0.6)
    assert ok.all() and dropped == {}
    T_wa = pose_matrix(np.array([1.0, 0, 0]), np.array(yaw_q(0)))
    T_wc = pose_matrix(np.array([0, 0, 3.0]), np.array(yaw_q(math.pi)))
    T_ab = pose_matrix(np.array([0, 1.0, 0]), np.array(yaw_q(math.pi / 4)))  # half-way
    assert np.allclose(T[0], invert(T_wc) @ T_wa @ T_ab, atol=1e-12)
    assert np.allclose(
        T[2], invert(T_wc) @ T_wa @ pose_matrix(np.array([0, 2.0, 0]), np.array(yaw_q(math.pi / 2)))
    )
    # The inverse lookup is the inverse transform.
    T_inv, _, _ = t.lookup("b", "c", np.array([0.5]), 0.6)
    assert np.allclose(T_inv[0], invert(T[0]), atol=1e-12)


def test_tolerance_gap_and_no_extrapolation():
    t = tree()
    q = np.array([0.5, 0.05, 1.0, 1.1, -0.01])
    _, ok, dropped = t.lookup("world", "b", q, 0.2)
    # 0.5 is 0.5 s from both samples; 1.1 and -0.01 lie outside the sampled span.
    assert list(ok) == [False, True, True, False, False]
    assert dropped == {"no a->b transform (/tf) within 200 ms": 3}
    T, ok, _ = t.lookup("world", "b", q, 10.0)
    assert list(ok) == [True, True, True, False, False]
    assert np.isnan(T[3]).all()


def test_static_edges_hold_at_any_time():
    t = tree()
    T, ok, _ = t.lookup("world", "c", np.array([-1e6, 0.0, 1e6]), 0.01)
    assert ok.all() and np.allclose(T[:, 2, 3], 3.0)
    assert t.is_static("world", "c") and not t.is_static("c", "b")


def test_disconnected_unknown_and_loops():
    t = tree()
    t.add("odom2", "d", 0.0, (0, 0, 0), yaw_q(0), static=True, source="/tf_static")
    with pytest.raises(BagError, match="not connected"):
        t.lookup("world", "d", np.array([0.0]), 0.1)
    with pytest.raises(BagError, match="no frame 'zzz'"):
        t.lookup("world", "zzz", np.array([0.0]), 0.1)
    loop = TransformTree()
    loop.add("p", "q", 0.0, (0, 0, 0), yaw_q(0), static=True, source="x")
    loop.add("q", "p", 0.0, (0, 0, 0), yaw_q(0), static=True, source="x")
    with pytest.raises(BagError, match="loop"):
        loop.chain_up("p")


def test_bad_samples_are_rejected_and_counted():
    t = tree()
    t.add("world", "b", 2.0, (0, 0, 0), yaw_q(0), static=False, source="/tf")  # 2nd parent
    t.add("a", "b", 3.0, (0, 0, 0), (0, 0, 0, 2.0), static=False, source="/tf")
    t.add("a", "b", 4.0, (np.nan, 0, 0), yaw_q(0), static=False, source="/tf")
    t.add("", "e", 0.0, (0, 0, 0), yaw_q(0), static=False, source="/tf")
    assert sum(t.rejected.values()) == 4
    stamps, _ = t.edges["b"].arrays()
    assert list(stamps) == [0.0, 1.0]


def test_repeated_stamp_keeps_the_last_sample_and_tree_lines():
    t = tree()
    t.add("a", "b", 1.0, (0, 5, 0), yaw_q(0), static=False, source="/tf")
    T, ok, _ = t.lookup("a", "b", np.array([1.0]), 0.01)
    assert ok.all() and np.isclose(T[0, 1, 3], 5.0)
    lines = t.describe_lines()
    assert lines[0] == "world" and lines[1].strip().startswith("a  (static")
    assert any(ln.strip().startswith("b  (2 samples, 1.0 Hz, /tf)") for ln in lines)
