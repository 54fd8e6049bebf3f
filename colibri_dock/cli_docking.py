"""``colibri-dock run | sim | replay``: the rig runtime, the closed-loop simulation, log plots.

Backends (bpy, torch, onnxruntime, matplotlib) are imported inside the commands only.
"""

from __future__ import annotations

from pathlib import Path

import typer

from colibri_core.cli_errors import (
    EXIT_FAILURE,
    EXIT_INTERRUPTED,
    EXIT_OK,
    exc_line,
    exit_with,
    interrupted,
    print_error,
    runtime_failure,
    usage_error,
)

PERCEPTIONS = ("oracle", "noisy", "render")


def _load_config(path: Path | None, depth: str | None = None, depth_speed: bool | None = None,
                 sets: list[str] | None = None):
    """The docking config: the file (default ``configs/dock/default.yaml``), then ``--set KEY=VALUE``
    items, then the command's own flags; a bad file or item is one line and exit 2."""
    from colibri_core.config import ConfigError, parse_sets
    from colibri_dock.config import load_dock_config

    try:
        overrides = parse_sets(sets or [])
    except ValueError as exc:
        usage_error(str(exc))
    if depth is not None:
        overrides.setdefault("depth", {})["mode"] = depth
    if depth_speed is not None:
        overrides.setdefault("planner", {})["use_depth_speed"] = depth_speed
    try:
        return load_dock_config(path, overrides or None)
    except (ConfigError, ValueError) as exc:
        usage_error(str(exc))


def _set_option():
    return typer.Option(None, "--set", help="Override a config key, repeatable: --set KEY=VALUE (YAML value), "
                                            "e.g. --set sim.render.look=configs/gen/default.yaml.")


def _shipped_models() -> Path:
    """The shipped models folder (colibri_infer.model_files), or one error line and exit 2."""
    from colibri_infer.model_files import ModelFilesError, shipped_models_dir

    try:
        return shipped_models_dir()
    except ModelFilesError as exc:
        usage_error(str(exc))


def _check_writable(path: Path, flag: str, folder: bool = False) -> None:
    """One line (exit 2) unless ``path`` (a file, or a ``folder``) can be written."""
    from colibri_core.paths import OutputPathError, check_output_dir, check_output_file

    try:
        (check_output_dir if folder else check_output_file)(path, flag)
    except OutputPathError as exc:
        usage_error(str(exc))


def _trial_stream_path(json_out: Path) -> Path:
    """``sim --json X.json`` streams each trial to ``X.trials.jsonl`` beside it."""
    return json_out.with_name(json_out.stem + ".trials.jsonl")


def _open_trial_stream(json_out: Path | None):
    """The per-trial JSON-lines stream beside ``--json`` (checked writable, opened), or None."""
    if json_out is None:
        return None
    _check_writable(json_out, "--json")
    path = _trial_stream_path(json_out)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        return path.open("w", encoding="utf-8")
    except OSError as exc:
        usage_error(f"--json {json_out}: cannot write {path} ({exc.strerror or exc})")


def sim(
    trials: int = typer.Option(20, "--trials", "-n", min=1, help="Number of randomized trials."),
    seed: int = typer.Option(0, "--seed", "-s", help="Master seed; trial i depends only on (seed, i)."),
    perception: str = typer.Option("noisy", "--perception", "-p", help="oracle | noisy | render"),
    robot: str = typer.Option("inproc", "--robot", "-r",
                              help="inproc (fast, simulated time) | serial (pty, real time)"),
    faults: str = typer.Option("", "--faults", help="Injected faults, e.g. 'overspeed@2,stall:z@3' (docs/docking.md)."),
    config: Path | None = typer.Option(None, "--config", "-c",
                                       help="Docking config (default configs/dock/default.yaml)."),
    sets: list[str] | None = _set_option(),
    depth: str | None = typer.Option(None, "--depth", help="Override depth.mode: ray | hub | fused."),
    depth_speed: bool | None = typer.Option(None, "--depth-speed/--no-depth-speed",
                                            help="Override planner.use_depth_speed."),
    models: Path | None = typer.Option(None, "--models", help="Exported models for --perception render "
                                                             "(default: the config's, else the shipped models)."),
    json_out: Path | None = typer.Option(None, "--json", help="Write the summary and every trial as JSON "
                                                            "(each trial also to X.trials.jsonl as it ends)."),
    plots: Path | None = typer.Option(None, "--plots", help="Write summary plots to this folder."),
    log_dir: Path | None = typer.Option(None, "--log-dir", help="Write one JSON-lines log per trial (for replay)."),
    first: int = typer.Option(0, "--first", min=0, help="Index of the first trial (rerun trial i alone)."),
    render_size: str = typer.Option("320x180", "--render-size", help="WxH of rendered frames (render perception)."),
    render_samples: int = typer.Option(2, "--render-samples", min=1, help="Render samples (render perception)."),
    render_engine: str = typer.Option("cycles", "--render-engine", help="cycles | eevee | workbench"),
    render_mode: str = typer.Option("foveated", "--render-mode",
                                    help="foveated (full resolution only where the perception reads: "
                                         "cameras/foveated.py) | full (every frame rendered whole, every cycle)."),
    render_reuse_px: float | None = typer.Option(None, "--render-reuse-px", min=0.0,
                                                 help="Foveated: reuse the last frame while the scene moved less "
                                                      "than this (px at 1280 wide; 0: never)."),
    view: str | None = typer.Option(None, "--view", help="Serve the read-only live view at [HOST:]PORT "
                                                         "(host 127.0.0.1 unless given; docs/view.md)."),
    view_speed: float = typer.Option(1.0, "--view-speed", min=0.0,
                                     help="With --view: run at this x real time (0: as fast as it goes)."),
    record_frames: bool = typer.Option(False, "--record-frames",
                                       help="With --log-dir: save rendered frames beside each trial log."),
) -> None:
    """Closed-loop docking simulation over randomized trials; prints a markdown summary."""

    from rich.console import Console

    from colibri_dock.sim.metrics import summarize
    from colibri_dock.sim.report import markdown_summary

    _check_sim_choices(perception, robot, depth, faults)
    cfg = _load_config(config, depth, depth_speed, sets)
    render_options = {}
    if perception == "render":
        if models is None and cfg.perception.learned.models_dir is None:
            models = _shipped_models()
        if models is not None and not models.is_dir():
            usage_error(f"--models {models}: not a folder")
        render_options = _render_options(render_size, render_samples, render_engine, render_mode, render_reuse_px)
    if record_frames and log_dir is None:
        usage_error("--record-frames needs --log-dir (the frames go beside the trial logs)")
    stream = _open_trial_stream(json_out)  # every output checked before the first trial
    for folder, flag in ((plots, "--plots"), (log_dir, "--log-dir")):
        if folder is not None:
            _check_writable(Path(folder), flag, folder=True)
    from colibri_dock.view.cli import LoopExtras, sim_frames_folder

    try:
        extras = LoopExtras(view, pace=view_speed, label=f"sim seed {seed}",
                            record_to=sim_frames_folder(log_dir) if record_frames else None)
    except ValueError as exc:
        usage_error(str(exc))
    console = Console(stderr=True)
    sim_kwargs = {"perception": perception, "robot": robot, "faults": faults, "log_dir": log_dir,
                  "models_dir": str(models) if models else None, "render_options": render_options,
                  "first_index": first, "observer": extras.observer}
    results = _run_trials(cfg, trials, seed, sim_kwargs, stream, extras, console, json_out)
    summary = summarize(results)
    title = f"Docking simulation: {trials} trials, perception {perception}, robot {robot}, depth {cfg.depth.mode}"
    if faults:
        title += f", faults {faults}"
    typer.echo(markdown_summary(summary, title))
    settings = {"trials": trials, "seed": seed, "perception": perception, "robot": robot, "faults": faults,
                "first": first, "config": cfg.model_dump(mode="json")}
    _write_sim_outputs(results, summary, settings, json_out, plots, console)


def _check_sim_choices(perception: str, robot: str, depth: str | None, faults: str) -> None:
    """``sim``'s choices, each a usage error when it is none of the known ones."""
    from colibri_dock.sim.faults import DockFaults, FaultSpecError

    if perception not in PERCEPTIONS:
        usage_error(f"--perception {perception!r}: expected one of {', '.join(PERCEPTIONS)}")
    if robot not in ("inproc", "serial"):
        usage_error(f"--robot {robot!r}: expected inproc or serial")
    if depth is not None and depth not in ("ray", "hub", "fused"):
        usage_error(f"--depth {depth!r}: expected ray, hub or fused")
    try:
        DockFaults.parse(faults)
    except FaultSpecError as exc:
        usage_error(str(exc))


def _run_trials(cfg, trials: int, seed: int, sim_kwargs: dict, stream, extras, console, json_out: Path | None):
    """``run_simulation`` with a progress bar; each finished trial goes to ``stream`` as it ends, so
    an interruption or a failure loses none (one line, the exit code of the convention)."""
    import json

    from colibri_core.jsonio import json_default
    from colibri_core.progress import progress_bar
    from colibri_dock.sim.trial import run_simulation

    ok = finished = 0
    first = sim_kwargs["first_index"]
    with progress_bar("sim", "{task.fields[info]}", console=console, transient=True) as bar:
        task = bar.add_task("sim", total=trials, info="")

        def progress(i, res):
            nonlocal ok, finished
            ok += int(res.success)
            finished += 1
            if stream is not None:  # each trial on disk as it finishes
                stream.write(json.dumps(res.to_json(), default=json_default) + "\n")
                stream.flush()
            bar.update(task, advance=1, info=f"docked {ok}/{i - first + 1}")

        try:
            return run_simulation(cfg, trials, seed, progress=progress, **sim_kwargs)
        except (FileNotFoundError, ValueError) as exc:  # models, config: bad input
            usage_error(exc_line(exc))
        except (RuntimeError, ImportError) as exc:  # a render / backend failure while running
            runtime_failure(exc_line(exc))
        except KeyboardInterrupt:  # the finished trials are kept (stream, logs)
            kept = f"; each finished trial is in {_trial_stream_path(json_out)}" if json_out is not None else ""
            interrupted(f"interrupted (Ctrl-C) after {finished} trial(s){kept}")
        finally:
            extras.close()
            if stream is not None:
                stream.close()


def _render_options(render_size: str, samples: int, engine: str, mode: str, reuse_px: float | None) -> dict:
    """``sim --perception render``'s frames: size, samples, engine and the foveation (usage errors
    for a bad size or mode)."""
    try:
        w, h = (int(x) for x in render_size.lower().split("x"))
    except ValueError:
        usage_error(f"--render-size {render_size!r}: expected WxH, e.g. 320x180")
    if mode not in ("foveated", "full"):
        usage_error(f"--render-mode {mode!r}: expected foveated or full")
    from colibri_dock.cameras.foveated import FoveaConfig

    fovea = FoveaConfig() if mode == "foveated" else FoveaConfig(mode="full", skip_stages=[], reuse_px=0.0)
    if reuse_px is not None:
        fovea.reuse_px = reuse_px
    if mode == "foveated" and (w % fovea.coarse_factor or h % fovea.coarse_factor):
        usage_error(f"--render-size {render_size}: a foveated render needs a size divisible by "
                    f"{fovea.coarse_factor} (or --render-mode full)")
    return {"width": w, "height": h, "samples": samples, "engine": engine, "fovea": fovea}


def _write_sim_outputs(results, summary: dict, settings: dict, json_out: Path | None, plots: Path | None,
                       console) -> None:
    """The summary JSON (every trial, the settings) and the plots."""
    if json_out is not None:
        from colibri_core.dataset import atomic_write_json

        try:
            atomic_write_json(json_out, {"summary": summary, "settings": settings,
                                         "trials": [r.to_json() for r in results]})
        except (OSError, ValueError) as exc:
            runtime_failure(f"--json {json_out}: not written ({exc}); every trial is in {_trial_stream_path(json_out)}")
    if plots is not None:
        from colibri_dock.sim.report import plot_summary

        for p in plot_summary(results, plots):
            console.print(f"wrote {p}")


def replay(
    log: Path = typer.Argument(..., help="A JSON-lines log of `colibri-dock run` or `sim --log-dir`."),
    plots: Path | None = typer.Option(None, "--plots", help="Write trajectory / errors / speed plots here."),
    video: Path | None = typer.Option(None, "--video", help="Write the annotated video (mp4) of the run here, "
                                                            "and its summary sheet beside it (docs/view.md)."),
    frames: Path | None = typer.Option(None, "--frames", help="Recorded frames (default: LOG's .frames folder)."),
    sheet: Path | None = typer.Option(None, "--sheet", help="Write the summary sheet (PNG) here."),
    video_width: int = typer.Option(960, "--video-width", min=64, help="Video width (px) at most."),
    replan: bool = typer.Option(False, "--replan", help="Run the log's cycles through a fresh planner again "
                                                       "(the log's config, or --config) and compare the commands."),
    config: Path | None = typer.Option(None, "--config", "-c", help="With --replan: this docking config instead "
                                                                   "of the log's (what it would have commanded)."),
) -> None:
    """Summarize a run log and plot it (trajectory, errors per stage, speed); optionally its
    annotated video and a one-page summary sheet; with --replan the log's inputs through the
    planner again (exit 1 when a command differs)."""
    from colibri_dock.logging_jsonl import LogFormatError
    from colibri_dock.replay import load_run, plot_run, summary_text

    try:
        run = load_run(log)
    except LogFormatError as exc:
        usage_error(str(exc))
    for line in run["skipped"][:5]:
        typer.echo(f"warning: {line}", err=True)
    if len(run["skipped"]) > 5:
        typer.echo(f"warning: {len(run['skipped']) - 5} more records left out", err=True)
    typer.echo(summary_text(run))
    if replan:
        _replan(run, config)
    if plots is not None:
        for p in plot_run(run, plots):
            typer.echo(f"wrote {p}")
    from colibri_dock.view.cli import replay_outputs

    try:
        for line in replay_outputs(run, video, frames, sheet, video_width):
            typer.echo(line)
    except ValueError as exc:  # LogFormatError included: the log / frames cannot make these outputs
        usage_error(exc_line(exc))
    except (RuntimeError, OSError) as exc:  # writing the video / sheet failed
        runtime_failure(exc_line(exc))


def _replan(run: dict, config: Path | None) -> None:
    """``replay --replan``: the re-planned commands against the log's; exit 1 at a difference."""
    from colibri_dock.replan import replan

    cfg = _load_config(config, None, None) if config is not None else None
    try:
        result = replan(run, cfg)
    except (ValueError, OSError) as exc:   # LogFormatError, ConfigError, a missing camera / trocar / robot file
        usage_error(exc_line(exc))
    typer.echo(result.text())
    if result.first_difference is not None and config is None:
        print_error("the re-planned commands differ from the log's (the planner or the log is not what ran)")
        raise typer.Exit(EXIT_FAILURE)


def _run_log_path(log: Path | None) -> Path:
    """The run's log path (default ``runs/dock_<time>.jsonl``): new and writable, else one line."""
    import datetime as dt

    if log is None:
        log = Path("runs") / f"dock_{dt.datetime.now():%Y%m%d_%H%M%S}.jsonl"
    if log.exists():
        usage_error(f"--log {log}: exists (logs are never overwritten)")
    _check_writable(log, "--log")
    return log


def _open_run_log(log: Path):
    """The run's JSON-lines log, opened before the robot is touched; one line, exit 2."""
    from colibri_dock.logging_jsonl import JsonlLogger

    try:
        return JsonlLogger(log)
    except OSError as exc:
        usage_error(f"--log {log}: cannot write it ({exc.strerror or exc})")


def _preflight(robot, home: bool, logger, console) -> str | None:
    """Before anything moves: the robot's state allows a run (else the refusal, one line), the
    drives are off, a WATCHDOG stop of the previous session is cleared (it keeps the homing)."""
    st = robot.state()
    if st.fault and st.fault_reason == "WATCHDOG" and not st.estop:
        robot.clear()  # the last session lost its link; the device stopped the robot itself
        logger.event(0.0, "robot", "cleared the WATCHDOG stop latched by the previous session (homing kept)")
        console.print("robot: cleared the WATCHDOG stop latched by the previous session (homing kept)")
        st = robot.state()
    if st.fault or st.estop:
        return (f"robot reports a fault ({st.fault_reason or 'e-stop'}): `colibri-dock robot clear`, then "
                f"`robot home` (or run --home)")
    if st.enabled:
        robot.enable(False)  # left on by someone: off until the operator enables
    if not st.homed and not home:
        return "robot not homed: pass --home (homes after the operator's enable) or run `colibri-dock robot home`"
    return None


def run(
    port: str = typer.Option(..., "--port", help="Robot serial URL: /dev/ttyUSB0, a pty path, socket://host:port."),
    camera: str = typer.Option(..., "--camera", help="Device index (0), video/folder path or replay:PATH, "
                                                     "or sim[:SEED[:INDEX]] (a simulated scene on the live robot)."),
    config: Path | None = typer.Option(None, "--config", "-c", help="Docking config (configs/dock/default.yaml)."),
    sets: list[str] | None = _set_option(),
    models: Path | None = typer.Option(None, "--models", help="Exported models (colibri-train export; default: "
                                                             "the config's, else the shipped models)."),
    calib: Path | None = typer.Option(None, "--calib", help="Camera intrinsics (OpenCV FileStorage YAML)."),
    hand_eye: Path | None = typer.Option(None, "--hand-eye", help="T_tool_cam (FileStorage YAML)."),
    perception: str = typer.Option("auto", "--perception", help="auto | learned | oracle | noisy (oracle/noisy "
                                                                 "need --camera sim)."),
    log: Path | None = typer.Option(None, "--log", help="JSON-lines log (default runs/dock_<time>.jsonl; "
                                                        "never overwritten)."),
    assume_enabled: bool = typer.Option(False, "--assume-enabled",
                                        help="No terminal: allow motion without the operator's SPACE enable."),
    home: bool = typer.Option(False, "--home", help="Home the robot (after the enable) if it is not homed."),
    max_time: float | None = typer.Option(None, "--max-time", min=0.1, help="Stop after this many seconds."),
    view: str | None = typer.Option(None, "--view", help="Serve the read-only live view at [HOST:]PORT "
                                                         "(host 127.0.0.1 unless given; docs/view.md)."),
    record_frames: bool = typer.Option(False, "--record-frames",
                                       help="Save the camera frames beside the log (LOG.frames/, for replay --video)."),
) -> None:
    """Dock on the bench rig: camera -> perception -> staged planner -> safety layer -> robot.

    Nothing moves before the operator's enable (SPACE toggles it, q quits; --assume-enabled
    without a terminal); then the drives go on, the robot homes (--home) and moves to the start
    pose through the safety layer, and docks. Every exit stops the robot and disables the
    drives (said in one line); every cycle is logged."""
    from colibri_dock.robot.session import Terminated, sigterm_as_interrupt

    try:
        with sigterm_as_interrupt():
            code = _run_rig(port, camera, config, sets, models, calib, hand_eye, perception, log, assume_enabled, home,
                            max_time, view, record_frames)
    except KeyboardInterrupt as exc:  # before the robot was connected: nothing moved
        interrupted(f"interrupted ({'SIGTERM' if isinstance(exc, Terminated) else 'Ctrl-C'}) before the robot "
                    f"was connected")
    if code:
        exit_with(code)


def _run_rig(port, camera, config, sets, models, calib, hand_eye, perception, log, assume_enabled, home, max_time,
             view, record_frames) -> int:  # noqa: C901 - the command's steps in order
    """``run``'s body: every input checked before the robot is touched; the exit code. Long on
    purpose: the rig session's steps in their order under one try / finally that owns the robot, the
    camera, the log and the view, so that every exit stops and disables the drives in one place."""
    import sys

    from rich.console import Console

    from colibri_core.camera import CalibrationFileError, read_camera_optics
    from colibri_core.config import dump_config
    from colibri_core.kinematics import Kinematics
    from colibri_dock.clock import WallClock
    from colibri_dock.logging_jsonl import file_sha256
    from colibri_dock.robot.base import RobotError
    from colibri_dock.robot.session import Terminated, drives_off
    from colibri_dock.runtime import BringUp, OperatorEnable, RigOptions, RigRuntime
    from colibri_dock.stack import DockStack, load_setup, make_planner

    cfg = _load_config(config, sets=sets)
    operator = OperatorEnable(assume_enabled=assume_enabled)
    if not operator.tty and not assume_enabled:
        usage_error("no terminal for the operator enable (SPACE): refusing to move; pass --assume-enabled to allow it")
    sim_camera = camera == "sim" or camera.startswith("sim:")
    perception, models_dir = _rig_perception_kind(perception, models, cfg, sim_camera)
    try:
        setup = load_setup(cfg, calib, hand_eye)
        optics = read_camera_optics(setup.camera_file)   # the lens (depth of field for the hub fit); None if not given
    except (CalibrationFileError, FileNotFoundError, ValueError) as exc:
        usage_error(str(exc))
    cam_model, T_tool_cam, geometry, robot_cfg = setup.camera, setup.T_tool_cam, setup.geometry, setup.robot
    camera_file, hand_eye_file = setup.camera_file, setup.hand_eye_file
    log = _run_log_path(log)
    from colibri_dock.view.cli import LoopExtras
    from colibri_dock.view.recorder import frames_dir_for

    console = Console(stderr=True)
    kin = Kinematics(robot_cfg)
    from colibri_dock.robot.serial_robot import SerialRobot
    from colibri_dock.safety import SafetyLayer

    percept, scene, spec = _run_perception(perception, cfg, cam_model, geometry, T_tool_cam, models_dir, kin,
                                           camera, sim_camera, optics)
    logger = _open_run_log(log)
    try:  # before the robot is touched: a bad --view is a usage error
        extras = LoopExtras(view, label=f"run {camera}", record_to=frames_dir_for(log) if record_frames else None)
    except ValueError as exc:
        logger.close()
        usage_error(str(exc))
    logger.header("run", dump_config(cfg), port=port, camera=camera, perception=perception,
                  models_dir=str(models_dir) if models_dir else None,
                  calibration={"camera_file": str(camera_file), "camera_sha256": file_sha256(camera_file),
                               "hand_eye_file": str(hand_eye_file), "hand_eye_sha256": file_sha256(hand_eye_file),
                               "T_tool_cam": T_tool_cam, "camera": cam_model.to_dict()},
                  robot=None, link=cfg.robot_link.model_dump(), argv=sys.argv)
    robot = SerialRobot(port, config=robot_cfg, link=cfg.robot_link, clock=WallClock())
    try:
        robot.connect()
    except (RobotError, OSError, ValueError) as exc:
        logger.end(0.0, "refused", f"--port {port}: {exc}")
        logger.close()
        extras.close()
        robot.close()
        runtime_failure(f"--port {port}: {exc}")
    logger.event(0.0, "robot", "connected", info=robot.info.__dict__ if robot.info else None,
                 watchdog_ms=cfg.robot_link.watchdog_ms)
    source = runtime = None
    outcome, reason, code = "refused", "", EXIT_FAILURE
    try:
        refusal = _preflight(robot, home, logger, console)
        if refusal:
            reason = refusal
            print_error(refusal)
            return EXIT_FAILURE
        safety = SafetyLayer(robot, cfg.safety, robot.clock)
        if not sim_camera:
            from colibri_dock.cameras import open_camera

            source = open_camera(camera, cam_model.width, cam_model.height)
        planner = make_planner(cfg, kin, cam_model, T_tool_cam, geometry.trocar, safety, optics=optics,
                               perception=perception)
        if operator.tty and not assume_enabled:
            console.print("[bold]SPACE[/bold]: enable motion (drives on"
                          f"{', homing' if home else ''}{', start pose' if spec is not None else ''}, docking) / "
                          "disable, [bold]q[/bold]: quit (commanded stop)")
        live_status = None
        if operator.tty:
            def live_status(line: str) -> None:
                console.print(line.ljust(console.width - 1)[: console.width - 1], end="\r", highlight=False)
        if extras.view is not None:
            extras.view.publisher.scene = scene
        bring_up = BringUp(home=home, q_start=None if spec is None else spec.q_start)
        runtime = RigRuntime(cfg, DockStack(robot, safety, planner, percept, camera=source),
                             RigOptions(scene=scene, logger=logger, operator=operator, status=live_status,
                                        max_time_s=max_time, observer=extras.observer, bring_up=bring_up))
        outcome = runtime.run()
        reason = runtime.reason
        code = EXIT_OK if outcome == "docked" else EXIT_INTERRUPTED if outcome == "interrupted" else EXIT_FAILURE
        console.print("")
        typer.echo(f"{outcome}: {runtime.reason} ({runtime.cycles} cycles, log {log})")
        return code
    except KeyboardInterrupt as exc:  # outside the loop (preflight, camera): nothing moved
        outcome, reason = "interrupted", "SIGTERM" if isinstance(exc, Terminated) else "Ctrl-C"
        typer.echo(f"interrupted: {reason} (log {log})", err=True)
        return EXIT_INTERRUPTED
    except (RobotError, OSError, ValueError, RuntimeError) as exc:
        outcome, reason = "error", f"{type(exc).__name__}: {exc}"
        print_error(exc_line(exc))
        return EXIT_FAILURE
    finally:
        if source is not None:
            source.close()
        drives = runtime.drives if runtime is not None and runtime.drives is not None else None
        if drives is None:  # the runtime did not get to its own end
            drives = drives_off(robot, watchdog_s=robot.watchdog_s)
            logger.event(0.0, "drives_off", drives.message, confirmed=drives.confirmed)
            logger.end(0.0, outcome, reason, drives_off=drives.confirmed)
        typer.echo(str(drives), err=True)
        robot.close()
        logger.close()
        extras.close()


def _rig_perception_kind(perception: str, models: Path | None, cfg, sim_camera: bool) -> tuple[str, Path | None]:
    """``run --perception``: ``auto`` is the learned perception where there are models (the config's,
    else the shipped ones; a simulated camera keeps its modelled perception unless asked), oracle /
    noisy need the simulator's truth; ``(kind, models folder)`` or a usage error."""
    if perception not in ("auto", "learned", "oracle", "noisy"):
        usage_error(f"--perception {perception!r}: expected auto, learned, oracle or noisy")
    models_dir = models or (Path(cfg.perception.learned.models_dir) if cfg.perception.learned.models_dir else None)
    if models_dir is None and (perception == "learned" or (perception == "auto" and not sim_camera)):
        models_dir = _shipped_models()
    if perception == "auto":
        perception = "learned" if models_dir is not None else ("noisy" if sim_camera else "")
        if not perception:
            usage_error("no models: pass --models DIR (colibri-train export), or use --camera sim with oracle/noisy")
    if perception in ("oracle", "noisy") and not sim_camera:
        usage_error(f"--perception {perception} needs the simulator's truth: use --camera sim[:SEED[:INDEX]]")
    if perception == "learned" and (models_dir is None or not models_dir.is_dir()):
        usage_error(f"--models {models_dir}: not a folder of exported models")
    return perception, models_dir


def _run_perception(perception, cfg, cam_model, geometry, T_tool_cam, models_dir, kin, camera, sim_camera,
                    optics=None):
    """The perception and, for ``--camera sim[:SEED[:INDEX]]``, the simulated scene and its trial
    (start pose), built before the robot is connected; bad input: one line, exit 2 (a backend
    that cannot run here: exit 1)."""
    from colibri_dock.perception import make_perception

    try:
        percept = make_perception(perception, cam_model, geometry.trocar, cfg.perception,
                                  models_dir=str(models_dir) if models_dir else None, T_tool_cam=T_tool_cam,
                                  optics=optics)
    except (FileNotFoundError, ValueError) as exc:  # the models folder, the config
        usage_error(f"perception {perception}: {exc_line(exc)}")
    except (RuntimeError, ImportError) as exc:  # the backend (onnxruntime) cannot run here
        runtime_failure(f"perception {perception}: {exc_line(exc)}")
    if not sim_camera:
        return percept, None, None
    from colibri_dock.clock import WallClock
    from colibri_dock.sim.scene import SimScene
    from colibri_dock.sim.world import sample_trial

    parts = camera.split(":")
    try:
        seed = int(parts[1]) if len(parts) > 1 and parts[1] else 0
        index = int(parts[2]) if len(parts) > 2 and parts[2] else 0
    except ValueError:
        usage_error(f"--camera {camera!r}: expected sim[:SEED[:INDEX]] with integer SEED and INDEX")
    try:
        spec = sample_trial(cfg.sim, kin, cam_model, geometry, T_tool_cam, seed=seed, index=index)
    except (ValueError, RuntimeError) as exc:
        usage_error(f"--camera {camera}: {exc_line(exc)}")
    render = None
    if perception == "learned":
        from colibri_dock.cameras.render_camera import RenderCamera

        render = RenderCamera(cam_model)
    return percept, SimScene(spec, kin, render, t0=WallClock().now()), spec


def register(app: typer.Typer) -> None:
    """Add this module's commands to the colibri-dock app."""
    app.command("run")(run)
    app.command("sim")(sim)
    app.command("replay")(replay)
