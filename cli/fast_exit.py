"""Ending the process without the interpreter's teardown, for commands that ask for it.

Once numba is loaded, Python's own finalisation (freeing numba's typing registries and
LLVM's compiled modules, object by object) takes 0.15-0.2 s: about a third of the time to
decode 300 depth frames, spent after every output is written. Commands that leave nothing
running behind them (no worker processes, no open files) call :func:`allow` when they have
finished; :func:`run` then flushes the standard streams and ends the process with its exit
status at once. Only ``ipmap``'s entry point uses :func:`run`: commands invoked in-process
(tests, scripts calling ``cli``) end as usual.
"""

from __future__ import annotations

import os
import sys
import threading
from collections.abc import Callable

_allowed = False


def allow() -> None:
    """This command's process may skip the interpreter's teardown."""
    global _allowed
    _allowed = True


def run(entry: Callable[[], None]) -> None:
    """Run ``entry`` (the command group in standalone mode, which ends in SystemExit)."""
    try:
        entry()
    except SystemExit as exc:
        code = exc.code
        others = [
            t for t in threading.enumerate() if t is not threading.main_thread() and not t.daemon
        ]
        if _allowed and not others and (code is None or isinstance(code, int)):
            try:
                for stream in (sys.stdout, sys.stderr):
                    if stream is not None:  # None: started with the stream closed
                        stream.flush()
            except (OSError, ValueError):
                raise exc from None  # let the interpreter report a closed or broken stream
            os._exit(code or 0)
        raise
