"""One docking cycle, the same for the rig (``colibri-dock run``) and the simulation (``sim``):
the robot's state -> the frame and its estimate -> the planner -> the safety layer -> the robot,
logged (the records ``colibri-dock replay`` reads) and shown.

:class:`DockingLoop` owns that sequence and what every caller must do the same way: a safety
violation or a robot error aborts the planner and is followed by a commanded stop; a robot that
reports a fault while the planner only holds is a ``robot_fault`` violation (no motion command
would reach the safety layer's own check). Where the frame comes from (a camera, the simulator's
truth, a render) is the caller's ``perceive``; what the loop does between cycles (the bring-up,
the operator's enable, the simulated world, when to end) stays with the caller.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from colibri_dock.planning import Command, PlanStep, Stage


def safety_violation_type() -> type[BaseException]:
    """The safety layer's ``SafetyViolation`` (imported lazily)."""
    from colibri_dock.safety import SafetyViolation

    return SafetyViolation


class CommandExecutor:
    """Executes a :class:`~colibri_dock.planning.planner.Command` on the safety layer (``move_to``,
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
        caps over the time actually elapsed since the last command (real-time loops jitter).

        The velocity in effect and its time are the safety layer's own
        (``SafetyLayer.velocity_in_effect``): its check reads the clock after this one, so the time
        it measures is never shorter than the one shaped for. (Shaping against this executor's own
        send times made a host preempted between the two reads look like a 1.04x acceleration.)"""
        a_cap = getattr(self.safety, "a_cap", None)
        clock = getattr(self.safety, "clock", None)
        if a_cap is None or clock is None:
            return qdot
        min_dt = float(getattr(getattr(self.safety, "config", None), "accel_min_dt_s", 0.02))
        in_effect_of = getattr(self.safety, "velocity_in_effect", None)
        last_qdot, last_t, last_ttl = (in_effect_of() if in_effect_of is not None
                                       else (self._last_qdot, self._last_t, self._last_ttl))
        now = clock.now()
        in_effect = now <= last_t + last_ttl
        prev = last_qdot if in_effect else np.zeros(5)
        dt = max(now - last_t, min_dt) if in_effect else min_dt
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


@dataclass
class Cycle:
    """What one cycle saw and did: the times (``t`` since the start, ``now`` the clock), the robot
    state and its joints, the frame (None: truth-fed or no new frame) and the estimate, the
    planner's step and the command sent (the step's, unless a fault injection changed it)."""

    t: float
    now: float
    robot_state: Any
    q: np.ndarray
    frame: Any
    estimate: Any
    step: PlanStep
    command: Command


Perceive = Callable[[float, np.ndarray], tuple[Any, Any]]   # (now, q) -> (frame or None, estimate or None)


class DockingLoop:
    """perceive -> plan -> safety -> execute -> log, one :meth:`cycle` per control cycle.

    ``faults`` (the simulation's :class:`~colibri_dock.sim.faults.DockFaults`, None on the rig)
    may corrupt the estimate and the command; ``observer`` is called once per cycle with the
    cycle's parts (the live view, frame recording); ``logger`` gets one record per cycle (from the
    caller's ``record`` function) and the stage / hand-eye events."""

    def __init__(self, planner, executor: CommandExecutor, perception, logger=None, observer=None,
                 faults=None) -> None:
        self.planner = planner
        self.executor = executor
        self.perception = perception
        self.logger = logger
        self.observer = observer
        self.faults = faults
        self.cycles = 0
        self.unlogged_violations: list[str] = []   # checks the safety layer did not record itself
        self._last_stage = planner.stage
        self._last_hand_eye = planner.hand_eye_revision

    @property
    def finished(self) -> bool:
        """The planner is done (inserted) or aborted."""
        return self.planner.stage in (Stage.DONE, Stage.ABORTED)

    def cycle(self, t: float, now: float, robot_state, perceive: Perceive, hold: bool = False,
              record: Callable[[Cycle], dict] | None = None, **observed) -> Cycle:
        """One cycle on the robot state read at ``now``; ``observed`` goes to the observer as is."""
        q = np.asarray(robot_state.q, float)
        frame, est = perceive(now, q)
        if self.faults is not None:
            est = self.faults.corrupt_estimate(est, t, now)
        step = self.planner.step(now, q, est, hold=hold)
        self.perception.want_tip(self.planner.wants_tip)
        cmd = step.command if self.faults is None else self.faults.corrupt_command(step.command, t, q)
        self._execute(t, cmd, robot_state)
        cy = Cycle(t, now, robot_state, q, frame, est, step, cmd)
        self._log(cy, record)
        if self.observer is not None:
            self.observer(t=t, now=now, q=q, estimate=est, step=step, robot_state=robot_state,
                          planner=self.planner, safety=self.executor.safety, frame=frame, **observed)
        self._last_stage = self.planner.stage
        self._last_hand_eye = self.planner.hand_eye_revision
        self.cycles += 1
        return cy

    def stop(self) -> None:
        """A commanded stop (its own failure is not this cycle's: the caller's exit stops again)."""
        with contextlib.suppress(Exception):
            self.executor.execute(Command("stop"))

    def _execute(self, t: float, cmd: Command, st) -> None:
        """The command through the safety layer; a violation or a robot error aborts and stops."""
        from colibri_dock.robot.base import RobotError

        Violation = safety_violation_type()
        try:
            if bool(st.fault or st.estop or st.watchdog) and cmd.kind in ("hold", "stop") and not self.finished:
                # no motion command would reach the safety layer's robot check: same check here
                raise Violation("robot_fault", f"robot reports a fault: {st.fault_reason or 'e-stop'}")
            self.executor.execute(cmd)
        except Violation as exc:
            check = str(getattr(exc, "check", "safety"))
            if check not in [e.check for e in self.executor.safety.violations]:
                self.unlogged_violations.append(check)
            self.planner.abort(f"safety violation: {check}: {exc}")
            if self.logger:
                self.logger.event(t, "violation", str(exc), check=check)
            self.stop()
        except RobotError as exc:  # outside the safety layer (it turns its own into violations)
            self.unlogged_violations.append(f"robot:{exc.code}")
            self.planner.abort(f"robot error: {exc}")
            if self.logger:
                self.logger.event(t, "robot_error", str(exc), code=exc.code)
            self.stop()

    def _log(self, cy: Cycle, record: Callable[[Cycle], dict] | None) -> None:
        log = self.logger
        if not log:
            return
        if record is not None:
            log.write(record(cy))
        if self.planner.stage != self._last_stage:
            log.event(cy.t, "stage", f"{self._last_stage.value} -> {self.planner.stage.value}")
        if self.planner.hand_eye_revision != self._last_hand_eye:
            log.event(cy.t, "hand_eye", "T_tool_cam corrected from the seen instrument tip",
                      **self.planner.hand_eye_event())
