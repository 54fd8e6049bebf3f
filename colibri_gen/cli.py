"""``colibri-gen``: the synthetic dataset generator."""

from __future__ import annotations

from pathlib import Path

import typer

from colibri_core.cli_errors import EXIT_FAILURE, EXIT_INTERRUPTED, exit_with, runtime_failure, usage_error

app = typer.Typer(no_args_is_help=True, add_completion=False,
                  help="Render labelled synthetic trocar datasets with Blender.")


def _known_errors():
    from colibri_core.camera import CalibrationFileError
    from colibri_core.config import ConfigError
    from colibri_core.dataset import DatasetError
    from colibri_gen.backgrounds import BackgroundError
    from colibri_gen.pipeline import RenderError

    return (ConfigError, DatasetError, BackgroundError, RenderError, CalibrationFileError, FileNotFoundError,
            ValueError)


@app.command()
def render(
    out: Path = typer.Option(..., "--out", help="dataset folder (new/empty, or an existing one with --resume)"),
    config: Path | None = typer.Option(None, "--config", help="config YAML (default configs/gen/default.yaml)"),
    count: int | None = typer.Option(None, "--count", help="number of frames (default from the config: 24)"),
    seed: int | None = typer.Option(None, "--seed", help="master seed"),
    width: int | None = typer.Option(None, "--width"),
    height: int | None = typer.Option(None, "--height"),
    samples: int | None = typer.Option(None, "--samples", help="render samples per pixel"),
    engine: str | None = typer.Option(None, "--engine", help="cycles | eevee | workbench"),
    workers: int | None = typer.Option(None, "--workers", help="Blender worker processes (0 = in this process)"),
    restart_every: int | None = typer.Option(None, "--restart-every", help="frames per worker before it is replaced"),
    shard: str | None = typer.Option(None, "--shard", help="I/N: render only frames with id % N == I"),
    frames: str | None = typer.Option(None, "--frames", help="only these frame ids, e.g. '7' or '3,5-9'"),
    backgrounds: Path | None = typer.Option(None, "--backgrounds", help="folder of background photographs"),
    no_distortion: bool = typer.Option(False, "--no-distortion", help="render and label without lens distortion"),
    resume: bool = typer.Option(False, "--resume", help="continue a dataset: skip frames whose label exists"),
    quiet: bool = typer.Option(False, "--quiet", help="no progress bar"),
) -> None:
    """Render a dataset. With only --out: 24 frames at 640x360 from the bundled defaults."""
    from colibri_gen.config import load_gen_config
    from colibri_gen.pipeline import parse_frames, parse_shard, run_render, select_frames

    ov: dict = {}
    for key, val in (("count", count), ("seed", seed), ("width", width), ("height", height)):
        if val is not None:
            ov[key] = val
    rend = {k: v for k, v in (("samples", samples), ("engine", engine)) if v is not None}
    if rend:
        ov["render"] = rend
    wk = {k: v for k, v in (("count", workers), ("restart_every", restart_every)) if v is not None}
    if wk:
        ov["workers"] = wk
    if backgrounds is not None:
        ov["background"] = {"folder": str(backgrounds)}
    if no_distortion:
        ov["distortion"] = {"apply": False}
    try:
        cfg = load_gen_config(config, ov)
        ids = select_frames(cfg.count, parse_shard(shard), parse_frames(frames, cfg.count))
    except _known_errors() as exc:
        usage_error(str(exc))
    try:
        summary = run_render(cfg, out, ids, resume=resume, progress=not quiet)
    except RuntimeError as exc:  # RenderError (the workers could not start) and Blender failures
        runtime_failure(str(exc))
    except _known_errors() as exc:  # refused before anything is written
        usage_error(str(exc))
    for line in summary.crashes:
        typer.echo(f"worker problem: {line}", err=True)
    msg = (f"{out}: {summary.written} frame(s) written, {summary.skipped} already present"
           f" ({summary.seconds:.1f} s)")
    if summary.interrupted:
        typer.echo(f"{msg}; interrupted - finished frames are intact, rerun with --resume", err=True)
        exit_with(EXIT_INTERRUPTED)
    if summary.failed:
        ids_txt = ", ".join(str(i) for i in sorted(summary.failed))
        typer.echo(f"{msg}; FAILED frames (rerun with --resume to retry): {ids_txt}", err=True)
        exit_with(EXIT_FAILURE)
    typer.echo(msg)


@app.command()
def preview(
    dataset: Path = typer.Argument(..., help="dataset folder"),
    out: Path = typer.Option(..., "--out", help="contact sheet PNG"),
    count: int = typer.Option(16, "--count", help="frames on the sheet"),
    cols: int = typer.Option(4, "--cols"),
    tile_width: int = typer.Option(320, "--tile-width"),
) -> None:
    """Contact sheet with the TEP cross (green visible, red not) and the projected trocar axis."""
    from colibri_gen.tools import contact_sheet

    try:
        n = contact_sheet(dataset, out, count, cols, tile_width)
    except _known_errors() as exc:
        usage_error(str(exc))
    typer.echo(f"{out}: {n} frame(s)")


@app.command()
def verify(dataset: Path = typer.Argument(..., help="dataset folder")) -> None:
    """Check files and labels; exit 1 listing the bad frames."""
    from colibri_gen.tools import verify_dataset

    try:
        problems = verify_dataset(dataset)
    except _known_errors() as exc:
        usage_error(str(exc))
    if problems:
        for key in sorted(problems, key=lambda k: (isinstance(k, str), k)):
            where = f"frame {key}" if isinstance(key, int) else key
            for p in problems[key]:
                typer.echo(f"{where}: {p}")
        n = sum(isinstance(k, int) for k in problems)
        typer.echo(f"{dataset}: {n} bad frame(s)", err=True)
        exit_with(EXIT_FAILURE)
    from colibri_core.dataset import read_labels

    typer.echo(f"{dataset}: OK ({len(read_labels(dataset))} frames)")


@app.command("export-bop")
def export_bop_cmd(dataset: Path = typer.Argument(...), out: Path = typer.Argument(...),
                   split: str = typer.Option("train_pbr", "--split")) -> None:
    """Export as BOP (scene_camera/scene_gt/scene_gt_info/models_info with the trocar's symmetry)."""
    from colibri_gen.tools import export_bop

    try:
        n = export_bop(dataset, out, split)
    except _known_errors() as exc:
        usage_error(str(exc))
    typer.echo(f"{out}: {n} frame(s) exported")


@app.command()
def merge(out: Path = typer.Argument(..., help="new folder"),
          sources: list[Path] = typer.Argument(..., help="shard folders of one dataset")) -> None:
    """Merge shard folders (--shard I/N runs) of the same dataset into one."""
    from colibri_gen.tools import merge_datasets

    try:
        n = merge_datasets(out, sources)
    except _known_errors() as exc:
        usage_error(str(exc))
    typer.echo(f"{out}: {n} frame(s)")
