"""The demo's training set gives a planner something to learn: some straight lines from start
to goal run into obstacles (the training example in docs/cli.md trains on it)."""

from __future__ import annotations

import numpy as np
import pytest

from tests.support import run_cli


def straight_line_collisions(root, split: str) -> tuple[float, int]:
    """Share of samples whose straight line to the goal (51 points, as the trainer samples
    its baseline) has a point costing more than the map's collision threshold."""
    from ipmap.dataset import DatasetReader
    from ipmap.dataset.goals import collision_cost

    r = DatasetReader(root, split=split)
    hits = []
    for k, env in enumerate(r.envs):
        cm = r.cost_map(k)
        rows = r.sample_row[r.sample_env == k]
        goal = env.goal_start[rows]
        T = env.T_world_base[env.start_frame[rows]]
        line = np.linspace(0.0, 1.0, 51)[None, :, None] * goal[:, None, :]
        world = np.einsum("nij,ntj->nti", T[:, :3, :3], line) + T[:, None, :3, 3]
        cost = cm.sample("cost", world[..., :2].reshape(-1, 2)).reshape(len(goal), -1)
        hits.append(np.nanmax(cost, axis=1) > collision_cost(cm))
    h = np.concatenate(hits)
    return float(h.mean()), len(h)


@pytest.mark.slow
def test_demo_training_set_has_something_to_learn(tmp_path):
    r = run_cli("demo", "-o", tmp_path / "d", "--frames", "60")
    assert r.exit_code == 0, r.output
    root = tmp_path / "d" / "dataset_costmap"
    assert str(root) in r.output
    from ipmap.dataset import DatasetReader

    reader = DatasetReader(root, split=None)
    assert reader.envs[0].goal_frame.max() == -1  # goals sampled on the map
    assert reader.depth_m(0, 0).shape == (96, 160)
    for split in ("train", "val"):
        fraction, n = straight_line_collisions(root, split)
        assert n > 0 and 0 < fraction < 0.5, (split, fraction, n)
