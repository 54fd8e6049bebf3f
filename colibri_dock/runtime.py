"""The bench-rig runtime (``colibri-dock run``): the operator enable, the bring-up and the rig loop
around :class:`~colibri_dock.loop.DockingLoop`."""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from colibri_dock.config import DockConfig
from colibri_dock.loop import CommandExecutor, Cycle, DockingLoop, safety_violation_type
from colibri_dock.stack import DockStack

# ============================================================================== the rig loop


def link_summary(robot) -> dict:
    """The host link's figures for the log: the host's own requests (``host_tx_gaps``: gaps
    between the frames this process sent, p50 / p99 / max) and the heartbeat's
    (``robot.link_stats()``: for the link process the gaps on the wire, what the device
    watchdog sees). Serial robot only; never raises."""
    client = getattr(robot, "client", None)
    if client is None or not hasattr(client, "tx_gaps"):
        return {}
    out = {"host_tx_gaps": client.tx_gaps.summary(), "stats": dict(client.stats)}
    try:
        out.update(robot.link_stats() if hasattr(robot, "link_stats") else {})
    except Exception as exc:  # noqa: BLE001 - figures only
        out["link_stats_error"] = f"{type(exc).__name__}: {exc}"
    return out


class OperatorEnable:
    """Motion only while enabled. On a TTY: SPACE toggles enable, ``q`` quits (a commanded
    stop), Ctrl-C stops too. Without a TTY the runtime refuses to move unless
    ``assume_enabled`` (an explicit flag) says so."""

    def __init__(self, assume_enabled: bool = False, stream=None) -> None:
        import sys

        self.stream = stream if stream is not None else sys.stdin
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.enabled = bool(assume_enabled)
        self.quit = False
        self._old = None
        self._thread = None

    def start(self) -> None:
        if not self.tty:
            return
        import termios
        import threading
        import tty

        fd = self.stream.fileno()
        self._old = termios.tcgetattr(fd)
        tty.setcbreak(fd)

        def reader():
            import os
            import select

            while not self.quit:
                r, _, _ = select.select([fd], [], [], 0.1)
                if not r:
                    continue
                ch = os.read(fd, 1)
                if ch == b" ":
                    self.enabled = not self.enabled
                elif ch in (b"q", b"Q", b"\x1b"):
                    self.enabled = False
                    self.quit = True

        self._thread = threading.Thread(target=reader, name="operator-enable", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self.quit = True
        if self._old is not None:
            import termios

            termios.tcsetattr(self.stream.fileno(), termios.TCSADRAIN, self._old)
            self._old = None


@dataclass
class RigOptions:
    """How a :class:`RigRuntime` is driven and watched (all optional): ``scene`` (a
    :class:`~colibri_dock.sim.scene.SimScene` instead of a camera: truth or rendered frames),
    ``logger`` (the run's JSONL log), ``operator`` (the enable; default: enabled), ``status`` (the
    live status line), ``max_time_s``, ``clock`` (default: the safety layer's), ``observer`` (once
    per cycle: the live view, frame recording), ``bring_up`` (default: no homing, no start pose)."""

    scene: object | None = None
    logger: object | None = None
    operator: OperatorEnable | None = None
    status: object | None = None
    max_time_s: float | None = None
    clock: object | None = None
    observer: object | None = None
    bring_up: BringUp | None = None


@dataclass
class BringUp:
    """What the runtime does once the operator first enables, before docking, each step through
    the safety layer and stopped by a disable (SPACE) or quit: drives on, homing if the robot is
    not homed (only with ``home``; else the run ends in an error), the start pose ``q_start``
    (a guarded move at the safety layer's ``guarded_move_speed_mm_s``)."""

    home: bool = False
    q_start: np.ndarray | None = None


class RigRuntime:
    """``colibri-dock run``: camera -> perception -> planner -> safety layer -> robot, one
    cycle per frame, every cycle logged. The frames come from ``stack.camera`` (real frames for the
    learned perception) or from ``options.scene``, a :class:`~colibri_dock.sim.scene.SimScene`
    (truth for oracle / noisy perception, or rendered frames), so the runtime runs end to end
    without the rig.

    Nothing moves before the operator's enable: until then the loop only waits (and shows its
    status); the first enable runs the :class:`BringUp`, then docking starts. Every exit
    (docked, aborted, time limit, quit, Ctrl-C / SIGTERM, an exception, a lost link) ends in a
    commanded stop and the drives disabled (``drives``: what
    :func:`~colibri_dock.robot.session.drives_off` reported)."""

    def __init__(self, config: DockConfig, stack: DockStack, options: RigOptions | None = None) -> None:
        opts = options or RigOptions()
        self.cfg = config
        self.robot, self.safety, self.planner = stack.robot, stack.safety, stack.planner
        self.perception, self.camera = stack.perception, stack.camera
        self.scene = opts.scene
        self.logger = opts.logger
        self.operator = opts.operator or OperatorEnable(assume_enabled=True)
        self.status = opts.status
        self.max_time_s = opts.max_time_s
        self.clock = opts.clock or stack.safety.clock
        # one cycle: perceive -> plan -> safety -> execute -> log (observer: the live view, frame recording)
        self.loop = DockingLoop(stack.planner, CommandExecutor(stack.safety, config.control.velocity_ttl_s),
                                stack.perception, logger=opts.logger, observer=opts.observer)
        self.bring_up = opts.bring_up or BringUp()
        self.ready = False  # bring-up done: docking cycles run
        self.outcome = "running"
        self.reason = ""
        self.drives = None  # DrivesOff, once the run ended
        self._t0 = 0.0

    @property
    def cycles(self) -> int:
        return self.loop.cycles

    def _frame_and_estimate(self, now: float, q: np.ndarray):
        if self.scene is not None:
            if self.perception.name in ("oracle", "noisy"):
                truth = self.scene.truth(q, now)
                return None, self.perception.process(truth=truth, now=now)
            frame = self.scene.frame(q, now)
            return frame, self.perception.process(frame=frame, now=self.clock.now())
        frame = self.camera.read()
        return frame, self.perception.process(frame=frame, now=self.clock.now())

    def run(self) -> str:
        """The loop, until docked / aborted / stopped / interrupted / an error; the outcome."""
        from colibri_dock.robot.session import Terminated

        dt = 1.0 / self.cfg.control.rate_hz
        t0 = self._t0 = self.clock.now()
        next_t = t0
        last_enabled = None
        try:
            self.operator.start()
            while True:
                now = self.clock.now()
                t = now - t0
                enabled = self.operator.enabled and not self.operator.quit
                if enabled != last_enabled and self.logger:
                    self.logger.event(t, "enable" if enabled else "disable")
                last_enabled = enabled
                if not self.ready:  # nothing moves before the first enable; then the bring-up
                    if not self._wait_or_bring_up(t, enabled):
                        break
                elif self._cycle(t, now, enabled):  # docked or aborted
                    break
                if self.operator.quit:
                    self.outcome, self.reason = "stopped", "operator quit"
                    break
                if self.max_time_s is not None and t > self.max_time_s:
                    self.outcome, self.reason = "stopped", f"time limit {self.max_time_s:.1f} s"
                    break
                next_t += dt
                delay = next_t - self.clock.now()
                if delay > 0:
                    self.clock.sleep(delay)
                else:
                    next_t = self.clock.now()  # running late: do not try to catch up
        except KeyboardInterrupt as exc:
            self.outcome, self.reason = "interrupted", "SIGTERM" if isinstance(exc, Terminated) else "Ctrl-C"
        except EOFError:
            self.outcome, self.reason = "stopped", "camera replay ended"
        except Exception as exc:  # noqa: BLE001 - any failure ends in a commanded stop
            self.outcome, self.reason = "error", f"{type(exc).__name__}: {exc}"
        finally:
            self._end(t0)
        return self.outcome

    def _cycle(self, t: float, now: float, enabled: bool) -> bool:
        """One docking cycle (:meth:`DockingLoop.cycle`: state -> frame + estimate -> planner -> safety
        layer, logged and shown), on hold while not enabled. True when the planner is done or
        aborted (``outcome`` set)."""
        from colibri_dock.planning import Stage

        cy = self.loop.cycle(t, now, self.safety.state(), self._frame_and_estimate, hold=not enabled,
                             record=functools.partial(self._record, enabled=enabled), enabled=enabled)
        if self.status is not None:
            self.status(self._status_line(t, cy.estimate, cy.step, enabled))
        if self.loop.finished:
            self.outcome = "docked" if self.planner.stage == Stage.DONE else "aborted"
            self.reason = self.planner.reason
            return True
        return False

    def _wait_or_bring_up(self, t: float, enabled: bool) -> bool:
        """Before docking: wait for the enable, then run the bring-up (a disable stops it and the
        loop waits again). False: the run ends (``outcome`` set)."""
        from colibri_dock.safety import MotionStopped

        if not enabled:
            if self.status is not None:
                self.status(f"t {t:6.2f}s  disabled (SPACE to enable: drives on"
                            f"{', homing' if self.bring_up.home else ''}"
                            f"{', start pose' if self.bring_up.q_start is not None else ''}, then docking)")
            return True
        try:
            self._run_bring_up(t)
        except MotionStopped as exc:
            if self.logger:
                self.logger.event(t, "bring_up", f"stopped: {exc}")
        except safety_violation_type() as exc:
            self.outcome, self.reason = "aborted", f"bring-up: safety violation: {exc}"
            if self.logger:
                self.logger.event(t, "violation", str(exc), check=getattr(exc, "check", ""))
            return False
        return True

    def _run_bring_up(self, t: float) -> None:
        op, log = self.operator, self.logger

        def should_stop() -> bool:
            return not op.enabled or op.quit

        def step(what: str, **fields) -> None:
            if log:
                log.event(self.clock.now() - self._t0, "bring_up", what, **fields)
            if self.status is not None:
                self.status(f"t {self.clock.now() - self._t0:6.2f}s  ENABLED  bring-up: {what} (SPACE stops)")

        step("drives on")
        self.safety.enable(True)
        if not self.safety.state().homed:
            if not self.bring_up.home:
                raise RuntimeError("robot not homed (run with --home, or `colibri-dock robot home`)")
            step("homing")
            self.safety.home(should_stop=should_stop)
        if self.bring_up.q_start is not None:
            step("moving to the start pose", q=[float(x) for x in self.bring_up.q_start])
            self.safety.guarded_move(self.bring_up.q_start, should_stop=should_stop)
        if self.scene is not None:
            self.scene.t0 = self.clock.now()
        self.ready = True
        step("done: docking")

    def _end(self, t0: float) -> None:
        """Commanded stop, drives off, the operator's terminal back, the log's last lines."""
        from colibri_dock.robot.session import drives_off

        stop_error = ""
        try:
            self.safety.stop()
        except Exception as exc:  # noqa: BLE001
            stop_error = f"{type(exc).__name__}: {exc}"
        self.drives = drives_off(self.robot, watchdog_s=getattr(self.robot, "watchdog_s", None))
        self.operator.close()
        log = self.logger
        if log:
            t = self.clock.now() - t0
            log.event(t, "stop", "commanded stop" + (f" failed: {stop_error}" if stop_error else ""))
            log.event(t, "drives_off", self.drives.message, confirmed=self.drives.confirmed)
            log.end(t, self.outcome, self.reason, cycles=self.cycles,
                    stage=self.planner.stage.value, pauses=self.planner.pauses,
                    safety_events=self.safety.counts() if hasattr(self.safety, "counts") else {},
                    drives_off=self.drives.confirmed, link=link_summary(self.robot))
            log.close()

    def _record(self, cy: Cycle, enabled: bool) -> dict:
        """The cycle's log record; ``enabled``: the operator's enable the cycle ran with (not re-read:
        the operator's thread may flip it meanwhile, and ``replay --replan`` holds where it held)."""
        t, frame, est, step, q, st = cy.t, cy.frame, cy.estimate, cy.step, cy.q, cy.robot_state
        rec = {"type": "cycle", "t": float(t), "now": float(cy.now), "frame": None if frame is None else frame.index,
               "frame_time": None if est is None else est.timestamp,
               "estimate": None if est is None else est.to_json(), "stage": step.stage.value,
               "paused": step.paused, "enabled": bool(enabled), "command": step.command.to_json(),
               "q": [float(x) for x in q], "tip_base": [float(x) for x in self.planner.kin.forward(q)[:3, 3]],
               "robot": {"enabled": st.enabled, "homed": st.homed, "moving": st.moving, "fault": st.fault,
                         "estop": st.estop, "watchdog": st.watchdog, "fault_reason": st.fault_reason},
               "plan": step.telemetry}
        if self.scene is not None:
            rec["truth"] = self.scene.truth_record(q, self.clock.now())
        return rec

    def _status_line(self, t, est, step, enabled) -> str:
        tel = step.telemetry
        tep = "-" if est is None or est.tep_px is None else f"({est.tep_px[0]:.0f},{est.tep_px[1]:.0f})"
        conf = "-" if est is None else f"{est.confidence:.2f}"
        parts = [f"t {t:6.2f}s", "ENABLED" if enabled else "disabled (SPACE)", f"stage {step.stage.value}",
                 "PAUSED" if step.paused else "", f"TEP {tep} conf {conf}"]
        if "axis_err_rad" in tel:
            parts.append(f"axis {np.degrees(tel['axis_err_rad']):.1f}deg")
        if "remaining_mm" in tel:
            parts.append(f"remaining {tel['remaining_mm']:.2f}mm lateral {tel['lateral_mm']:.3f}mm")
        return "  ".join(p for p in parts if p)
