"""The Python API on the built-in synthetic scene: source -> cloud -> cost map -> image.

python examples/api_demo.py [OUT_DIR]      (default: out/api_demo)
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from ipmap.config import FusionConfig, SourceConfig
from ipmap.fusion.voxels import fuse
from ipmap.inspect.render import render_panel, write_png
from ipmap.maps.build import MapConfig, build_cost_map
from ipmap.sim.synth import load_scene_spec, write_demo_scene
from ipmap.sources import open_source


def main(out: Path) -> None:
    scene = write_demo_scene(out / "scene", seed=0, n_frames=120)
    seq = open_source(scene, SourceConfig(stride=1))
    result = fuse(seq, FusionConfig(voxel_size_m=0.05))
    print("fusion:", result.summary())

    spec = load_scene_spec(scene)
    err = spec.surface_distance(result.points)
    print(
        f"fused points vs analytic surfaces: median {np.median(err) * 1e3:.1f} mm, "
        f"max {err.max() * 1e3:.1f} mm"
    )

    cfg = MapConfig()
    cfg.cost.robot_radius_m = 0.35
    cost_map, summary = build_cost_map(result.points, cfg, trajectory_xyz=seq.T_world_cam[:, :3, 3])
    cost_map.save(out / "map.h5")
    write_png(out / "map.png", render_panel(cost_map, trajectory=seq.T_world_cam[:, :3, 3]))
    xy = seq.T_world_cam[::20, :2, 3]
    print("cost along the path:", np.round(cost_map.sample("cost", xy), 3))
    print("map:", summary["grid_cells"], "cells; image:", out / "map.png")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path("out") / "api_demo")
