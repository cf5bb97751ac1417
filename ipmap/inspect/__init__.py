"""Stage 6: looking at what ipmap made: rendered PNGs and `info` descriptions.

Names are imported from their modules on first use (:mod:`ipmap._lazy`)."""

from __future__ import annotations

from ipmap._lazy import lazy_exports

#: Public name -> the module of this package that defines it.
_EXPORTS: dict[str, str] = {
    "LayerStyle": "render",
    "LinearNorm": "render",
    "Scale": "render",
    "ThresholdNorm": "render",
    "View": "render",
    "cell_scale": "render",
    "colorize": "render",
    "colours": "render",
    "crop_window": "render",
    "describe": "info",
    "describe_dataset": "info",
    "describe_output": "info",
    "describe_ply": "info",
    "describe_source": "info",
    "fmt": "render",
    "layer_array": "render",
    "layer_scale": "render",
    "legend": "render",
    "lut": "render",
    "nice_ceil": "render",
    "nice_step": "render",
    "nice_ticks": "render",
    "pad_to": "render",
    "render_esdf3d_slices": "render",
    "render_layer": "render",
    "render_panel": "render",
    "titled": "render",
    "titled_line": "render",
    "write_png": "render",
}

__all__ = sorted(_EXPORTS)

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
