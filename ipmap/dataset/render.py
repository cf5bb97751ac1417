"""A dataset environment drawn on its map: trajectory and a sample of start/goal pairs."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ipmap.errors import ConfigError


def environment_overlay(root: Path, env_name: str | None, n_pairs: int = 40, seed: int = 0):
    """(cost map, camera trajectory (N, 3), start/goal world pairs (M, 2, 3))."""
    from ipmap.dataset.reader import DatasetReader

    reader = DatasetReader(root, split=None)
    names = [e.name for e in reader.envs]
    if env_name is None:
        if len(names) != 1:
            raise ConfigError(f"{root}: choose an environment with --env ({', '.join(names)})")
        env_name = names[0]
    if env_name not in names:
        raise ConfigError(f"{root}: no environment {env_name!r} (have: {', '.join(names)})")
    k = names.index(env_name)
    env = reader.envs[k]
    cm = reader.cost_map(k)
    rows = np.arange(len(env.start_frame))
    if len(rows) > n_pairs:
        rows = np.sort(np.random.default_rng(seed).choice(rows, n_pairs, replace=False))
    starts = env.T_world_base[env.start_frame[rows], :3, 3]
    pairs = np.stack([starts, env.goal_world[rows]], axis=1)
    return cm, env.T_world_base[:, :3, 3], pairs


__all__ = ["environment_overlay"]
