"""Stage 6: looking at what ipmap made: rendered PNGs and `info` descriptions.

Names are imported from their modules on first use (PEP 562), so that importing
one module of the package does not import the others (and their numpy, scipy,
numba or Open3D)."""

from __future__ import annotations

import importlib
from typing import Any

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


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        value = getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
