"""Error classes. The CLI prints ``str(error)`` on one line and exits non-zero.

Every message names the file (and line, topic or field) and what is wrong with it, so that a
user can fix the input without reading a traceback. A message that tells the user which
setting to change names it with :func:`setting`: the API and config files read the field
(``overwrite=True``), the command line its option (``--overwrite``).
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable

#: Brackets a setting named in a message (see :func:`setting`); a control character no path,
#: topic or value in a message holds.
_MARK = "\x1e"
_SETTING = re.compile(f"{_MARK}([^{_MARK}]*){_MARK}")
_NO_VALUE = object()


def setting(name: str, value: object = _NO_VALUE) -> str:
    """Name a setting (a config field, or an argument of an API function) in an error message,
    optionally with the value to give it. The message reads ``name`` or ``name=value`` (what
    the API and config files take); the CLI shows its option instead (``--name value``,
    ``--flag`` for True), see :meth:`IpmapError.cli_message`. A value that is a list of
    strings is a placeholder: ``intrinsics=(fx, fy, cx, cy)``, ``--intrinsics fx,fy,cx,cy``."""
    parts = [name] if value is _NO_VALUE else [name, value]
    return f"{_MARK}{json.dumps(parts)}{_MARK}"


def _api_value(value: object) -> str:
    if isinstance(value, list) and all(isinstance(v, str) for v in value):
        return f"({', '.join(value)})"
    return repr(value)


def render(text: str, option: Callable[..., str | None] | None = None) -> str:
    """``text`` with each :func:`setting` spelt out: as ``name=value`` (the API's spelling), or
    as ``option(name, *value)`` returns it (the CLI's), where that does not return None."""

    def one(m: re.Match) -> str:
        name, *value = json.loads(m.group(1))
        shown = option(name, *value) if option is not None else None
        if shown is not None:
            return shown
        return f"{name}={_api_value(value[0])}" if value else name

    return _SETTING.sub(one, text)


#: How to give a camera's intrinsics (``intrinsics=(fx, fy, cx, cy)``; on the command line
#: ``--intrinsics fx,fy,cx,cy``).
PASS_INTRINSICS = setting("intrinsics", ["fx", "fy", "cx", "cy"])


class IpmapError(Exception):
    """Base class of every error ipmap raises on purpose."""

    def __str__(self) -> str:
        return render(super().__str__())

    def cli_message(self, option: Callable[..., str | None]) -> str:
        """The message with the settings it names spelt as ``option`` spells them (the CLI
        passes one that returns its flags)."""
        return render(super().__str__(), option)


class InputError(IpmapError):
    """An input file or folder is missing, unreadable or not what it claims to be."""


class FormatError(InputError):
    """A file exists but its content does not parse (wrong count, not a number, ...)."""


class BagError(InputError):
    """A ROS bag cannot be read, or its topics and frames do not give a usable recording."""


class ConfigError(IpmapError):
    """An option or configuration value is invalid or inconsistent."""


class DataError(IpmapError):
    """The data is readable but unusable for the requested job (e.g. no valid depth)."""


def where(path: object, line: int | None = None) -> str:
    """Format a location as ``path`` or ``path:line`` for error messages."""
    return f"{path}:{line}" if line is not None else f"{path}"


def user_message(exc: BaseException, option: Callable[..., str | None] | None = None) -> str | None:
    """The one-line message for an error the user can act on (ipmap's own, the file system's,
    memory), or None for anything else (a bug, which deserves its traceback). ``option``:
    how the settings an IpmapError names are spelt (see :meth:`IpmapError.cli_message`)."""
    if isinstance(exc, IpmapError):
        return exc.cli_message(option) if option is not None else str(exc)
    if isinstance(exc, OSError):
        name = f"{exc.filename}: " if exc.filename else ""
        return f"{name}{exc.strerror or exc}"
    if isinstance(exc, MemoryError):
        return "out of memory (try a coarser resolution or fewer frames)"
    return None
