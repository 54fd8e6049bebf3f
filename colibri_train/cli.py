"""``colibri-train``: train, fine-tune, evaluate and export the two perception networks."""

import typer

from colibri_train.pose import cli as cli_pose
from colibri_train.tep import cli as cli_tep

app = typer.Typer(no_args_is_help=True, add_completion=False,
                  help="Train, fine-tune, evaluate and export the TEP detector and axis regressor.")
eval_app = typer.Typer(help="Evaluate checkpoints (tep, pose, or the full two-stage pipeline).")
app.add_typer(eval_app, name="eval")

cli_tep.register(app, eval_app)
cli_pose.register(app, eval_app)


if __name__ == "__main__":  # `torchrun ... -m colibri_train.cli tep ...`
    app()
