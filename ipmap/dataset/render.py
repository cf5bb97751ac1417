"""A dataset environment drawn on its map: trajectory and a sample of start/goal pairs."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ipmap.dataset.reader import DatasetReader
from ipmap.errors import ConfigError, setting


def environment_overlay(root: Path, env_name: str | None, n_pairs: int = 40, seed: int = 0):
    """(cost map, camera trajectory (N, 3), start/goal world pairs (M, 2, 3)) with at most
    ``n_pairs`` pairs, spread along the trajectory (see :func:`spread_pairs`)."""

    reader = DatasetReader(root, split=None)
    names = [e.name for e in reader.envs]
    if env_name is None:
        if len(names) != 1:
            raise ConfigError(
                f"{root}: choose an environment with {setting('env_name')} ({', '.join(names)})"
            )
        env_name = names[0]
    if env_name not in names:
        raise ConfigError(f"{root}: no environment {env_name!r} (have: {', '.join(names)})")
    k = names.index(env_name)
    env = reader.envs[k]
    cm = reader.cost_map(k)
    traj = env.T_world_base[:, :3, 3]
    starts = traj[env.start_frame]
    rows = spread_pairs(traj, env.start_frame, starts, env.goal_world, n_pairs, seed)
    pairs = np.stack([starts[rows], env.goal_world[rows]], axis=1)
    return cm, traj, pairs


def spread_pairs(
    traj: np.ndarray,
    start_frame: np.ndarray,
    starts: np.ndarray,
    goals: np.ndarray,
    n: int,
    seed: int = 0,
) -> np.ndarray:
    """Rows of at most ``n`` samples whose starts are evenly spaced along the trajectory, at
    least 1.5 median start-goal distances apart so that neighbouring pairs do not overlap
    (look-ahead goals lie on the path itself): the sample nearest each mark, a random one
    (``seed``) among samples that share a start."""
    if len(start_frame) == 0 or n <= 0:
        return np.zeros(0, np.int64)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(traj[:, :2], axis=0), axis=1))])
    s = arc[start_frame]
    chord = float(np.median(np.linalg.norm(goals[:, :2] - starts[:, :2], axis=1)))
    lo, span = float(s.min()), float(s.max() - s.min())
    gap = max(span / n, 1.5 * chord, 1e-9)
    marks = lo + gap * (np.arange(max(1, min(n, math.floor(span / gap) + 1))))
    order = np.lexsort((np.random.default_rng(seed).random(len(s)), s))
    ss = s[order]
    i = (
        np.clip(np.searchsorted(ss, marks), 1, len(ss) - 1)
        if len(ss) > 1
        else np.zeros(len(marks), np.intp)
    )
    if len(ss) > 1:
        # The nearer of the two neighbours; the first of equal starts is a random one.
        left = ss[i - 1]
        i = np.where(marks - left <= ss[i] - marks, np.searchsorted(ss, left), i)
    return np.unique(order[i])


__all__ = ["environment_overlay", "spread_pairs"]
