"""The exit-code convention of the three commands (``colibri-gen``, ``colibri-train``,
``colibri-dock``) and their one-line error printer.

* :data:`EXIT_USAGE` (2): bad user input - a missing or unreadable input file, a bad option
  value, a bad config, an output path that cannot be used; refused before any work (typer's own
  usage errors exit 2 as well).
* :data:`EXIT_FAILURE` (1): a failure while running - a robot / link / camera error, a render
  or training failure, a check that found problems (``verify``), a refused or aborted docking.
* :data:`EXIT_INTERRUPTED` (130): Ctrl-C / SIGINT, SIGTERM where a command maps it to Ctrl-C,
  an interrupted training run or render. Finished work is kept (frames, checkpoints, views,
  logs); the message says how to go on.

Every failure prints exactly one line, ``error: ...``, on stderr (never a traceback).

``typer`` is imported only when a command fails: importing this module pulls in nothing heavy.
The helpers end the command with ``typer.Exit``, which is a ``RuntimeError``: a handler of
``RuntimeError`` around code that calls them must let ``typer.Exit`` through first.
"""

from __future__ import annotations

from typing import NoReturn

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130


def first_line(text: object, default: str = "error") -> str:
    """The first non-empty line of ``str(text)``, stripped (``default`` when there is none)."""
    lines = str(text).strip().splitlines()
    return lines[0].strip() if lines else default


def exc_line(exc: BaseException) -> str:
    """One line for an exception: the first line of its message, else its type's name
    (a ``KeyError`` reads ``missing key 'name'``)."""
    text = first_line(exc, "")
    if not text:
        return type(exc).__name__
    return f"missing key {text}" if isinstance(exc, KeyError) else text


def print_error(msg: object) -> None:
    """Print ``error: MSG`` as one line on stderr (the first line of ``msg``)."""
    import typer

    typer.echo(f"error: {first_line(msg)}", err=True)


def exit_with(code: int) -> NoReturn:
    """End the command with ``code`` (nothing printed)."""
    import typer

    raise typer.Exit(code)


def fail(msg: object, code: int) -> NoReturn:
    """Print ``error: MSG`` (one line, stderr) and end the command with ``code``."""
    print_error(msg)
    exit_with(code)


def usage_error(msg: object) -> NoReturn:
    """Bad user input: one line, exit :data:`EXIT_USAGE` (2)."""
    fail(msg, EXIT_USAGE)


def runtime_failure(msg: object) -> NoReturn:
    """A failure while running: one line, exit :data:`EXIT_FAILURE` (1)."""
    fail(msg, EXIT_FAILURE)


def interrupted(msg: object) -> NoReturn:
    """Ctrl-C / SIGTERM / an interrupted run: one line, exit :data:`EXIT_INTERRUPTED` (130)."""
    fail(msg, EXIT_INTERRUPTED)
