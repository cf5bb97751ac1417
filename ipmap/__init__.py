"""ipmap: turn robot recordings into training data for iPlanner-style local planners."""

from __future__ import annotations

__version__ = "0.7.1"

import importlib.util
import sys
import types
import warnings
from typing import TYPE_CHECKING

from ipmap.errors import ConfigError, DataError, FormatError, InputError, IpmapError

if TYPE_CHECKING:
    from ipmap.frames import Frame, Sequence
    from ipmap.geometry.camera import Camera

#: Imported on first use: they pull in numpy and scipy, which the command line's start-up
#: (``ipmap --help``) and ``import ipmap.errors`` must not pay for.
_LAZY = {"Camera": "ipmap.geometry.camera", "Frame": "ipmap.frames", "Sequence": "ipmap.frames"}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'ipmap' has no attribute {name!r}")


#: Modules that moved into subpackages in 0.4. Their old names still import (the same
#: module object), with a DeprecationWarning naming the new one; they go in 0.5.
_MOVED = {
    "ipmap.camera": "ipmap.geometry.camera",
    "ipmap.transforms": "ipmap.geometry.transforms",
    "ipmap.depth_io": "ipmap.formats.depth_image",
    "ipmap.extract": "ipmap.sources.extract",
    "ipmap._fusion_kernels": "ipmap.fusion._kernels",
    "ipmap.terrain": "ipmap.maps.terrain",
    "ipmap.esdf": "ipmap.maps.esdf",
    "ipmap.costmap": "ipmap.maps.costmap",
    "ipmap.cost_models": "ipmap.maps.cost_models",
    "ipmap.mapping": "ipmap.maps.build",
    "ipmap.iplanner_io": "ipmap.formats.iplanner_text",
    "ipmap._text_kernels": "ipmap.formats._text_kernels",
    "ipmap.render": "ipmap.inspect.render",
    "ipmap.info": "ipmap.inspect.info",
    "ipmap.synth": "ipmap.sim.synth",
    "ipmap.world": "ipmap.sim.world",
}


class _MovedModules:
    """Finder and loader of the old names (duck-typed: importing importlib.abc for the base
    classes cost every command 9 ms of start-up)."""

    def find_spec(self, fullname: str, path: object = None, target: object = None):
        if fullname not in _MOVED:
            return None
        return importlib.util.spec_from_loader(fullname, self)  # type: ignore[arg-type]

    def create_module(self, spec: object) -> None:
        return None

    def exec_module(self, module: types.ModuleType) -> None:
        new = _MOVED[module.__name__]
        warnings.warn(f"{module.__name__} is now {new}", DeprecationWarning, stacklevel=2)
        # The import system returns whatever sys.modules holds under the name it loaded.
        sys.modules[module.__name__] = importlib.import_module(new)


# First: for these names only, ahead of any finder that still sees the old files.
sys.meta_path.insert(0, _MovedModules())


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
