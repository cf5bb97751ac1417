"""ipmap: turn robot recordings into training data for iPlanner-style local planners."""

from __future__ import annotations

__version__ = "0.2.0"

from ipmap.camera import Camera
from ipmap.errors import ConfigError, DataError, FormatError, InputError, IpmapError
from ipmap.frames import Frame, Sequence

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
