"""``python -m colibri_gen`` = ``colibri-gen``."""

from colibri_gen.cli import app

if __name__ == "__main__":
    app(prog_name="colibri-gen")
