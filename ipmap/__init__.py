"""ipmap: turn robot recordings into training data for iPlanner-style local planners."""

from __future__ import annotations

__version__ = "0.3.0"

from typing import TYPE_CHECKING

from ipmap.errors import ConfigError, DataError, FormatError, InputError, IpmapError

if TYPE_CHECKING:
    from ipmap.camera import Camera
    from ipmap.frames import Frame, Sequence

#: Imported on first use: they pull in numpy and scipy, which the command line's start-up
#: (``ipmap --help``) and ``import ipmap.errors`` must not pay for.
_LAZY = {"Camera": "ipmap.camera", "Frame": "ipmap.frames", "Sequence": "ipmap.frames"}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'ipmap' has no attribute {name!r}")


__all__ = [
    "Camera",
    "ConfigError",
    "DataError",
    "FormatError",
    "Frame",
    "InputError",
    "IpmapError",
    "Sequence",
    "__version__",
]
