"""The bench-rig runtime (``colibri-dock run``) and the command executor shared with ``sim``."""

from __future__ import annotations

import numpy as np

from colibri_dock.planner import Command


def safety_violation_type() -> type[BaseException]:
    """The safety layer's ``SafetyViolation`` (imported lazily)."""
    from colibri_dock.safety import SafetyViolation

    return SafetyViolation


class CommandExecutor:
    """Executes a :class:`~colibri_dock.planner.Command` on the safety layer (``move_to``,
    ``velocity(qdot, ttl_s, perception_time=...)``, ``stop``). Exceptions propagate: a
    ``SafetyViolation`` or a ``RobotError`` is the caller's to handle (abort + stop)."""

    def __init__(self, safety, ttl_s: float, accel_margin: float = 0.9) -> None:
        self.safety = safety
        self.ttl_s = float(ttl_s)
        self.sent = 0
        self.accel_margin = accel_margin
        self._last_qdot = np.zeros(5)
        self._last_t = -np.inf
        self._last_ttl = 0.0
        self.shaped = 0

    def _shape(self, qdot: np.ndarray, ttl: float) -> np.ndarray:
        """Limit the change from the velocity still in effect to the safety layer's acceleration
        caps over the time actually elapsed since the last command (real-time loops jitter)."""
        a_cap = getattr(self.safety, "a_cap", None)
        clock = getattr(self.safety, "clock", None)
        if a_cap is None or clock is None:
            return qdot
        min_dt = float(getattr(getattr(self.safety, "config", None), "accel_min_dt_s", 0.02))
        now = clock.now()
        in_effect = now <= self._last_t + self._last_ttl
        prev = self._last_qdot if in_effect else np.zeros(5)
        dt = max(now - self._last_t, min_dt) if in_effect else min_dt
        dv = qdot - prev
        r = float(np.max(np.abs(dv) / (self.accel_margin * np.asarray(a_cap) * dt)))
        if r > 1.0:
            self.shaped += 1
            qdot = prev + dv / r
        self._last_qdot, self._last_t, self._last_ttl = qdot.copy(), now, ttl
        return qdot

    def execute(self, cmd: Command) -> None:
        if cmd.kind == "hold":
            return
        self.sent += 1
        if cmd.reference is not None:
            self.safety.set_insertion_reference(entry_point=np.asarray(cmd.reference["entry_point"], float),
                                                direction=np.asarray(cmd.reference["direction"], float))
        if cmd.kind == "velocity":
            ttl = self.ttl_s if cmd.ttl_s is None else cmd.ttl_s
            qdot = self._shape(np.asarray(cmd.qdot, float), ttl)
            self.safety.velocity(qdot, ttl, perception_time=cmd.perception_time)
            return
        self._last_qdot, self._last_ttl = np.zeros(5), 0.0
        if cmd.kind == "move":
            self.safety.move_to(np.asarray(cmd.q_target, float), cmd.v_max)
        elif cmd.kind == "stop":
            self.safety.stop()
        else:
            raise ValueError(f"unknown command kind {cmd.kind!r}")


# ============================================================================== the rig loop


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


class RigRuntime:
    """``colibri-dock run``: camera -> perception -> planner -> safety layer -> robot, one
    cycle per frame, every cycle logged. ``source`` is either a camera (real frames for the
    learned perception) or a :class:`~colibri_dock.sim.scene.SimScene` (truth for oracle /
    noisy perception, or rendered frames), so the runtime runs end to end without the rig."""

    def __init__(self, config, robot, safety, planner, perception, camera=None, scene=None, logger=None,
                 operator: OperatorEnable | None = None, status=None, max_time_s: float | None = None,
                 clock=None, observer=None) -> None:
        self.cfg = config
        self.robot = robot
        self.safety = safety
        self.planner = planner
        self.perception = perception
        self.camera = camera
        self.scene = scene
        self.logger = logger
        self.operator = operator or OperatorEnable(assume_enabled=True)
        self.status = status
        self.max_time_s = max_time_s
        self.clock = clock or safety.clock
        self.executor = CommandExecutor(safety, config.control.velocity_ttl_s)
        self.observer = observer  # called once per cycle (colibri_dock.view: the live view, frame recording)
        self.outcome = "running"
        self.reason = ""
        self.cycles = 0

    def _frame_and_estimate(self, now: float, q: np.ndarray):
        if self.scene is not None:
            if self.perception.name in ("oracle", "noisy"):
                truth = self.scene.truth(q, now)
                return None, self.perception.process(truth=truth, now=now)
            frame = self.scene.frame(q, now)
            return frame, self.perception.process(frame=frame, now=self.clock.now())
        frame = self.camera.read()
        return frame, self.perception.process(frame=frame, now=self.clock.now())

    def run(self) -> str:  # noqa: C901 - one loop, read top to bottom
        from colibri_dock.planner import Stage

        Violation = safety_violation_type()
        dt = 1.0 / self.cfg.control.rate_hz
        log = self.logger
        t0 = self.clock.now()
        next_t = t0
        last_stage, last_enabled, last_hand_eye = self.planner.stage, None, 0
        try:
            self.operator.start()
            while True:
                now = self.clock.now()
                t = now - t0
                st = self.safety.state()
                q = np.asarray(st.q, float)
                frame, est = self._frame_and_estimate(now, q)
                enabled = self.operator.enabled and not self.operator.quit
                if enabled != last_enabled and log:
                    log.event(t, "enable" if enabled else "disable")
                last_enabled = enabled
                step = self.planner.step(now, q, est, hold=not enabled)
                self.perception.want_tip(self.planner.wants_tip)
                try:
                    self.executor.execute(step.command)
                except Violation as exc:
                    self.planner.abort(f"safety violation: {getattr(exc, 'check', '')}: {exc}")
                    if log:
                        log.event(t, "violation", str(exc), check=getattr(exc, "check", ""))
                if log:
                    log.write(self._record(t, frame, est, step, q, st))
                    if self.planner.stage != last_stage:
                        log.event(t, "stage", f"{last_stage.value} -> {self.planner.stage.value}")
                    if self.planner.hand_eye_revision != last_hand_eye:
                        log.event(t, "hand_eye", "T_tool_cam corrected from the seen instrument tip",
                                  **self.planner.hand_eye_event())
                if self.observer is not None:
                    self.observer(t=t, now=now, q=q, estimate=est, step=step, robot_state=st, planner=self.planner,
                                  safety=self.safety, frame=frame, enabled=enabled)
                last_stage = self.planner.stage
                last_hand_eye = self.planner.hand_eye_revision
                self.cycles += 1
                if self.status is not None:
                    self.status(self._status_line(t, est, step, enabled))
                if self.planner.stage in (Stage.DONE, Stage.ABORTED):
                    self.outcome = "docked" if self.planner.stage == Stage.DONE else "aborted"
                    self.reason = self.planner.reason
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
        except KeyboardInterrupt:
            self.outcome, self.reason = "interrupted", "Ctrl-C"
        except EOFError:
            self.outcome, self.reason = "stopped", "camera replay ended"
        except Exception as exc:  # noqa: BLE001 - any failure ends in a commanded stop
            self.outcome, self.reason = "error", f"{type(exc).__name__}: {exc}"
        finally:
            stop_error = ""
            try:
                self.safety.stop()
            except Exception as exc:  # noqa: BLE001
                stop_error = f"{type(exc).__name__}: {exc}"
            self.operator.close()
            if log:
                log.event(self.clock.now() - t0, "stop", "commanded stop" + (f" failed: {stop_error}" if stop_error
                                                                             else ""))
                log.end(self.clock.now() - t0, self.outcome, self.reason, cycles=self.cycles,
                        stage=self.planner.stage.value, pauses=self.planner.pauses,
                        safety_events=self.safety.counts() if hasattr(self.safety, "counts") else {})
                log.close()
        return self.outcome

    def _record(self, t, frame, est, step, q, st) -> dict:
        rec = {"type": "cycle", "t": float(t), "frame": None if frame is None else frame.index,
               "frame_time": None if est is None else est.timestamp,
               "estimate": None if est is None else est.to_json(), "stage": step.stage.value,
               "paused": step.paused, "enabled": self.operator.enabled, "command": step.command.to_json(),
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
