"""Stage 3: point cloud -> cost map: terrain analysis, ESDF, cost models, CostMap.

Names are imported from their modules on first use (:mod:`ipmap._lazy`)."""

from __future__ import annotations

from ipmap._lazy import lazy_exports

#: Public name -> the module of this package that defines it.
_EXPORTS: dict[str, str] = {
    "CostInputs": "cost_models",
    "CostLayers": "cost_models",
    "CostMap": "costmap",
    "CostPlan": "cost_models",
    "ESDFCostModel": "cost_models",
    "Grid2D": "costmap",
    "GridCostModel": "cost_models",
    "IPlannerRecipeMap": "cost_models",
    "IPlannerRecipeModel": "cost_models",
    "MapTimings": "build",
    "TerrainResult": "terrain",
    "analyse": "terrain",
    "build_cost_map": "build",
    "check_hdf5_links": "costmap",
    "classify": "terrain",
    "distance_and_nearest": "esdf",
    "esdf_3d": "esdf",
    "esdf_cost": "cost_models",
    "grid_around": "costmap",
    "iplanner_recipe_cost": "cost_models",
    "iplanner_recipe_grid": "cost_models",
    "iplanner_recipe_obstacles": "cost_models",
    "numba_module": "esdf",
    "occupancy_grid": "build",
    "signed_distance": "esdf",
    "solid_interiors": "build",
    "surface_offsets": "build",
    "voxel_surface": "esdf",
}

__all__ = sorted(_EXPORTS)

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
