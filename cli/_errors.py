"""How the ``mjca`` commands end on an error: one line on stderr and an exit code.

- ``mjca.InputError`` (a file, option, parameter, scenario, intrinsics or robot configuration
  at fault; ``RecordingError`` and ``OutputPathError`` among them): exit 2, its message.
- any other ``mjca.MjcaError``: exit 1, its message.
- anything else is internal (a bug, or a failure mjca did not foresee): exit 1, one line
  naming the exception, and "run with --debug for the traceback".

``mjca --debug COMMAND ...`` prints the traceback of any of them, then ends the same way.
"""

from __future__ import annotations

import sys
import traceback

import click

__all__ = ["BadInput", "DEBUG_HINT", "ProcessingFailure", "debug_enabled", "failure", "one_line"]

#: The line an internal error ends with (without --debug).
DEBUG_HINT = "run with --debug for the traceback"
_DEBUG_KEY = "mjca.debug"


class BadInput(click.ClickException):
    """Bad input (a file, topic, field or option value): a one-line message, exit code 2."""

    exit_code = 2


class ProcessingFailure(click.ClickException):
    """The processing failed part-way (not the input's fault, as far as mjca can tell): exit 1."""

    exit_code = 1


def set_debug(ctx: click.Context, value: bool) -> None:
    ctx.meta[_DEBUG_KEY] = bool(value)


def debug_enabled() -> bool:
    """Whether ``--debug`` was given (False outside a command)."""
    ctx = click.get_current_context(silent=True)
    return bool(ctx is not None and ctx.meta.get(_DEBUG_KEY))


def one_line(exc: BaseException) -> str:
    """The exception's message on one line (its type's name where it has none)."""
    return " ".join(str(exc).split()) or type(exc).__name__


def failure(exc: BaseException, context: str = "", kept: str = "") -> click.ClickException:
    """The ``ClickException`` that ends a command on ``exc`` (see the module's docstring); with
    ``--debug`` the traceback is printed first. ``context`` says what failed ("processing failed
    after 3 frames"), ``kept`` what was kept of the output; both go into the line."""
    from mjca.errors import InputError, MjcaError

    if debug_enabled():
        traceback.print_exception(type(exc), exc, exc.__traceback__, file=sys.stderr)
    if isinstance(exc, InputError):
        return BadInput("; ".join(p for p in (one_line(exc), kept) if p))
    if isinstance(exc, MjcaError):
        return ProcessingFailure("; ".join(p for p in (context, one_line(exc), kept) if p))
    what = f"{context} ({type(exc).__name__}: {one_line(exc)})" if context else \
        f"internal error ({type(exc).__name__}: {one_line(exc)})"
    line = "; ".join(p for p in (what, kept) if p)
    return ProcessingFailure(line if debug_enabled() else f"{line}\n{DEBUG_HINT}")
