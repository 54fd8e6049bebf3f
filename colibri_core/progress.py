"""The project's progress bar (rich): label, bar, done/total, extra fields, elapsed and ETA.

One layout for rendering, training and simulation; ``extra`` are format strings over the
task's fields, e.g. ``"loss {task.fields[loss]}"``.
"""

from __future__ import annotations


def progress_bar(label: str, *extra: str, enabled: bool = True, transient: bool = False, console=None):
    """A ``rich.progress.Progress`` (use as a context manager); ``enabled=False`` draws nothing."""
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    columns = [TextColumn(f"[bold]{label}"), BarColumn(), MofNCompleteColumn(),
               *(TextColumn(e) for e in extra), TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn()]
    kwargs = {"console": console} if console is not None else {}
    return Progress(*columns, disable=not enabled, transient=transient, **kwargs)
