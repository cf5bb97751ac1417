"""Frames and sequences: the common currency of every source.

A :class:`Sequence` holds the small per-frame metadata (stamps, poses) eagerly and reads
depth images lazily, one frame at a time, so no source ever holds all images in memory.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ipmap.geometry.camera import Camera
from ipmap.geometry.transforms import rotation_angle


@dataclass
class Frame:
    """One depth image with its pose."""

    index: int
    """Position in the sequence (0..len-1)."""
    source_index: int
    """Frame number in the source (file number, message number)."""
    timestamp_s: float
    """Capture time in seconds."""
    depth: np.ndarray
    """Raw depth image (H, W): uint16 in ``camera.depth_scale_m`` units, or float32 metres."""
    T_world_cam: np.ndarray
    """4x4 world-from-camera pose, optical convention (z forward, x right, y down)."""
    camera: Camera
    """Intrinsics of this image."""
    T_world_base: np.ndarray | None = None
    """4x4 world-from-robot-base pose, when the source knows the base."""

    def depth_m(self) -> np.ndarray:
        """Depth in metres, float32, NaN where invalid."""
        return self.camera.depth_to_metres(self.depth)


DepthReader = Callable[[int], np.ndarray]
DepthStream = Callable[..., Iterator[np.ndarray]]


@dataclass
class Sequence:
    """A recording: camera, per-frame poses and stamps, and a lazy depth reader."""

    kind: str
    """Source kind (``iplanner``, ``tum``, ``7scenes``)."""
    path: str
    """Where it came from."""
    camera: Camera
    """Intrinsics shared by every frame."""
    timestamps_s: np.ndarray
    """(N,) capture times, seconds."""
    T_world_cam: np.ndarray
    """(N, 4, 4) world-from-camera poses."""
    read_depth: DepthReader
    """Reads the raw depth of source frame ``source_indices[i]`` given ``i``'s source index."""
    source_indices: np.ndarray
    """(N,) frame numbers in the source, passed to ``read_depth``."""
    T_world_base: np.ndarray | None = None
    """(N, 4, 4) world-from-base poses, when known."""
    T_base_cam: np.ndarray | None = None
    """4x4 camera extrinsic in the base frame, when known."""
    dropped: dict[str, int] = field(default_factory=dict)
    """Frames the source skipped, by reason (never silently)."""
    notes: list[str] = field(default_factory=list)
    """Human-readable remarks on how the source was interpreted."""
    stream_depth: DepthStream | None = None
    """Optional sequential reader: given increasing source indices, yields their raw depth in
    order (one pass over a bag instead of a seek per frame)."""

    def __len__(self) -> int:
        return len(self.source_indices)

    def describe(self) -> dict:
        """JSON-friendly description recorded in every output."""
        return {
            "kind": self.kind,
            "path": self.path,
            "frames": len(self),
            "camera": {
                "width": self.camera.width,
                "height": self.camera.height,
                "fx": self.camera.fx,
                "fy": self.camera.fy,
                "cx": self.camera.cx,
                "cy": self.camera.cy,
                "depth_scale_m": self.camera.depth_scale_m,
            },
            "dropped": dict(self.dropped),
            "notes": list(self.notes),
        }

    def subset(self, keep: np.ndarray, reason: str | None = None) -> Sequence:
        """A sequence of the frames at positions ``keep`` (sorted); the rest counted under
        ``reason`` in ``dropped`` when given."""
        keep = np.asarray(keep, dtype=np.int64)
        dropped = dict(self.dropped)
        if reason is not None and len(self) - len(keep) > 0:
            dropped[reason] = dropped.get(reason, 0) + len(self) - len(keep)
        return Sequence(
            kind=self.kind,
            path=self.path,
            camera=self.camera,
            timestamps_s=self.timestamps_s[keep],
            T_world_cam=self.T_world_cam[keep],
            read_depth=self.read_depth,
            source_indices=self.source_indices[keep],
            T_world_base=None if self.T_world_base is None else self.T_world_base[keep],
            T_base_cam=self.T_base_cam,
            dropped=dropped,
            notes=list(self.notes),
            stream_depth=self.stream_depth,
        )

    def thin(
        self,
        stride: int = 1,
        max_frames: int | None = None,
        min_translation_m: float = 0.0,
        min_rotation_rad: float = 0.0,
    ) -> Sequence:
        """Keyframe selection: keep a frame once the camera moved ``min_translation_m`` or
        turned ``min_rotation_rad`` since the last kept one, then every ``stride``-th, then
        at most ``max_frames``."""
        seq = self
        if min_translation_m > 0 or min_rotation_rad > 0:
            keep = [0] if len(seq) else []
            t = seq.T_world_cam[:, :3, 3]
            for i in range(1, len(seq)):  # sequential by nature: depends on the last kept
                last = keep[-1]
                moved = np.linalg.norm(t[i] - t[last]) >= min_translation_m > 0
                turned = (
                    rotation_angle(seq.T_world_cam[last], seq.T_world_cam[i])
                    >= (min_rotation_rad)
                    > 0
                )
                if moved or turned:
                    keep.append(i)
            seq = seq.subset(np.array(keep), "keyframe thinning (moved too little)")
        if stride > 1:
            seq = seq.subset(np.arange(0, len(seq), stride), f"stride {stride}")
        if max_frames is not None and len(seq) > max_frames:
            seq = seq.subset(np.arange(max_frames), f"beyond --max-frames {max_frames}")
        return seq

    def trajectory_length_m(self) -> float:
        t = self.T_world_cam[:, :3, 3]
        return float(np.linalg.norm(np.diff(t, axis=0), axis=1).sum()) if len(t) > 1 else 0.0

    def frame(self, i: int) -> Frame:
        """Read frame ``i`` (0-based position)."""
        return self._make_frame(i, self.read_depth(int(self.source_indices[i])))

    def _make_frame(self, i: int, depth: np.ndarray) -> Frame:
        return Frame(
            index=i,
            source_index=int(self.source_indices[i]),
            timestamp_s=float(self.timestamps_s[i]),
            depth=depth,
            T_world_cam=self.T_world_cam[i],
            camera=self.camera,
            T_world_base=None if self.T_world_base is None else self.T_world_base[i],
        )

    def iter_depth(
        self,
        prefetch: int = 4,
        workers: int = 2,
        then: Callable[[int, np.ndarray], Any] | None = None,
    ) -> Iterator:
        """Raw depth of every frame in order, decoded ahead (in threads) by up to
        ``prefetch`` images. ``then(i, depth)``, if given, runs on frame i in the decoding
        threads too, and its result is yielded instead of the depth."""
        if self.stream_depth is not None:
            depths = self.stream_depth(self.source_indices, prefetch=prefetch, workers=workers)
            if then is None:
                yield from depths
            else:
                yield from ordered_map(
                    lambda item: then(*item), enumerate(depths), workers, prefetch
                )
            return
        indices = (int(i) for i in self.source_indices)
        if then is None:
            yield from ordered_map(self.read_depth, indices, workers, prefetch)
            return
        yield from ordered_map(
            lambda item: then(item[0], self.read_depth(item[1])),
            enumerate(indices),
            workers,
            prefetch,
        )

    def frames(self, prefetch: int = 4, workers: int = 2) -> Iterator[Frame]:
        """Yield frames in order; decoding overlaps with the consumer's work."""
        for i, depth in enumerate(self.iter_depth(prefetch, workers)):
            yield self._make_frame(i, depth)


def ordered_map(fn: Callable, items, workers: int, prefetch: int) -> Iterator:
    """``map(fn, items)`` in worker threads with at most ``prefetch`` results pending,
    yielded in input order."""
    if workers <= 1 or prefetch <= 0:
        for item in items:
            yield fn(item)
        return
    with ThreadPoolExecutor(max_workers=workers) as pool:
        pending: deque = deque()
        try:
            for item in items:
                pending.append(pool.submit(fn, item))
                if len(pending) > prefetch:
                    yield pending.popleft().result()
            while pending:
                yield pending.popleft().result()
        finally:
            for future in pending:  # an error or an abandoned generator: drop queued work
                future.cancel()
