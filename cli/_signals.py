"""Signals from the first instant: SIGTERM and a Ctrl-C during start-up end ``mjca`` on one line.

Imported first (by ``cli/__init__.py``, before click, numpy or mjca load), so that:

- **SIGTERM** (``timeout``, systemd, job schedulers) raises ``Terminated``, a
  ``KeyboardInterrupt``, wherever Python is: a command then ends as on Ctrl-C (the frames done
  closed into a valid output with ``complete = false``), with exit code 143 instead of 130.
  Installed only where SIGTERM still has its default action (an embedding program's own
  handler is left alone).
- **Ctrl-C or SIGTERM while the libraries import** (before any command runs, so before any
  output exists): one line on stderr and exit 130 (143), not a traceback. That interrupt
  surfaces outside any code of mjca's, in the console script's import, so it is caught by
  ``sys.excepthook``, which Python calls for an exception nobody caught.

Standard library only: this must itself import in no time.
"""

from __future__ import annotations

import os
import signal
import sys
import threading

__all__ = ["EXIT_INTERRUPTED", "EXIT_TERMINATED", "Terminated", "exit_code", "install"]

EXIT_INTERRUPTED = 130  # 128 + SIGINT
EXIT_TERMINATED = 143  # 128 + SIGTERM


class Terminated(KeyboardInterrupt):
    """SIGTERM arrived: an interrupt (handled as Ctrl-C is), ending with exit code 143."""


def raise_terminated(signum, frame) -> None:
    raise Terminated


def exit_code(exc: BaseException | None) -> int:
    """143 if ``exc`` or an exception in its chain is ``Terminated``, else 130."""
    seen: set[int] = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, Terminated):
            return EXIT_TERMINATED
        seen.add(id(exc))
        exc = exc.__cause__ or (None if exc.__suppress_context__ else exc.__context__)
    return EXIT_INTERRUPTED


def _excepthook(previous):
    def hook(kind, value, tb):
        if issubclass(kind, KeyboardInterrupt):  # an interrupt nothing caught: start-up
            code = exit_code(value)
            what = "terminated (SIGTERM)" if code == EXIT_TERMINATED else "interrupted"
            try:
                sys.stderr.write(f"mjca: {what} while starting; nothing was written\n")
                sys.stderr.flush()
            finally:
                os._exit(code)
        previous(kind, value, tb)

    hook.mjca = True
    return hook


def install() -> None:
    """SIGTERM -> ``Terminated`` (where it has its default action) and the start-up hook."""
    if threading.current_thread() is threading.main_thread():
        try:
            if signal.getsignal(signal.SIGTERM) == signal.SIG_DFL:
                signal.signal(signal.SIGTERM, raise_terminated)
        except (ValueError, OSError):  # no signals here (an embedded interpreter)
            pass
    if not getattr(sys.excepthook, "mjca", False):
        sys.excepthook = _excepthook(sys.excepthook)
