"""``colibri-gen``: the synthetic dataset generator."""

import typer

app = typer.Typer(no_args_is_help=True, add_completion=False,
                  help="Render labelled synthetic trocar datasets with Blender.")
