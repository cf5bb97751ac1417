"""What ipmap writes, replaces and deletes, and how.

* Every output is written under a temporary sibling name (:func:`temp_path`) and renamed
  into place, so no half-written file or folder ever carries the final name.
* A folder is replaced by renames, never by deleting first (:func:`swap_in`): the complete
  new folder waits beside the old one, the old one is renamed aside, the new one renamed in,
  and only then is the old one deleted. A kill at any point leaves one complete copy under a
  name the next run recognises (:func:`recover_siblings` puts it back or clears it away).
* ipmap replaces or deletes only what it wrote itself: a folder whose owner file
  (:data:`OWNER_FILE`) lists every entry in it, or whose entries all carry names ipmap writes
  there. Anything else in it, a symbolic link included, makes ipmap refuse, and no deletion
  ever goes through a symbolic link.
* A folder many runs write into (a dataset) is locked (:class:`DirLock`): one writer at a
  time, the others refused with the holder's process id; a dead holder's lock is taken over.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import re
import shutil
from collections.abc import Callable, Iterator
from pathlib import Path

from ipmap import __version__
from ipmap.errors import InputError, setting

TEMP_TAG = ".tmp"
OLD_TAG = ".old"
OWNER_FILE = ".ipmap-owned.json"
OWNER_FORMAT = "ipmap.owned"
LOCK_FILE = ".ipmap.lock"
#: A sibling made by :func:`temp_path` or :func:`aside_path`: ``.<name>.tmp<pid>[.<ext>]``.
_LEFTOVER = re.compile(r"^\.(?P<base>.+?)\.(?P<tag>tmp|old)(?P<pid>\d+)(?P<ext>\.[^.]*)?$")

#: ``own(relative_path)``: whether ipmap writes an entry of that name in a folder.
Own = Callable[[str], bool]


def temp_path(path: Path | str, keep_suffix: bool = False) -> Path:
    """A hidden sibling of ``path`` to write before renaming it into place; the process id
    keeps concurrent writers apart. ``keep_suffix`` for writers that choose the format by the
    file extension (OpenCV, Open3D)."""
    path = Path(path)
    if keep_suffix:
        return path.with_name(f".{path.stem}{TEMP_TAG}{os.getpid()}{path.suffix}")
    return path.with_name(f".{path.name}{TEMP_TAG}{os.getpid()}")


@contextlib.contextmanager
def replacing(path: Path | str, keep_suffix: bool = False) -> Iterator[Path]:
    """A :func:`temp_path` of ``path`` to write in the block; renamed over ``path`` when the
    block ends, removed when it raises anything (a full disk, Ctrl-C): the old file stays,
    and no temporary one."""
    tmp = temp_path(path, keep_suffix)
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def aside_path(path: Path | str) -> Path:
    """Where :func:`swap_in` keeps the old ``path`` until the new one is committed."""
    path = Path(path)
    return path.with_name(f".{path.name}{OLD_TAG}{os.getpid()}")


def is_temp_name(name: str) -> bool:
    """True for a name :func:`temp_path` or :func:`aside_path` makes (a leftover when its
    writer was killed)."""
    return (name.startswith(".") and TEMP_TAG in name) or _LEFTOVER.match(name) is not None


def leftover_of(name: str) -> tuple[str, str, int] | None:
    """(base name, "tmp" or "old", writer's pid) of a temporary or aside name, else None."""
    m = _LEFTOVER.match(name)
    if m is None:
        return None
    base = m["base"] + (m["ext"] or "") if m["tag"] == "tmp" and m["ext"] else m["base"]
    return base, m["tag"], int(m["pid"])


def pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's live process
        return True
    return True


# -- deleting -------------------------------------------------------------------------------


def remove_tree(path: Path | str) -> None:
    """Delete a file or folder ipmap wrote. A symbolic link is left alone (neither followed
    nor removed), and links inside a folder are removed as links, never followed."""
    path = Path(path)
    if path.is_symlink() or not path.exists():
        return
    if path.is_dir():
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)


def refuse_link(path: Path | str) -> None:
    """ipmap writes and deletes only in real folders: a link where its own folder should be
    (``envs``, ``.staging``, a map folder) is refused, so nothing outside is ever touched."""
    path = Path(path)
    if path.is_symlink():
        raise InputError(
            f"{path}: is a symbolic link; ipmap writes and deletes only inside "
            f"its own folders, never through a link"
        )


# -- ownership ------------------------------------------------------------------------------


def _walk(folder: Path) -> list[tuple[str, bool]]:
    """(relative path, is a symbolic link) of every entry under ``folder``, links not
    followed."""
    out = []
    stack = [(folder, "")]
    while stack:
        here, prefix = stack.pop()
        with os.scandir(here) as it:
            for e in it:
                rel = f"{prefix}{e.name}"
                link = e.is_symlink()
                out.append((rel, link))
                if not link and e.is_dir():
                    stack.append((Path(e.path), rel + "/"))
    return sorted(out)


def read_owner(folder: Path | str) -> dict | None:
    """The owner record ipmap left in ``folder`` (None: none, or not ipmap's)."""
    path = Path(folder) / OWNER_FILE
    if path.is_symlink() or not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) and data.get("format") == OWNER_FORMAT else None


def write_owner(folder: Path | str, kind: str, names: list[str] | None = None) -> None:
    """Record that ipmap wrote ``folder``: ``names`` (default: every entry now in it), the
    kind of folder and the ipmap version."""

    folder = Path(folder)
    if names is None:
        names = [rel for rel, _ in _walk(folder) if rel != OWNER_FILE]
    record = {
        "format": OWNER_FORMAT,
        "kind": kind,
        "ipmap_version": __version__,
        "files": sorted(set(names) - {OWNER_FILE}),
    }
    with replacing(folder / OWNER_FILE) as tmp:
        tmp.write_text(json.dumps(record, indent=0))


def add_owned(folder: Path | str, kind: str, names: list[str]) -> None:
    """Add ``names`` to the owner record of ``folder`` (creating it)."""
    old = read_owner(folder)
    listed = old.get("files") if old else None
    if not isinstance(listed, list):
        listed = []
    write_owner(folder, kind, [str(n) for n in listed] + list(names))


def foreign_entries(folder: Path | str, own: Own | None = None) -> list[str]:
    """Entries under ``folder`` that ipmap did not write: not listed in its owner record (or,
    without one, not accepted by ``own``); symbolic links always count."""
    folder = Path(folder)
    record = read_owner(folder)
    listed = set(record["files"]) if record and isinstance(record.get("files"), list) else None
    out = []
    for rel, link in _walk(folder):
        if rel == OWNER_FILE and listed is not None:
            continue
        ok = (rel in listed) if listed is not None else (own is not None and own(rel))
        if link or not ok:
            out.append(rel)
    # Report the top of each foreign part, not every file inside a foreign folder.
    bad = set(out)
    return [
        r
        for r in out
        if not any("/".join(r.split("/")[:k]) in bad for k in range(1, r.count("/") + 1))
    ]


def is_empty(folder: Path) -> bool:
    with os.scandir(folder) as it:
        return not any(e.name != LOCK_FILE for e in it)


def holds_something(path: Path) -> bool:
    """Whether ``path`` is an existing folder with something in it (its lock file aside);
    False when it is absent or empty. A link or a file there is refused."""
    refuse_link(path)
    if not path.exists():
        return False
    if not path.is_dir():
        raise InputError(f"{path}: exists and is not a folder")
    return not is_empty(path)


def check_replaceable(path: Path | str, overwrite: bool, own: Own | None = None) -> None:
    """Refuse to replace ``path`` unless it is absent or empty, or ``overwrite`` is given and
    everything in it is ipmap's own (see :func:`foreign_entries`)."""
    path = Path(path)
    if not holds_something(path):
        return
    if not overwrite:
        raise InputError(f"{path}: already exists (use {setting('overwrite', True)} to replace it)")
    foreign = foreign_entries(path, own)
    if foreign:
        more = f" and {len(foreign) - 1} more" if len(foreign) > 1 else ""
        raise InputError(
            f"{path}: holds {foreign[0]!r}{more}, which ipmap did not write; "
            f"refusing to replace it (move that away, or choose another folder)"
        )


# -- replacing ------------------------------------------------------------------------------


def swap_in(new: Path | str, final: Path | str) -> Path | None:
    """Rename the complete folder ``new`` to ``final``. An old ``final`` is renamed aside
    first and its new name returned: the caller deletes it (:func:`remove_tree`) once the
    change is recorded. Between the two renames the old copy is complete under its aside
    name, which :func:`recover_siblings` renames back."""
    new, final = Path(new), Path(final)
    refuse_link(final)
    aside = None
    if final.exists():
        aside = aside_path(final)
        remove_tree(aside)
        os.rename(final, aside)
    os.rename(new, final)
    return aside


def recover_siblings(final: Path | str, any_pid: bool = False) -> None:
    """Clear what a killed writer of ``final`` left beside it: an old copy renamed aside is
    renamed back when ``final`` is missing (the kill came between the two renames of
    :func:`swap_in`) and deleted otherwise; a half-written temporary folder is deleted. Only
    leftovers of dead processes are touched, unless ``any_pid`` (the caller holds the lock)."""
    final = Path(final)
    parent = final.parent
    if not parent.is_dir() or parent.is_symlink():
        return
    found = []
    for p in parent.iterdir():
        info = leftover_of(p.name)
        if info is None or p.is_symlink() or info[0] != final.name:
            continue
        if info[2] == os.getpid() or any_pid or not pid_alive(info[2]):
            found.append((info[1] != "old", p))  # asides first
    for is_tmp, p in sorted(found):
        if not is_tmp and not final.exists() and not final.is_symlink():
            os.rename(p, final)
        else:
            remove_tree(p)


class AtomicFolder:
    """Assemble a folder under a temporary sibling name and swap it in on success (removing
    it on failure), so no half-written folder ever carries the final name. An existing
    folder is replaced only with ``overwrite`` and only when all of it is ipmap's (see
    :func:`check_replaceable`; ``own`` accepts the names of folders written before owner
    records existed). ``marker`` records what was written in :data:`OWNER_FILE`."""

    def __init__(
        self,
        out: Path | str,
        overwrite: bool = True,
        own: Own | None = None,
        marker: bool = True,
        kind: str = "folder",
    ):
        self.out = Path(out)
        self.overwrite, self.own, self.marker, self.kind = overwrite, own, marker, kind
        self.tmp = temp_path(self.out)
        self.made: list[Path] = []
        """Parent folders this created (removed again, when empty, on failure)."""

    def __enter__(self) -> Path:
        recover_siblings(self.out)
        check_replaceable(self.out, self.overwrite, self.own)
        remove_tree(self.tmp)
        parent = self.out.parent
        while not parent.exists() and parent != parent.parent:
            self.made.append(parent)
            parent = parent.parent
        self.tmp.mkdir(parents=True)
        return self.tmp

    def _failed(self) -> None:
        remove_tree(self.tmp)
        for p in self.made:  # innermost first: no empty output folders are left behind
            with contextlib.suppress(OSError):
                p.rmdir()

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self._failed()
            return
        try:
            if self.marker:
                write_owner(self.tmp, self.kind)
            check_replaceable(self.out, self.overwrite, self.own)  # it may have changed since
            aside = swap_in(self.tmp, self.out)
        except BaseException:
            self._failed()
            raise
        if aside is not None:
            remove_tree(aside)


# -- locking --------------------------------------------------------------------------------


class DirLock:
    """An exclusive lock on a folder (``flock`` on :data:`LOCK_FILE` in it, which records the
    holder's pid). A second run is refused at once with that pid; the lock of a process that
    died is free again (the kernel drops it), so it is simply taken over. The folder is
    created when missing, and removed again on release when nothing was put in it."""

    def __init__(self, root: Path | str, what: str = "folder"):
        self.root, self.what = Path(root), what
        self.fd: int | None = None
        self.created = False

    def __enter__(self) -> DirLock:
        root = self.root
        if root.exists() and not root.is_dir():
            raise InputError(f"{root}: exists and is not a folder")
        self.created = not root.exists()
        root.mkdir(parents=True, exist_ok=True)
        path = root / LOCK_FILE
        while True:
            try:
                fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644)
            except OSError as exc:  # ELOOP: a link planted where the lock file goes
                self._undo()
                raise InputError(f"{path}: cannot open the lock file ({exc.strerror})") from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = os.read(fd, 32).decode(errors="replace").strip() or "?"
                os.close(fd)
                self._undo()
                raise InputError(
                    f"{root}: {self.what} is in use by pid {holder} (another "
                    f"ipmap run); try again when it has finished"
                ) from None
            try:
                same = os.path.samestat(os.fstat(fd), os.stat(path, follow_symlinks=False))
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)  # the holder removed the file as we opened it: lock the new one
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self.fd = fd
        return self

    def _undo(self) -> None:
        if self.created:
            with contextlib.suppress(OSError):  # something was put in it after all
                self.root.rmdir()

    def __exit__(self, *exc) -> None:
        if self.fd is None:
            return
        with contextlib.suppress(OSError):  # removed while held: no one locks a stale file
            os.unlink(self.root / LOCK_FILE)
        os.close(self.fd)
        self.fd = None
        if self.created and self.root.is_dir() and is_empty(self.root):
            self._undo()


__all__ = [
    "LOCK_FILE",
    "OWNER_FILE",
    "AtomicFolder",
    "DirLock",
    "add_owned",
    "aside_path",
    "check_replaceable",
    "foreign_entries",
    "holds_something",
    "is_temp_name",
    "leftover_of",
    "pid_alive",
    "read_owner",
    "recover_siblings",
    "refuse_link",
    "remove_tree",
    "swap_in",
    "temp_path",
    "write_owner",
]
