"""Leak-free train/validation splits: whole trajectory segments go to one side."""

from __future__ import annotations

import numpy as np

TRAIN, VAL, UNUSED = 0, 1, -1


def split_frames(
    n_frames: int, val_fraction: float, split_by: str, segment_frames: int, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """(segment id per frame, split per frame). Segments are contiguous blocks of
    ``segment_frames`` frames (or single frames with ``split_by="frame"``); a seeded random
    choice of ``val_fraction`` of them (at least one when there are two or more) is VAL."""
    size = 1 if split_by == "frame" else segment_frames
    segment = np.arange(n_frames) // size
    n_seg = int(segment[-1]) + 1 if n_frames else 0
    n_val = 0
    if val_fraction > 0 and n_seg > 1:
        n_val = min(n_seg - 1, max(1, int(round(val_fraction * n_seg))))
    rng = np.random.default_rng(seed)
    val_segments = rng.choice(n_seg, size=n_val, replace=False) if n_val else np.zeros(0, int)
    is_val = np.zeros(n_seg, bool)
    is_val[val_segments] = True
    return segment, np.where(is_val[segment], VAL, TRAIN).astype(np.int8)


def sample_split(
    start: np.ndarray, goal_frame: np.ndarray, frame_split: np.ndarray, guard_frames: int
) -> tuple[np.ndarray, dict]:
    """Split of each sample (its start frame's), or UNUSED when the sample would tie the two
    sides together: its goal frame lies on the other side, or it is a training sample within
    ``guard_frames`` of a validation frame."""
    split = frame_split[start].astype(np.int8)
    dropped = {}
    has_goal = goal_frame >= 0
    cross = has_goal & (frame_split[np.where(has_goal, goal_frame, 0)] != split)
    if cross.any():
        dropped["goal frame on the other side of the split"] = int(cross.sum())
    split[cross] = UNUSED
    val_frames = np.flatnonzero(frame_split == VAL)
    if guard_frames > 0 and len(val_frames):
        pos = np.searchsorted(val_frames, start)
        lo = val_frames[np.clip(pos - 1, 0, len(val_frames) - 1)]
        hi = val_frames[np.clip(pos, 0, len(val_frames) - 1)]
        near = np.minimum(np.abs(start - lo), np.abs(hi - start)) <= guard_frames
        guard = near & (split == TRAIN)
        if guard.any():
            dropped[f"training start within {guard_frames} frames of validation"] = int(guard.sum())
        split[guard] = UNUSED
    return split, dropped


__all__ = ["TRAIN", "UNUSED", "VAL", "sample_split", "split_frames"]
