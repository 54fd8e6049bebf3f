"""``colibri-dock sim-robot`` (the simulated robot as a process) and ``colibri-dock robot ...``
(bench bring-up over the serial protocol: status, home, move, stop, estop, clear, raw)."""

from __future__ import annotations

import json
import math
import signal
from pathlib import Path

import typer

from colibri_core.cli_errors import EXIT_FAILURE, EXIT_INTERRUPTED, exit_with, print_error, runtime_failure, usage_error

robot_app = typer.Typer(no_args_is_help=True, add_completion=False,
                        help="Bench bring-up of the robot over its serial protocol (docs/protocol.md).")


def _load_robot_config(path: Path | None):
    from colibri_core.config import ConfigError
    from colibri_core.schemas import load_robot_config

    try:
        return load_robot_config(path)
    except ConfigError as exc:
        usage_error(str(exc))


def sim_robot(
    pty: bool = typer.Option(False, "--pty", help="Serve on a new pseudo-terminal (the default)."),
    tcp: str = typer.Option(None, "--tcp", metavar="HOST:PORT",
                            help="Serve on TCP, e.g. 127.0.0.1:5555 (port 0: any free port)."),
    config: Path = typer.Option(None, "--config", help="Robot config (default configs/robot.yaml)."),
    drop: float = typer.Option(0.0, "--drop", help="Probability of losing a frame (each direction)."),
    corrupt: float = typer.Option(0.0, "--corrupt", help="Probability of corrupting one byte of a frame."),
    delay_ms: float = typer.Option(0.0, "--delay-ms", help="Delay each reply by uniform 0..D ms."),
    stall_axis: str = typer.Option(None, "--stall-axis", help="Axis (x|y|z|a|b) that stalls."),
    stall_after_s: float = typer.Option(0.0, "--stall-after-s", help="Stall from this time on."),
    fault_at_s: float = typer.Option(None, "--fault-at-s", help="Latch an INJECTED fault at this time."),
    limit_axis: str = typer.Option(None, "--limit-axis", help="Trip this axis' limit switch ..."),
    limit_at_s: float = typer.Option(0.0, "--limit-at-s", help="... at this time."),
    link_down_after_s: float = typer.Option(None, "--link-down-after-s", help="Lose every frame from then on ..."),
    link_down_for_s: float = typer.Option(None, "--link-down-for-s", help="... for this long (default: for good)."),
    fail_verb: list[str] = typer.Option([], "--fail-verb", help="Answer this verb with an error (repeatable)."),
    fail_p: float = typer.Option(1.0, "--fail-p", help="Probability of failing a --fail-verb."),
    fail_code: str = typer.Option("BUSY", "--fail-code", help="Error code of injected failures."),
    seed: int = typer.Option(0, "--seed", help="Seed of the fault injection."),
    max_seconds: float = typer.Option(None, "--max-seconds", help="Exit after this long (default: until killed)."),
) -> None:
    """The simulated robot as a process: prints the address to connect to (a pty path or
    socket://HOST:PORT) on its first stdout line, then serves until SIGTERM / SIGINT."""
    from pydantic import ValidationError

    from colibri_core.config import format_validation_error
    from colibri_dock.robot.faults import FaultConfig
    from colibri_dock.robot.sim_server import SimRobotServer

    if pty and tcp:
        usage_error("give --pty or --tcp HOST:PORT, not both")
    cfg = _load_robot_config(config)
    try:
        faults = FaultConfig(drop_p=drop, corrupt_p=corrupt, delay_ms=delay_ms, stall_axis=stall_axis,
                             stall_after_s=stall_after_s, fault_at_s=fault_at_s, limit_axis=limit_axis,
                             limit_at_s=limit_at_s, link_down_after_s=link_down_after_s,
                             link_down_for_s=link_down_for_s, fail_verbs=list(fail_verb),
                             fail_p=fail_p, fail_code=fail_code, seed=seed)
    except ValidationError as exc:
        usage_error(format_validation_error(exc, "sim-robot flags"))
    host, port = "127.0.0.1", 0
    if tcp:
        h, sep, p = tcp.rpartition(":")
        if not sep or not h or not p.isdigit() or not 0 <= int(p) <= 65535:
            usage_error(f"--tcp {tcp!r}: expected HOST:PORT, e.g. 127.0.0.1:5555")
        host, port = h, int(p)
    try:
        server = SimRobotServer("tcp" if tcp else "pty", host, port, cfg, faults)
    except OSError as exc:
        runtime_failure(f"cannot serve on {tcp or 'a pty'}: {exc}")

    def _on_signal(signum, frame):
        server.stop()

    signal.signal(signal.SIGTERM, _on_signal)
    signal.signal(signal.SIGINT, _on_signal)
    print(server.url, flush=True)
    injected = faults.model_dump(exclude_defaults=True)
    typer.echo(f"sim-robot: {cfg.model} protocol 1.0 on {server.url} (faults: {injected or 'none'})", err=True)
    server.serve_forever(max_seconds=max_seconds)
    dev = server.device
    typer.echo(f"sim-robot: stopped after {server.frames_in} frames ({dev.executed_count} commands executed, "
               f"{dev.cache_hits} answered from the reply cache, {dev.frames_dropped} dropped; watchdog "
               f"{dev.wdg_s * 1000:.0f} ms fired {dev.watchdog_fires}x, longest gap while enabled "
               f"{dev.max_enabled_gap_s * 1000:.1f} ms)", err=True)


def _connect(port: str, config: Path | None, timeout_ms: float, retries: int):
    from colibri_dock.robot.base import RobotError
    from colibri_dock.robot.serial_robot import SerialRobot

    robot = SerialRobot(port, _load_robot_config(config), timeout_s=timeout_ms / 1000.0, retries=retries)
    try:
        robot.connect()
    except RobotError as exc:
        robot.close()
        runtime_failure(f"{port}: {exc}")
    return robot


_PORT = typer.Option(..., "--port", help="pyserial URL: /dev/ttyUSB0, /dev/pts/N, socket://127.0.0.1:PORT.")
_CONFIG = typer.Option(None, "--config", help="Robot config (default configs/robot.yaml).")
_TIMEOUT = typer.Option(20.0, "--timeout-ms", min=1.0, help="Reply timeout per attempt (below the 50 ms watchdog).")
_RETRIES = typer.Option(6, "--retries", min=0, help="Retries per request (same SEQ).")
_DOCK_CONFIG = typer.Option(None, "--dock-config",
                            help="Docking config whose safety: section checks the motion "
                                 "(default configs/dock/default.yaml).")


def _run(port, config, timeout_ms, retries, action, enables: bool = False):
    """Connect, run ``action(robot)``, print failures as one line. ``enables``: the action may
    enable the drives, so every exit (error, Ctrl-C, SIGTERM included) ends in a stop + the
    drives disabled, said in one line."""
    from colibri_dock.robot.base import RobotError
    from colibri_dock.robot.session import Terminated, drives_off, sigterm_as_interrupt
    from colibri_dock.safety import MotionStopped, SafetyViolation

    home_hint = " (run `colibri-dock robot home` first)"
    clear_hint = " (run `colibri-dock robot clear`, then `robot home`)"
    hints = {"NOTHOMED": home_hint, "not_ready": home_hint, "FAULT": clear_hint, "robot_fault": clear_hint}
    with sigterm_as_interrupt():
        robot, failure, code = None, None, EXIT_FAILURE
        try:
            robot = _connect(port, config, timeout_ms, retries)
            return action(robot)
        except RobotError as exc:
            failure = f"{exc}{hints.get(exc.code, '')}"
        except (SafetyViolation, MotionStopped) as exc:
            failure = f"{exc}{hints.get(getattr(exc, 'check', ''), '')}"
        except KeyboardInterrupt as exc:
            failure, code = f"interrupted ({'SIGTERM' if isinstance(exc, Terminated) else 'Ctrl-C'})", EXIT_INTERRUPTED
        finally:
            if failure is not None:
                print_error(failure)
            if robot is not None:
                if enables:
                    typer.echo(str(drives_off(robot, watchdog_s=robot.watchdog_s)), err=True)
                robot.close()
            if failure is not None:
                exit_with(code)


def _safety(robot, dock_config: Path | None):
    """The safety layer of the docking config's ``safety:`` section around ``robot``; a robot
    with a latched fault is refused before anything is sent (``RobotError`` FAULT)."""
    from colibri_core.config import ConfigError
    from colibri_dock.config import load_dock_config
    from colibri_dock.robot.base import RobotError
    from colibri_dock.safety import SafetyLayer

    try:
        cfg = load_dock_config(dock_config)
    except ConfigError as exc:
        usage_error(str(exc))
    safety = SafetyLayer(robot, cfg.safety, robot.clock)
    st = safety.state()
    if st.fault or st.estop:
        raise RobotError("FAULT", f"robot reports a fault ({st.fault_reason or 'e-stop'})")
    return safety


def _state_dict(robot) -> dict:
    st = robot.state()
    info = robot.info
    lims = robot.limits()
    wdg = robot.request("WDG?", expect=1)[0]
    q = st.q
    return {
        "port": robot.url, "model": info.model, "firmware": info.firmware, "protocol": info.protocol,
        "enabled": st.enabled, "homed": st.homed, "moving": st.moving, "fault": st.fault,
        "estop": st.estop, "watchdog": st.watchdog, "fault_reason": st.fault_reason,
        "limit_switches": dict(zip("xyzab", st.limits, strict=True)),
        "status_bits": st.extra.get("status_bits"),
        "q_mm_deg": {"x": q[0], "y": q[1], "z": q[2], "a_deg": math.degrees(q[3]), "b_deg": math.degrees(q[4])},
        "tool_tip_mm": robot.kinematics.forward(q)[:3, 3].round(6).tolist(),
        "travel_mm_deg": {ax: [lo if i < 3 else math.degrees(lo), hi if i < 3 else math.degrees(hi)]
                          for i, (ax, lo, hi) in enumerate(zip("xyzab", lims["q_min"], lims["q_max"], strict=True))},
        "max_speed": {"translation_mm_s": lims["v_translation"], "tilt_deg_s": math.degrees(lims["v_tilt"])},
        "watchdog_ms": int(wdg),
    }


@robot_app.command("status")
def status(port: str = _PORT, config: Path = _CONFIG, timeout_ms: float = _TIMEOUT, retries: int = _RETRIES,
           as_json: bool = typer.Option(False, "--json", help="Print JSON instead of text.")) -> None:
    """Identity, status bits, position, limits and watchdog period."""
    d = _run(port, config, timeout_ms, retries, _state_dict)
    if as_json:
        typer.echo(json.dumps(d, indent=2))
        return
    flags = [k for k in ("enabled", "homed", "moving", "fault", "estop", "watchdog") if d[k]]
    q = d["q_mm_deg"]
    typer.echo(f"{d['model']} firmware {d['firmware']} protocol {d['protocol']} on {d['port']}")
    typer.echo(f"state: {', '.join(flags) or 'idle, disabled, not homed'}"
               + (f"  fault: {d['fault_reason']}" if d["fault_reason"] else ""))
    typer.echo(f"q: x {q['x']:.6f} y {q['y']:.6f} z {q['z']:.6f} mm  a {q['a_deg']:.4f} b {q['b_deg']:.4f} deg")
    lim = [ax for ax, on in d["limit_switches"].items() if on]
    typer.echo(f"at limit: {', '.join(lim) or 'none'}  watchdog: {d['watchdog_ms']} ms")


@robot_app.command("id")
def identify(port: str = _PORT, config: Path = _CONFIG, timeout_ms: float = _TIMEOUT, retries: int = _RETRIES) -> None:
    """Model, firmware and protocol version (ID?)."""
    info = _run(port, config, timeout_ms, retries, lambda r: r.info)
    typer.echo(f"{info.model} {info.firmware} {info.protocol}")


@robot_app.command("home")
def home(port: str = _PORT, config: Path = _CONFIG, timeout_ms: float = _TIMEOUT, retries: int = _RETRIES,
         dock_config: Path = _DOCK_CONFIG,
         timeout_s: float = typer.Option(60.0, "--timeout-s", help="Give up homing after this long.")) -> None:
    """Enable the drives, home all axes (checked by the safety layer), wait, disable the drives."""
    def action(robot):
        safety = _safety(robot, dock_config)
        safety.enable(True)
        safety.home(timeout_s=timeout_s)
        return robot.state().q
    q = _run(port, config, timeout_ms, retries, action, enables=True)
    typer.echo(f"homed: q = {_fmt_q(q)}")


def _fmt_q(q) -> str:
    return (f"x {q[0]:.6f} y {q[1]:.6f} z {q[2]:.6f} mm, a {math.degrees(q[3]):.4f} b {math.degrees(q[4]):.4f} deg")


@robot_app.command("move")
def move(port: str = _PORT, config: Path = _CONFIG, timeout_ms: float = _TIMEOUT, retries: int = _RETRIES,
         dock_config: Path = _DOCK_CONFIG,
         x: float = typer.Option(None, "--x", help="mm"), y: float = typer.Option(None, "--y", help="mm"),
         z: float = typer.Option(None, "--z", help="mm (insertion axis)"),
         a_deg: float = typer.Option(None, "--a-deg", help="tilt about base X, degrees"),
         b_deg: float = typer.Option(None, "--b-deg", help="tilt about the tilted Y, degrees"),
         relative: bool = typer.Option(False, "--relative", help="Offsets from the current position."),
         speed: float = typer.Option(None, "--speed", help="Translation speed, mm/s (default the safety layer's "
                                                           "guarded_move_speed_mm_s; tilts scale alike)."),
         timeout_s: float = typer.Option(60.0, "--timeout-s", help="Give up waiting after this long.")) -> None:
    """Absolute (or --relative) move through the safety layer (soft limits, speed caps); axes not
    given keep their position. Waits until at rest on target, then disables the drives."""
    import numpy as np

    given = [x, y, z, None if a_deg is None else math.radians(a_deg), None if b_deg is None else math.radians(b_deg)]
    if all(v is None for v in given):
        usage_error("give at least one of --x --y --z --a-deg --b-deg")
    if not all(v is None or math.isfinite(v) for v in given):
        usage_error("--x --y --z --a-deg --b-deg must be finite numbers")
    if speed is not None and not (math.isfinite(speed) and speed > 0):
        usage_error(f"--speed must be a finite number > 0 mm/s, got {speed}")

    def action(robot):
        safety = _safety(robot, dock_config)
        q = safety.state().q
        target = np.array([(q[i] + v if relative else v) if v is not None else q[i] for i, v in enumerate(given)])
        safety.enable(True)
        return safety.guarded_move(target, v_max=speed, timeout_s=timeout_s).q
    q = _run(port, config, timeout_ms, retries, action, enables=True)
    typer.echo(f"at: {_fmt_q(q)}")


@robot_app.command("stop")
def stop(port: str = _PORT, config: Path = _CONFIG, timeout_ms: float = _TIMEOUT, retries: int = _RETRIES) -> None:
    """Controlled stop."""
    _run(port, config, timeout_ms, retries, lambda r: r.stop())
    typer.echo("stopped")


@robot_app.command("estop")
def estop(port: str = _PORT, config: Path = _CONFIG, timeout_ms: float = _TIMEOUT, retries: int = _RETRIES) -> None:
    """Emergency stop (latched until `robot clear` + `robot home`)."""
    _run(port, config, timeout_ms, retries, lambda r: r.estop())
    typer.echo("e-stop latched: `colibri-dock robot clear`, then `colibri-dock robot home`")


@robot_app.command("clear")
def clear(port: str = _PORT, config: Path = _CONFIG, timeout_ms: float = _TIMEOUT, retries: int = _RETRIES) -> None:
    """Clear a latched fault / e-stop (homing is required afterwards)."""
    _run(port, config, timeout_ms, retries, lambda r: r.clear())
    typer.echo("cleared: home before moving (`colibri-dock robot home`)")


# verbs `robot raw` refuses: they move the robot (or leave it enabled) outside the safety layer
_RAW_REFUSED = {"MOVA": "colibri-dock robot move", "VEL": "colibri-dock robot move",
                "HOME": "colibri-dock robot home", "ENA 1": "colibri-dock robot home / robot move"}


@robot_app.command("raw")
def raw(verb: str = typer.Argument(..., help="Protocol verb, e.g. STAT? or WDG (or the whole request in quotes)"),
        args: list[str] = typer.Argument(None, help="Integer arguments."),
        port: str = _PORT, config: Path = _CONFIG, timeout_ms: float = _TIMEOUT, retries: int = _RETRIES) -> None:
    """Send one protocol request (framing, SEQ and CRC added) and print the reply values.
    Motion verbs (MOVA, VEL, HOME, ENA 1) are refused: use `robot move` / `robot home`."""
    from colibri_dock.robot import protocol as P  # noqa: N812

    tokens = verb.split() + list(args or [])
    if not tokens:
        usage_error("give a protocol verb, e.g. STAT?")
    name, ints = tokens[0].upper(), []
    if name not in P.VERBS:
        usage_error(f"unknown verb {tokens[0]!r} (protocol 1.0: {' '.join(P.VERBS)})")
    for a in tokens[1:]:
        v = P.parse_int(a)
        if v is None:
            usage_error(f"argument {a!r} is not an integer")
        ints.append(v)
    refused = _RAW_REFUSED.get(name) or (_RAW_REFUSED["ENA 1"] if name == "ENA" and ints[:1] == [1] else None)
    if refused:
        usage_error(f"`robot raw {' '.join(tokens)}` would move the robot (or leave it enabled) outside the "
                    f"safety layer: use `{refused}`")
    vals = _run(port, config, timeout_ms, retries, lambda r: r.request(name, *ints))
    typer.echo(" ".join(["OK", *vals]))


def register(app: typer.Typer) -> None:
    """Add this module's commands to the colibri-dock app."""
    app.command("sim-robot")(sim_robot)
    app.add_typer(robot_app, name="robot")


