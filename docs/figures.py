"""Render the pictures of the documentation (docs/img/*.png) with ipmap itself.

    python docs/figures.py            # from the repository root, in ipmap's environment

Every picture is a map ipmap builds from a synthetic scene (``ipmap.sim.synth``, exact
geometry, ray-cast depth frames) and draws with ``ipmap.inspect.render``, the renderer of
``ipmap render``. The scenes are rendered with few frames at 0.1 m cells so that this takes
under a minute and each PNG stays small; the same input gives the same files.
"""

from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # this checkout's ipmap, not an installed copy

from ipmap.config import TerrainConfig  # noqa: E402
from ipmap.inspect.render import crop_window, render_layer  # noqa: E402
from ipmap.maps.build import MapConfig  # noqa: E402
from ipmap.maps.cost_models import CostConfig  # noqa: E402
from ipmap.maps.costmap import CostMap  # noqa: E402
from ipmap.pipeline import build_map  # noqa: E402
from ipmap.sim.synth import ramp_platform_scene, write_demo_scene  # noqa: E402

OUT = ROOT / "docs" / "img"
#: largest side of a map area in pixels: big enough to read, small enough for < 150 KB
MAX_PX = 560
FRAMES = 120
RESOLUTION_M = 0.1


def _map(scene: Path, out: Path, **cost: object) -> CostMap:
    terrain = TerrainConfig(mode=str(cost.pop("terrain", "relative")))
    cfg = MapConfig(terrain=terrain, cost=CostConfig(resolution_m=RESOLUTION_M, **cost))
    build_map(scene, out, map_cfg=cfg)
    return CostMap.load(out)


def _write(name: str, cm: CostMap, layer: str, title: str, trajectory: bool = False) -> None:
    traj = cm.trajectory_xyz if trajectory else None
    img = render_layer(cm, layer, traj, max_px=MAX_PX, min_px=MAX_PX, title=title)
    path = OUT / name
    # PNG's strongest compression: the pictures are committed, so bytes matter more than time
    ok, data = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    if not ok:
        raise SystemExit(f"{path}: cannot encode the picture")
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(data.tobytes())
    os.replace(tmp, path)
    print(
        f"{path.relative_to(ROOT)}: {img.shape[1]}x{img.shape[0]}, "
        f"{path.stat().st_size / 1024:.0f} KB"
    )


def main() -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="ipmap-figures-") as tmp:
        tmp = Path(tmp)
        garage = write_demo_scene(tmp / "garage", seed=0, n_frames=FRAMES)
        esdf = _map(garage, tmp / "map_esdf")
        _write(
            "garage-cost-esdf.png",
            esdf,
            "cost",
            "cost, esdf model (relative terrain), demo garage",
            trajectory=True,
        )
        _write("garage-occupancy.png", esdf, "occupancy", "occupancy, demo garage")
        _write("garage-esdf.png", esdf, "esdf", "esdf: signed distance (m), demo garage")
        # a corner of the garage, where boxes seen from one or two sides are solid
        centre = np.array([0.0, 8.5])
        _write(
            "garage-esdf-detail.png",
            crop_window(esdf, centre, 3.5),
            "esdf",
            "esdf near the north wall: boxes seen from outside are negative all through",
        )
        ipl = _map(garage, tmp / "map_iplanner", model="iplanner", terrain="absolute")
        _write(
            "garage-cost-iplanner.png",
            ipl,
            "cost",
            "cost, iplanner model (absolute terrain), demo garage",
        )
        ramp = write_demo_scene(tmp / "ramp", n_frames=FRAMES, spec=ramp_platform_scene())
        rm = _map(ramp, tmp / "map_ramp")
        _write(
            "ramp-height.png",
            rm,
            "height",
            "ground_height (m): ramp to a 0.8 m platform",
            trajectory=True,
        )
        _write("ramp-slope.png", rm, "slope", "slope (rad) over the robot's footprint")
        _write(
            "ramp-traversable.png",
            rm,
            "traversable",
            "traversable: slope and step within the limits",
        )
        _write("ramp-cost.png", rm, "cost", "cost: the platform's drop-offs are obstacle edges")


if __name__ == "__main__":
    main()
