"""Commands of colibri-dock (placeholder; filled by its issue)."""

import typer


def register(app: typer.Typer) -> None:
    """Add this module's commands to the colibri-dock app."""
