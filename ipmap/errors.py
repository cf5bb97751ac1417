"""Error classes. The CLI prints ``str(error)`` on one line and exits non-zero.

Every message names the file (and line, topic or field) and what is wrong with it, so that a
user can fix the input without reading a traceback.
"""

from __future__ import annotations


class IpmapError(Exception):
    """Base class of every error ipmap raises on purpose."""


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


def user_message(exc: BaseException) -> str | None:
    """The one-line message for an error the user can act on (ipmap's own, the file system's,
    memory), or None for anything else (a bug, which deserves its traceback)."""
    if isinstance(exc, IpmapError):
        return str(exc)
    if isinstance(exc, OSError):
        name = f"{exc.filename}: " if exc.filename else ""
        return f"{name}{exc.strerror or exc}"
    if isinstance(exc, MemoryError):
        return "out of memory (try a coarser resolution or fewer frames)"
    return None
