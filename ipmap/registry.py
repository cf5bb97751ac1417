"""The extension points: source kinds, cost models and export formats, each a registry of
objects that follow a Protocol.

A registry maps names to entries. The built-in entries are declared here by name and module
(a plug-in mapping, as rosbags maps storage names to readers): their names are known without
importing anything heavy, so the command line lists them and config files are checked
against them without numpy, and the module is imported the first time an entry is asked
for. Each module registers its own entry when imported (``SOURCE_KINDS.register(...)``), and
code outside ipmap registers its entries the same way, before it calls the public API or the
command line. See docs/extending.md.

This module imports nothing beyond :mod:`ipmap.errors`.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any, Generic, Protocol, TypeVar

from ipmap.errors import ConfigError, InputError

if TYPE_CHECKING:
    from ipmap.config import ExportConfig, SourceConfig
    from ipmap.frames import Sequence
    from ipmap.maps.cost_models import CostInputs, CostPlan


class Named(Protocol):
    """What every registry entry has: the name users pick it by."""

    @property
    def name(self) -> str: ...


T = TypeVar("T", bound=Named)


def join_choices(names: Iterable[str], last: str = "or") -> str:
    """``a, b or c``."""
    names = list(names)
    return names[0] if len(names) == 1 else f"{', '.join(names[:-1])} {last} {names[-1]}"


class Registry(Generic[T]):
    """Entries by name, in registration order (built-ins first, in their declared order).

    ``builtins``: name -> the module that registers that entry when imported. ``aliases``:
    other accepted spellings -> name (what an output records is always the entry's name).
    """

    def __init__(
        self,
        what: str,
        builtins: Mapping[str, str] | None = None,
        aliases: Mapping[str, str] | None = None,
    ) -> None:
        self.what = what
        self._modules: dict[str, str] = dict(builtins or {})
        self._entries: dict[str, T] = {}
        self._aliases: dict[str, str] = dict(aliases or {})

    # -- names: never import anything --------------------------------------------------------
    def names(self) -> tuple[str, ...]:
        """Every name, built-ins first in their declared order, then in registration order."""
        return (*self._modules, *(n for n in self._entries if n not in self._modules))

    def __contains__(self, name: object) -> bool:
        return isinstance(name, str) and (
            name in self._aliases or name in self._modules or name in self._entries
        )

    def canonical(self, name: str) -> str:
        """The entry name ``name`` stands for (itself, or what it is an alias of)."""
        if name not in self:
            raise self.unknown(name)
        return self._aliases.get(name, name)

    def unknown(self, name: object) -> ConfigError:
        """The one-line error for a name that is not registered."""
        return ConfigError(f"unknown {self.what} {name!r} (choose from {', '.join(self.names())})")

    # -- entries ------------------------------------------------------------------------------
    def register(self, entry: T, *, aliases: Iterable[str] = (), replace: bool = False) -> T:
        """Add ``entry`` under ``entry.name`` (and ``aliases``); returns it. A name already
        taken (also a built-in's, before its module is imported) is refused unless
        ``replace``."""
        name = entry.name
        if not isinstance(name, str) or not name:
            raise ValueError(f"a {self.what} needs a non-empty name, got {name!r}")
        if name in self._aliases:
            raise ValueError(f"{self.what} {name!r} is already registered (as an alias)")
        builtin = self._modules.get(name) == type(entry).__module__
        if builtin and name in self._entries:  # replaced before its own module was imported
            return entry
        taken = name in self._entries or (name in self._modules and not builtin)
        if taken and not replace:
            raise ValueError(f"{self.what} {name!r} is already registered")
        aliases = list(aliases)
        for alias in aliases:
            if alias in self and self._aliases.get(alias) != name:
                raise ValueError(f"{self.what} {alias!r} is already registered")
        self._entries[name] = entry
        self._aliases.update(dict.fromkeys(aliases, name))
        return entry

    def unregister(self, name: str) -> None:
        """Remove a registered entry and its aliases (a built-in stays declared: asking for it
        again imports nothing, as its module was imported already; re-register it)."""
        self._entries.pop(name, None)
        self._aliases = {a: n for a, n in self._aliases.items() if n != name}

    def get(self, name: str) -> T:
        """The entry called ``name`` (or an alias of it), importing its module when it is a
        built-in not loaded yet; an unknown name is a ConfigError listing the choices."""
        key = self.canonical(name)
        if key not in self._entries and key in self._modules:
            importlib.import_module(self._modules[key])
            if key not in self._entries:  # a wiring mistake in ipmap itself, not bad input
                raise RuntimeError(f"{self._modules[key]} did not register {self.what} {key!r}")
        if key not in self._entries:
            raise self.unknown(name)
        return self._entries[key]

    def find(self, name: str) -> T | None:
        """The entry called ``name``, or None when there is none."""
        return self.get(name) if name in self else None

    def entries(self) -> list[T]:
        """Every entry, in :meth:`names` order (importing the built-ins' modules)."""
        return [self.get(n) for n in self.names()]


# -- source kinds ---------------------------------------------------------------------------
class SourceKind(Protocol):
    """A kind of recording: how to recognise one and open it as a :class:`Sequence`."""

    name: str
    """The ``source_type`` value, recorded as ``Sequence.kind``."""
    description: str
    """What it reads, in the plural (``TUM folders with depth.txt and groundtruth.txt``): the
    "not a known source" error lists these."""
    own_fields: frozenset[str]
    """SourceConfig fields that mean something to this kind only: every other kind refuses
    them when they are set (silently ignoring them would hide a wrong recording or option).
    The fields every kind takes (stride, frame and keyframe selection) are never listed."""

    def looks_like(self, path: Path) -> bool:
        """Is ``path`` (an existing file or folder) a recording of this kind? Cheap: file
        names and layout, no decoding."""
        ...

    def open(self, paths: list[Path], cfg: SourceConfig) -> Sequence:
        """Open the recording (one path, or several files of one recording) with the
        kind's settings from ``cfg``; frame selection is applied by the caller."""
        ...


def one_folder(paths: list[Path], kind: str) -> Path:
    """The single folder a folder source reads (the errors when it is not one)."""
    if len(paths) > 1:
        raise ConfigError("give one source folder (several files only for ROS 1 bags)")
    if not paths[0].is_dir():
        raise InputError(f"{paths[0]}: not a folder (source type {kind})")
    return paths[0]


#: Detection tries the kinds in this order.
SOURCE_KINDS: Registry[SourceKind] = Registry(
    "source type",
    {
        "iplanner": "ipmap.sources.iplanner",
        "tum": "ipmap.sources.tum",
        "7scenes": "ipmap.sources.sevenscenes",
        "rosbag": "ipmap.sources.rosbag",
    },
)


# -- cost models ----------------------------------------------------------------------------
class CostModel(Protocol):
    """A cost layer recipe. ``build_cost_map`` calls :meth:`build` after terrain analysis;
    the plan names the grid the map is built on, and the cost function it calls once the
    occupancy and 2-D ESDF layers exist on that grid."""

    name: str
    """The ``cost.model`` value, recorded in the map."""
    description: str
    """One line: what the cost is."""
    collision_cost: float
    """Cost above which a point counts as a collision (goal sampling, training, renders)."""

    def fusion_voxel_m(self, resolution_m: float) -> float:
        """The fusion voxel for a map of this cell size (when the user sets none)."""
        ...

    def build(self, inputs: CostInputs) -> CostPlan:
        """The grid of the map, and how to make its cost (a model that makes the cost from
        the points alone computes it here)."""
        ...


COST_MODELS: Registry[CostModel] = Registry(
    "cost model",
    {
        "esdf": "ipmap.maps.cost_models",
        "iplanner": "ipmap.maps.cost_models",
    },
)


# -- export formats -------------------------------------------------------------------------
ProgressFactory = Callable[[int, str], Any]


class ExportFormat(Protocol):
    """A way to write one recording and its cost map as training data."""

    name: str
    """The ``format`` value of ExportConfig, recorded in what it writes."""
    description: str
    """One line: what it writes."""

    def write(
        self,
        source: Path | str | list,
        map_dir: Path,
        out_dir: Path,
        name: str,
        src_cfg: SourceConfig,
        cfg: ExportConfig,
        progress_factory: ProgressFactory | None = None,
        frame_hook: Callable | None = None,
    ) -> dict:
        """Add environment ``name`` (or replace it, with ``cfg.overwrite``) under
        ``out_dir``; returns a JSON-friendly summary (``export_dataset``'s result)."""
        ...


EXPORT_FORMATS: Registry[ExportFormat] = Registry(
    "export format",
    {
        "hdf5": "ipmap.dataset.writer",
        "iplanner": "ipmap.dataset.iplanner_export",
    },
)


__all__ = [
    "COST_MODELS",
    "EXPORT_FORMATS",
    "SOURCE_KINDS",
    "CostModel",
    "ExportFormat",
    "Registry",
    "SourceKind",
    "join_choices",
    "one_folder",
]
