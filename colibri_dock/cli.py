"""``colibri-dock``: the bench-rig runtime, the simulations and the calibration tools.

Importing this module must not import bpy or torch; commands import their backends lazily.
"""

import typer

from colibri_dock import cli_calibrate, cli_docking, cli_robot

app = typer.Typer(no_args_is_help=True, add_completion=False,
                  help="Dock an instrument into a trocar: robot, simulation, calibration.")

cli_robot.register(app)
cli_docking.register(app)
cli_calibrate.register(app)
