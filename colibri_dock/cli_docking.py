"""``colibri-dock run | sim | replay``: the rig runtime, the closed-loop simulation, log plots.

Backends (bpy, torch, onnxruntime, matplotlib) are imported inside the commands only.
"""

from __future__ import annotations

from pathlib import Path

import typer

PERCEPTIONS = ("oracle", "noisy", "render")


def _fail(message: str, code: int = 2) -> None:
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code)


def _load_config(path: Path | None, depth: str | None = None, depth_speed: bool | None = None):
    from colibri_core.config import ConfigError
    from colibri_dock.config import load_dock_config

    overrides: dict = {}
    if depth is not None:
        overrides.setdefault("depth", {})["mode"] = depth
    if depth_speed is not None:
        overrides.setdefault("planner", {})["use_depth_speed"] = depth_speed
    try:
        return load_dock_config(path, overrides or None)
    except ConfigError as exc:
        _fail(str(exc))


def sim(
    trials: int = typer.Option(20, "--trials", "-n", min=1, help="Number of randomized trials."),
    seed: int = typer.Option(0, "--seed", "-s", help="Master seed; trial i depends only on (seed, i)."),
    perception: str = typer.Option("noisy", "--perception", "-p", help="oracle | noisy | render"),
    robot: str = typer.Option("inproc", "--robot", "-r",
                              help="inproc (fast, simulated time) | serial (pty, real time)"),
    faults: str = typer.Option("", "--faults", help="Injected faults, e.g. 'overspeed@2,stall:z@3' (docs/docking.md)."),
    config: Path | None = typer.Option(None, "--config", "-c",
                                       help="Docking config (default configs/dock/default.yaml)."),
    depth: str | None = typer.Option(None, "--depth", help="Override depth.mode: ray | hub | fused."),
    depth_speed: bool | None = typer.Option(None, "--depth-speed/--no-depth-speed",
                                            help="Override planner.use_depth_speed."),
    models: Path | None = typer.Option(None, "--models", help="Exported models (for --perception render)."),
    json_out: Path | None = typer.Option(None, "--json", help="Write the summary and every trial as JSON."),
    plots: Path | None = typer.Option(None, "--plots", help="Write summary plots to this folder."),
    log_dir: Path | None = typer.Option(None, "--log-dir", help="Write one JSON-lines log per trial (for replay)."),
    first: int = typer.Option(0, "--first", min=0, help="Index of the first trial (rerun trial i alone)."),
    render_size: str = typer.Option("320x180", "--render-size", help="WxH of rendered frames (render perception)."),
    render_samples: int = typer.Option(4, "--render-samples", min=1, help="Render samples (render perception)."),
    render_engine: str = typer.Option("eevee", "--render-engine", help="cycles | eevee | workbench"),
) -> None:
    """Closed-loop docking simulation over randomized trials; prints a markdown summary."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from colibri_dock.sim.faults import DockFaults, FaultSpecError
    from colibri_dock.sim.metrics import summarize
    from colibri_dock.sim.report import markdown_summary, plot_summary
    from colibri_dock.sim.trial import run_simulation

    if perception not in PERCEPTIONS:
        _fail(f"--perception {perception!r}: expected one of {', '.join(PERCEPTIONS)}")
    if robot not in ("inproc", "serial"):
        _fail(f"--robot {robot!r}: expected inproc or serial")
    if depth is not None and depth not in ("ray", "hub", "fused"):
        _fail(f"--depth {depth!r}: expected ray, hub or fused")
    try:
        DockFaults.parse(faults)
    except FaultSpecError as exc:
        _fail(str(exc))
    cfg = _load_config(config, depth, depth_speed)
    render_options = {}
    if perception == "render":
        if models is None and cfg.perception.learned.models_dir is None:
            _fail("--perception render needs --models DIR (the output of colibri-train export)")
        if models is not None and not models.is_dir():
            _fail(f"--models {models}: not a folder")
        try:
            w, h = (int(x) for x in render_size.lower().split("x"))
        except ValueError:
            _fail(f"--render-size {render_size!r}: expected WxH, e.g. 320x180")
        render_options = {"width": w, "height": h, "samples": render_samples, "engine": render_engine}
    console = Console(stderr=True)
    ok = 0
    with Progress(TextColumn("[bold]sim"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[info]}"),
                  TimeRemainingColumn(), console=console, transient=True) as bar:
        task = bar.add_task("sim", total=trials, info="")

        def progress(i, res):
            nonlocal ok
            ok += int(res.success)
            bar.update(task, advance=1, info=f"docked {ok}/{i - first + 1}")

        try:
            results = run_simulation(cfg, trials, seed, perception=perception, robot=robot, faults=faults,
                                     models_dir=str(models) if models else None, log_dir=log_dir,
                                     render_options=render_options, progress=progress, first_index=first)
        except (FileNotFoundError, ValueError, RuntimeError, ImportError) as exc:
            _fail(str(exc).splitlines()[0] if str(exc) else type(exc).__name__)
    summary = summarize(results)
    title = f"Docking simulation: {trials} trials, perception {perception}, robot {robot}, depth {cfg.depth.mode}"
    if faults:
        title += f", faults {faults}"
    typer.echo(markdown_summary(summary, title))
    if json_out is not None:
        from colibri_core.dataset import atomic_write_json

        atomic_write_json(json_out, {"summary": summary, "settings": {
            "trials": trials, "seed": seed, "perception": perception, "robot": robot, "faults": faults,
            "first": first, "config": cfg.model_dump(mode="json")}, "trials": [r.to_json() for r in results]})
    if plots is not None:
        for p in plot_summary(results, plots):
            console.print(f"wrote {p}")


def register(app: typer.Typer) -> None:
    """Add this module's commands to the colibri-dock app."""
    app.command("sim")(sim)
