"""Ctrl-C during a long command: stop at the next frame, not in the middle of one.

Python raises ``KeyboardInterrupt`` wherever the main thread happens to be when SIGINT arrives.
Inside a compiled (numba) call, that can surface as ``SystemError: ... returned a result with an
exception set`` instead, which reads as a processing failure (exit 1) rather than an interrupt
(exit 130). So the long commands (``filter``, ``simulate``, ``demo``) take the first Ctrl-C as a
request: their progress callback raises ``KeyboardInterrupt`` at the next frame boundary, where
the library closes what it finished. A second Ctrl-C raises at once, as Python would.

SIGTERM is the same request (``cli._signals.Terminated``, a ``KeyboardInterrupt``), ending with
exit code 143 instead of 130.
"""

from __future__ import annotations

import signal
import sys
import threading

import click

from ._signals import EXIT_INTERRUPTED, EXIT_TERMINATED, Terminated, exit_code, raise_terminated

__all__ = ["EXIT_INTERRUPTED", "EXIT_TERMINATED", "StopRequest", "Terminated", "exit_if_interrupt", "is_interrupt"]


def is_interrupt(exc: BaseException) -> bool:
    """True if ``exc`` is a ``KeyboardInterrupt`` or was raised because of one, as a compiled
    call's ``SystemError`` is: the chain a traceback shows (``__cause__``, or ``__context__``
    unless suppressed with ``from None``) holds one."""
    seen: set[int] = set()
    current: BaseException | None = exc
    while current is not None and id(current) not in seen:
        if isinstance(current, KeyboardInterrupt):
            return True
        seen.add(id(current))
        if current.__cause__ is not None:
            current = current.__cause__
        elif not current.__suppress_context__:
            current = current.__context__
        else:
            current = None
    return False


def exit_if_interrupt(exc: BaseException, message: str) -> None:
    """If ``exc`` is an interrupt (``is_interrupt``), say ``message`` on stderr and exit 130
    (143 for SIGTERM, where the message's first "interrupted" says "terminated (SIGTERM)")."""
    if is_interrupt(exc):
        code = exit_code(exc)
        if code == EXIT_TERMINATED:
            message = message.replace("interrupted", "terminated (SIGTERM)", 1)
        click.echo(message, err=True)
        sys.exit(code)


class StopRequest:
    """A context manager that defers the first SIGINT or SIGTERM to ``check()``.

    Outside the main thread (where Python does not deliver signals) it changes nothing.
    """

    def __init__(self) -> None:
        self.requested = False
        self.terminated = False  # the request was a SIGTERM
        self._previous = None
        self._previous_term = None
        self._installed = False

    def _error(self) -> KeyboardInterrupt:
        return Terminated() if self.terminated else KeyboardInterrupt()

    def _handle(self, signum, frame) -> None:
        if self.requested:
            raise Terminated if signum == signal.SIGTERM else KeyboardInterrupt
        self.requested = True
        self.terminated = signum == signal.SIGTERM

    def check(self) -> None:
        """Raise ``KeyboardInterrupt`` (``Terminated`` for SIGTERM) if a stop was requested:
        call it between frames."""
        if self.requested:
            raise self._error()

    def __enter__(self) -> StopRequest:  # noqa: PYI034 -- not meant to be subclassed
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handle)
            self._previous_term = signal.signal(signal.SIGTERM, self._handle)
            self._installed = True
        return self

    def __exit__(self, *exc_info) -> None:
        if self._installed:
            previous = self._previous if self._previous is not None else signal.default_int_handler
            signal.signal(signal.SIGINT, previous)
            term = self._previous_term
            signal.signal(signal.SIGTERM, term if term is not None else raise_terminated)
            self._installed = False
