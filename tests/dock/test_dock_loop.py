"""colibri_dock.loop.DockingLoop: the one docking cycle of the rig and the simulation. Fault
injection for what it owns: a safety violation, a robot error and a robot that reports a fault
while the planner only holds each abort the planner and end in a commanded stop."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pytest

from colibri_core.camera import CameraModel
from colibri_core.config import default_config_path
from colibri_core.kinematics import Kinematics
from colibri_core.schemas import load_trocar_config
from colibri_core.transforms import load_transform_yaml
from colibri_dock.config import DockConfig
from colibri_dock.loop import DockingLoop
from colibri_dock.perception.base import Estimate
from colibri_dock.planning import Command, Stage, StagedPlanner
from colibri_dock.robot.base import RobotError
from colibri_dock.safety import SafetyViolation

CAM = CameraModel.from_yaml(default_config_path("camera.yaml"))
GEO = load_trocar_config()
KIN = Kinematics()
T_TOOL_CAM = load_transform_yaml(default_config_path("hand_eye.yaml"))


@dataclass
class State:
    q: np.ndarray = field(default_factory=lambda: np.zeros(5))
    fault: bool = False
    estop: bool = False
    watchdog: bool = False
    fault_reason: str = ""


@dataclass
class Event:
    check: str


class Safety:
    def __init__(self) -> None:
        self.violations: list[Event] = []


class Executor:
    """Records every command; raises ``fail`` on the first one (then behaves)."""

    def __init__(self, fail: BaseException | None = None, recorded_by_layer: bool = False) -> None:
        self.safety = Safety()
        self.kinds: list[str] = []
        self.fail = fail
        self.recorded_by_layer = recorded_by_layer

    def execute(self, cmd: Command) -> None:
        self.kinds.append(cmd.kind)
        if self.fail is not None:
            exc, self.fail = self.fail, None
            if self.recorded_by_layer:
                self.safety.violations.append(Event(exc.check))
            raise exc


class Perception:
    def __init__(self) -> None:
        self.tip_wanted: list[bool] = []

    def want_tip(self, on: bool) -> None:
        self.tip_wanted.append(on)


class Log:
    def __init__(self) -> None:
        self.records: list[dict] = []
        self.events: list[tuple] = []

    def write(self, rec: dict) -> None:
        self.records.append(rec)

    def event(self, t, kind, message="", **fields) -> None:
        self.events.append((kind, message, fields))


def make_loop(executor: Executor, faults=None, observer=None) -> tuple[DockingLoop, Log]:
    log = Log()
    planner = StagedPlanner(DockConfig(), KIN, CAM, T_TOOL_CAM, GEO.trocar)
    return DockingLoop(planner, executor, Perception(), logger=log, observer=observer, faults=faults), log


def no_frame(now, q):
    return None, None


def seen(now, q):
    est = Estimate(found=True, timestamp=now, tep_px=np.array([640.0, 360.0]), axis_cam=np.array([0.0, 0.3, -1.0]),
                   confidence=1.0)
    return None, est


@pytest.mark.parametrize("recorded_by_layer", [False, True])
def test_a_safety_violation_aborts_is_logged_and_ends_in_a_commanded_stop(recorded_by_layer):
    ex = Executor(SafetyViolation("velocity", "0.9 mm/s over the cap"), recorded_by_layer=recorded_by_layer)
    loop, log = make_loop(ex)
    loop.cycle(0.0, 0.0, State(), no_frame, record=lambda c: {"t": c.t})
    assert loop.finished and loop.planner.stage == Stage.ABORTED
    assert loop.planner.reason.startswith("safety violation: velocity:")
    assert ex.kinds[-1] == "stop" and len(ex.kinds) == 2          # the cycle's command, then the stop
    assert ("violation", "safety: velocity: 0.9 mm/s over the cap", {"check": "velocity"}) in log.events
    # the layer's own record counts once: the loop lists only what the layer did not record
    assert loop.unlogged_violations == ([] if recorded_by_layer else ["velocity"])
    assert log.records == [{"t": 0.0}] and loop.cycles == 1


def test_a_robot_error_during_a_command_aborts_and_stops():
    ex = Executor(RobotError("LINK", "no reply"))
    loop, log = make_loop(ex)
    loop.cycle(0.0, 0.0, State(), no_frame)
    assert loop.planner.stage == Stage.ABORTED and loop.planner.reason == "robot error: LINK: no reply"
    assert loop.unlogged_violations == ["robot:LINK"] and ex.kinds[-1] == "stop"
    assert ("robot_error", "LINK: no reply", {"code": "LINK"}) in log.events   # replay --replan raises it again


@pytest.mark.parametrize("flag", ["fault", "estop", "watchdog"])
def test_a_robot_reporting_a_fault_while_the_planner_holds_is_a_robot_fault_violation(flag):
    ex = Executor()
    loop, log = make_loop(ex)
    loop.cycle(0.0, 0.0, State(), no_frame)                     # healthy: no trocar yet, at rest
    assert ex.kinds in (["hold"], ["stop"]) and not loop.finished
    loop.cycle(0.02, 0.02, State(**{flag: True, "fault_reason": "STALL x"}), no_frame)
    assert loop.planner.stage == Stage.ABORTED and "robot_fault" in loop.planner.reason
    assert loop.unlogged_violations == ["robot_fault"] and ex.kinds[-1] == "stop"
    assert any(e[0] == "violation" and e[2]["check"] == "robot_fault" for e in log.events)
    n = len(ex.kinds)
    loop.cycle(0.04, 0.04, State(**{flag: True}), no_frame)      # finished: no second verdict
    assert loop.unlogged_violations == ["robot_fault"] and len(ex.kinds) == n + 1


def test_the_faults_corrupt_the_estimate_and_the_command_the_executor_gets():
    class Faults:
        def __init__(self) -> None:
            self.estimates = []

        def corrupt_estimate(self, est, t, now):
            self.estimates.append(est)
            return None                                   # the perception's estimate never arrives

        def corrupt_command(self, cmd, t, q):
            return Command("velocity", qdot=np.full(5, 9.0))

    ex, faults = Executor(), Faults()
    loop, _ = make_loop(ex, faults=faults)
    cy = loop.cycle(0.0, 0.0, State(), seen)
    assert faults.estimates and faults.estimates[0].found        # the perception's went in ...
    assert cy.estimate is None and cy.step.command.kind != "velocity"   # ... the planner saw none
    assert cy.command.kind == "velocity" and ex.kinds == ["velocity"]


def test_observer_and_events_once_per_cycle():
    calls = []
    ex = Executor()
    loop, log = make_loop(ex, observer=lambda **kw: calls.append(kw))
    for i in range(20):
        loop.cycle(i * 0.05, i * 0.05, State(), seen, trial=7)
    assert len(calls) == 20 and calls[0]["trial"] == 7 and calls[0]["safety"] is ex.safety
    stages = [e[1] for e in log.events if e[0] == "stage"]
    assert stages[:2] == ["acquire -> align_axis", "align_axis -> align_xy"]   # each change logged once
    assert "velocity" in ex.kinds and len(loop.perception.tip_wanted) == 20 and loop.cycles == 20
