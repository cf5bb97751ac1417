"""A TF buffer for offline use: static and dynamic transforms, resolved along any chain.

Transforms are kept per child frame (TF is a tree: one parent per child). Looking up
``T_target_source`` at many stamps composes the chain edge by edge, each edge evaluated for all
stamps at once: static edges are constant, dynamic ones are interpolated (linear translation,
slerp) and never extrapolated or bridged over a gap larger than the tolerance.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ipmap.errors import BagError
from ipmap.geometry.transforms import interpolate_poses, invert, pose_matrix, quat_is_unit


def clean_frame(name: str) -> str:
    """ROS 1 tf allowed a leading slash; tf2 does not. Compare names without it."""
    return str(name).strip().lstrip("/")


@dataclass
class Edge:
    """All samples of one parent -> child transform."""

    parent: str
    child: str
    static: bool
    source: str
    """Where the samples came from (``/tf``, ``/tf_static``, a pose topic, an option)."""
    stamps: list = field(default_factory=list)
    values: list = field(default_factory=list)
    """Rows of x, y, z, qx, qy, qz, qw."""
    _arrays: tuple | None = None

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(stamps (M,), T_parent_child (M, 4, 4)), sorted, one sample per stamp."""
        if self._arrays is None:
            stamps = np.asarray(self.stamps, dtype=np.float64)
            rows = np.asarray(self.values, dtype=np.float64).reshape(-1, 7)
            order = np.argsort(stamps, kind="stable")
            stamps, rows = stamps[order], rows[order]
            # The last sample of a repeated stamp wins, as a TF buffer would overwrite it.
            keep = np.append(np.diff(stamps) > 0, True) if len(stamps) else np.zeros(0, bool)
            stamps, rows = stamps[keep], rows[keep]
            q = rows[:, 3:] / np.linalg.norm(rows[:, 3:], axis=1, keepdims=True)
            self._arrays = (stamps, pose_matrix(rows[:, :3], q))
        return self._arrays

    def evaluate(self, query: np.ndarray, tolerance_s: float) -> tuple[np.ndarray, np.ndarray]:
        stamps, T = self.arrays()
        if self.static:
            # A static transform holds at all times; a re-published one keeps its last value.
            return np.broadcast_to(T[-1], (len(query), 4, 4)).copy(), np.ones(len(query), bool)
        return interpolate_poses(stamps, T, query, tolerance_s)

    @property
    def name(self) -> str:
        return f"{self.parent}->{self.child}"


class TransformTree:
    """Transforms gathered from a recording, queried like a TF buffer."""

    def __init__(self) -> None:
        self.edges: dict[str, Edge] = {}
        self.rejected: dict[str, int] = {}
        """Samples not used, by reason (non-unit quaternion, second parent)."""

    def _reject(self, reason: str) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1

    def add(
        self, parent: str, child: str, stamp_s: float, xyz, quat_xyzw, *, static: bool, source: str
    ) -> None:
        parent, child = clean_frame(parent), clean_frame(child)
        if not parent or not child or parent == child:
            self._reject(f"{source}: transform with empty or equal frame ids")
            return
        row = (*xyz, *quat_xyzw)
        if not (np.all(np.isfinite(row)) and quat_is_unit(np.asarray(quat_xyzw))):
            self._reject(f"{source}: {parent}->{child} non-finite value or non-unit quaternion")
            return
        edge = self.edges.get(child)
        if edge is None:
            edge = self.edges[child] = Edge(parent, child, static, source)
        elif edge.parent != parent:
            self._reject(f"{source}: {child} already has parent {edge.parent}, not {parent}")
            return
        elif edge.static != static:
            # The same edge published both ways: treat it as dynamic (the safer reading).
            edge.static = False
        edge.stamps.append(float(stamp_s))
        edge.values.append(row)
        edge._arrays = None

    def set_edge(self, edge: Edge) -> None:
        """Install ``edge``, replacing whatever the recording had for its child."""
        self.edges[edge.child] = edge

    def remove_child(self, child: str) -> None:
        self.edges.pop(clean_frame(child), None)

    def frames(self) -> set[str]:
        names = set(self.edges)
        names.update(e.parent for e in self.edges.values())
        return names

    def chain_up(self, frame: str) -> list[str]:
        """``frame``, its parent, ... up to the root."""
        chain = [clean_frame(frame)]
        seen = set(chain)
        while chain[-1] in self.edges:
            parent = self.edges[chain[-1]].parent
            if parent in seen:
                raise BagError(f"TF: frames form a loop through {parent}")
            chain.append(parent)
            seen.add(parent)
        return chain

    def root(self, frame: str) -> str:
        return self.chain_up(frame)[-1]

    def path(self, target: str, source: str) -> tuple[list[Edge], list[Edge]]:
        """Edges from ``source`` up to the common ancestor, and from ``target`` up to it."""
        target, source = clean_frame(target), clean_frame(source)
        for name in (target, source):
            if name not in self.frames():
                known = ", ".join(sorted(self.frames())) or "none"
                raise BagError(f"TF: no frame {name!r} (frames: {known})")
        up_s, up_t = self.chain_up(source), self.chain_up(target)
        common = next((f for f in up_s if f in set(up_t)), None)
        if common is None:
            raise BagError(
                f"TF: {source!r} and {target!r} are not connected (their roots are "
                f"{up_s[-1]!r} and {up_t[-1]!r})"
            )
        edges_s = [self.edges[f] for f in up_s[: up_s.index(common)]]
        edges_t = [self.edges[f] for f in up_t[: up_t.index(common)]]
        return edges_s, edges_t

    def is_static(self, target: str, source: str) -> bool:
        edges_s, edges_t = self.path(target, source)
        return all(e.static for e in edges_s + edges_t)

    def lookup(
        self, target: str, source: str, stamps_s: np.ndarray, tolerance_s: float
    ) -> tuple[np.ndarray, np.ndarray, dict[str, int]]:
        """``T_target_source`` at each stamp: (poses (N, 4, 4), valid (N,), drops by reason).

        A stamp is valid only when every dynamic edge of the chain has a sample within
        ``tolerance_s`` on a side and samples on both sides (no extrapolation)."""
        stamps_s = np.asarray(stamps_s, dtype=np.float64)
        n = len(stamps_s)
        edges_s, edges_t = self.path(target, source)
        valid = np.ones(n, bool)
        dropped: dict[str, int] = {}

        def compose(edges: list[Edge]) -> np.ndarray:
            nonlocal valid
            T = np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
            for edge in edges:  # child to ancestor: T_anc_x = T_parent_child @ T_child_x
                T_e, ok = edge.evaluate(stamps_s, tolerance_s)
                newly = valid & ~ok
                if newly.any():
                    reason = (
                        f"no {edge.name} transform ({edge.source}) within {tolerance_s * 1e3:g} ms"
                    )
                    dropped[reason] = dropped.get(reason, 0) + int(newly.sum())
                valid &= ok
                T_e[~ok] = np.eye(4)
                T = T_e @ T
            return T

        T_anc_source = compose(edges_s)
        T_anc_target = compose(edges_t)
        T = invert(T_anc_target) @ T_anc_source
        T[~valid] = np.nan
        return T, valid, dropped

    def describe_lines(self) -> list[str]:
        """The frame tree as indented lines: ``child  (static|N samples, rate, source)``."""
        children: dict[str, list[Edge]] = {}
        for e in self.edges.values():
            children.setdefault(e.parent, []).append(e)
        roots = sorted(f for f in self.frames() if f not in self.edges)
        lines: list[str] = []

        def walk(frame: str, depth: int) -> None:
            for e in sorted(children.get(frame, []), key=lambda e: e.child):
                stamps, _ = e.arrays()
                if e.static:
                    what = "static"
                else:
                    span = stamps[-1] - stamps[0] if len(stamps) > 1 else 0.0
                    rate = f", {(len(stamps) - 1) / span:.1f} Hz" if span > 0 else ""
                    what = f"{len(stamps)} samples{rate}"
                lines.append(f"{'  ' * depth}{e.child}  ({what}, {e.source})")
                walk(e.child, depth + 1)

        for r in roots:
            lines.append(r)
            walk(r, 1)
        return lines


__all__ = ["Edge", "TransformTree", "clean_frame"]
