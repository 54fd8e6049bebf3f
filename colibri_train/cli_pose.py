"""Commands of colibri-train (placeholder; filled by its issue)."""

import typer


def register(app: typer.Typer, eval_app: typer.Typer) -> None:
    """Add this module's commands to the colibri-train app."""
